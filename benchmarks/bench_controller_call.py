"""Median time of one controller call of ``osqp-mpc`` on the LIPM at horizon 60, on replayed states.

The states of one noiseless closed loop (140 samples) are replayed through a fresh controller,
with the garbage collector off, so the figure is the call itself: the controller's bookkeeping
plus its QP solve. Made for comparing two checkouts of the project on the same machine::

    python benchmarks/bench_controller_call.py daqp osqp
    python benchmarks/bench_controller_call.py --against /path/to/other/checkout daqp osqp

The first prints, per QP solver, the median and p90 per call in microseconds. The second
interleaves the two checkouts in lock-step (two worker processes run this script, one on each
checkout's package, which must take the same calls; each
round replays the loop once in each, in alternating order, on one core), so a machine whose speed drifts
during the run (these differ up to 2x from minute to minute) moves both alike; it prints per
QP solver both medians, the median of the per-round ratios (this checkout over the other) and
its spread.
"""

from __future__ import annotations

import argparse
import gc
import os
import subprocess
import sys
import time

import numpy as np

ROUNDS = 15  # replays of the 140 states per figure (2100 calls)


def _replayer(qp: str):
    """A function replaying the loop's states once through a fresh controller, returning the per-call seconds."""
    import ocp_toolbox as ot
    from problems import lipm

    ocp = lipm.walking_ocp()
    solver = ot.make_solver("osqp-mpc", ocp, horizon=60, qp_solver=qp)
    solver.prepare()
    ctrl = solver.controller()
    xs = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=4).x[0]

    def replay() -> list[float]:
        times = []
        gc.disable()
        try:
            ctrl.reset()
            for k in range(140):
                x = xs[k]
                t0 = time.perf_counter()
                ctrl(x, k)
                times.append(time.perf_counter() - t0)
        finally:
            gc.enable()
        return times

    replay()  # the first loop sets up the QPs of every phase offset
    return replay


def _serve(qp_solvers: list[str]) -> None:
    """Worker: one replayer per QP solver; each input line names one, answered by its median per call (seconds)."""
    replayers = {qp: _replayer(qp) for qp in qp_solvers}
    print("ready", flush=True)
    for line in sys.stdin:
        print(repr(float(np.median(replayers[line.strip()]()))), flush=True)


def _alone(qp_solvers: list[str]) -> None:
    out = []
    for qp in qp_solvers:
        replay = _replayer(qp)
        times = [t for _ in range(ROUNDS) for t in replay()]
        out.append(f"{qp}: median {np.median(times) * 1e6:.2f} us  p90 {np.percentile(times, 90) * 1e6:.2f} us")
    print(" | ".join(out))


def _worker(checkout: str, qp_solvers: list[str]) -> subprocess.Popen:
    """This script serving the package of ``checkout`` (its own process, so both sides are timed alike)."""
    worker = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--serve", *qp_solvers],
        cwd=checkout,
        env=dict(os.environ, PYTHONPATH=checkout),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert worker.stdout is not None
    if worker.stdout.readline().strip() != "ready":
        raise SystemExit(f"the worker of {checkout} did not start")
    return worker


def _ask(worker: subprocess.Popen, qp: str) -> float:
    assert worker.stdin is not None and worker.stdout is not None
    worker.stdin.write(qp + "\n")
    worker.stdin.flush()
    return float(worker.stdout.readline())


def _against(other: str, qp_solvers: list[str], rounds: int) -> None:
    # Both workers on one core: on two, each settles on its own, and the two cores of a shared machine were seen
    # to differ by 25% in an A/A run (this checkout against itself).
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    other = os.path.abspath(other)
    workers = [_worker(here, qp_solvers), _worker(other, qp_solvers)]
    try:
        for qp in qp_solvers:
            medians: list[list[float]] = [[], []]
            for r in range(rounds):
                for side in (0, 1) if r % 2 == 0 else (1, 0):
                    medians[side].append(_ask(workers[side], qp))
            ours, theirs = np.array(medians[0]), np.array(medians[1])
            ratio = ours / theirs
            q1, q3 = np.percentile(ratio, [25, 75])
            print(
                f"{qp}: this checkout {np.median(ours) * 1e6:.2f} us, {other} {np.median(theirs) * 1e6:.2f} us"
                " per call;"
                f" ratio (this/other) median {np.median(ratio):.3f} (quartiles {q1:.3f}-{q3:.3f}, {rounds} rounds)"
            )
    finally:
        for worker in workers:
            assert worker.stdin is not None
            worker.stdin.close()
            worker.wait(timeout=60)


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and run one of the three modes (see the module notes)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("qp_solvers", nargs="*", default=["daqp", "osqp"])
    parser.add_argument("--against", metavar="CHECKOUT", help="another checkout, interleaved with this one")
    parser.add_argument("--rounds", type=int, default=41, help="paired rounds with --against (default 41)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    qp_solvers = args.qp_solvers or ["daqp", "osqp"]
    if args.serve:
        _serve(qp_solvers)
    elif args.against:
        _against(args.against, qp_solvers, args.rounds)
    else:
        _alone(qp_solvers)


if __name__ == "__main__":
    main()
