"""The real-time iteration's QP per size: condensed and dense (DAQP) against stage-wise and sparse (HPIPM).

Issue 34 asks for a QP per size: beside the condensed dense QP, the multiple-shooting QP (states
and controls as variables, the linearised dynamics as equality rows) through HPIPM by
``casadi.conic("hpipm")`` (``osqp-mpc``'s ``qp_solver="hpipm"``,
:mod:`solvers.osqp_mpc.sparse_qp`), the default chosen by size from measurements. This script makes
them: for each case, ``osqp-mpc``'s real-time iteration with ``qp_solver="daqp"`` (the default on
nonlinear problems: the condensed QP) and with ``qp_solver="hpipm"``, in the same noiseless closed
loop from the nominal start (``benchmarks/bench_rti.py``'s ``timed_loop``: ``ctrl.prepare(k)`` then
``ctrl(x, k)``, both timed, garbage collector off), interleaved over ``--repeats`` loops after one
untimed loop. Reported: the median preparation, feedback and call (their sum) over every call but
each loop's first (SQP to convergence), the ratio HPIPM / DAQP of the call medians, and the
closed-loop costs (which must agree: the two QPs are the same, ``tests/test_sparse_qp.py``).

The preparation of the condensed path condenses (the Riccati pre-stabilisation and the closed-loop
maps, in SX or NumPy by size) and loads DAQP's matrices; the stage-wise one only writes the
linearisation's blocks into the sparse matrices. The feedback is one DAQP solve of the condensed QP
(warm-started from the last active set) against one HPIPM solve of the stage-wise QP (cold: CasADi's
interface passes no warm start).

BLAS threads are set to 1 before numpy is imported unless the environment sets them (as in
``bench_rti.py``). Usage::

    python benchmarks/bench_qp_structure.py [--cases cartpole:50 cartpole:200 chain:6:20 chain:8:40] [--repeats 3]
"""

from __future__ import annotations

import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rti import timed_loop  # noqa: E402

import ocp_toolbox as ot  # noqa: E402

SOLVERS = ("daqp", "hpipm")
DEFAULT_CASES = ["cartpole:50", "cartpole:100", "cartpole:200", "chain:4:20", "chain:6:20", "chain:8:20", "chain:8:40"]
STEPS = {"cartpole": 80, "chain": 40}  # closed-loop samples: two cart-pole phases of 2 s, 8 s of the chain


def build_case(spec: str) -> tuple[str, ot.OCP, int, int]:
    """``chain:M:H`` or ``cartpole:H``: label, problem, horizon in samples, closed-loop samples."""
    parts = spec.split(":")
    if parts[0] == "chain" and len(parts) == 3:
        M, H = int(parts[1]), int(parts[2])
        return f"chain M={M} nx={6 * M - 9} H={H}", ot.make_problem("hanging-chain", masses=M), H, STEPS["chain"]
    if parts[0] == "cartpole" and len(parts) == 2:
        H = int(parts[1])
        return f"cart-pole nx=4 H={H}", ot.make_problem("cartpole-stabilization"), H, STEPS["cartpole"]
    raise SystemExit(f"unknown case {spec!r}: use chain:M:H or cartpole:H")


def run_case(spec: str, repeats: int) -> dict[str, Any]:
    label, ocp, H, steps = build_case(spec)
    noise = np.zeros((steps, ocp.nx))
    ctrls, builds = {}, {}
    for name in SOLVERS:
        t0 = time.perf_counter()
        solver = ot.make_solver("osqp-mpc", ocp, horizon=H, qp_solver=name)
        solver.prepare()
        builds[name] = time.perf_counter() - t0
        ctrls[name] = solver.controller()
        timed_loop(ocp, ctrls[name], noise)  # untimed: first calls, allocations
    records: dict[str, list] = {name: [] for name in SOLVERS}
    for _ in range(repeats):
        for name in SOLVERS:  # interleaved, so a slow minute hits both
            records[name].append(timed_loop(ocp, ctrls[name], noise))
    out: dict[str, Any] = {"case": label, "steps": steps}
    for name in SOLVERS:
        recs = records[name]
        prep = np.concatenate([r.prep[1:] for r in recs])
        fb = np.concatenate([r.feedback[1:] for r in recs])
        statuses = {s for r in recs for s in r.statuses[1:]}
        out[name] = {
            "prep": float(np.median(prep)),
            "feedback": float(np.median(fb)),
            "call": float(np.median(prep + fb)),
            "build": builds[name],
            "finite": all(r.finite for r in recs),
            "statuses": sorted(statuses),
        }
    # The closed-loop cost of one noiseless loop of each (the same draws: none), for the agreement check.
    for name in SOLVERS:
        traj = ot.simulate(ocp, ctrls[name], ocp.initial_state, duration=steps * ocp.dt)
        out[name]["cost"] = ot.evaluate(ocp, traj)["cost"][0]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", default=DEFAULT_CASES)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print(f"BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}; {args.repeats} loops per solver, medians in ms")
    print("| case | DAQP prep | DAQP fb | DAQP call | HPIPM prep | HPIPM fb | HPIPM call | HPIPM / DAQP | cost DAQP "
          "| cost HPIPM |")  # fmt: skip
    print("|" + " --- |" * 10)
    bad = []
    for spec in args.cases:
        r = run_case(spec, args.repeats)
        d, h = r["daqp"], r["hpipm"]
        print(
            f"| {r['case']} | {d['prep'] * 1e3:.3f} | {d['feedback'] * 1e3:.3f} | {d['call'] * 1e3:.3f} "
            f"| {h['prep'] * 1e3:.3f} | {h['feedback'] * 1e3:.3f} | {h['call'] * 1e3:.3f} "
            f"| {h['call'] / d['call']:.2f} "
            f"| {d['cost']:.8g} | {h['cost']:.8g} |",
            flush=True,
        )
        if not (d["finite"] and h["finite"]):
            bad.append(f"{r['case']}: a loop left the bound or gave a non-finite control")
        if d["cost"] is None or h["cost"] is None or abs(d["cost"] - h["cost"]) > 1e-6 * (1 + abs(d["cost"])):
            bad.append(f"{r['case']}: closed-loop costs differ ({d['cost']} vs {h['cost']})")
        print(f"  statuses: DAQP {d['statuses']}, HPIPM {h['statuses']}; set-up {d['build']:.2f} / {h['build']:.2f} s")
    for line in bad:
        print("CHECK FAILED:", line, file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
