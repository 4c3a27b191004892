"""The real-time iteration of ``osqp-mpc`` against receding ``ipopt-ms`` on the nonlinear problems.

One run, one machine, everything side by side: cart-pole stabilisation at horizon 50, the
pendulum swing-up and the planar quadrotor at their default horizons (one phase / 2 s), each
with five controllers built on the same OCP object (so the osqp-mpc ones share one compiled
horizon model):

- ``RTI DAQP`` / ``RTI OSQP``: ``osqp-mpc`` (``sqp_iterations_per_call=1``, the real-time
  iteration) with each QP solver;
- ``SQP/call DAQP``: ``osqp-mpc`` with ``sqp_iterations_per_call=20`` (SQP at every call,
  stopping early at ``kkt_tol``);
- ``ipopt-ms``: receding IPOPT multiple shooting, the baseline (``prepare()``d: every layout built
  before the timed loop);
- ``fatrop-ms``: the same NLP solved by fatrop, a full structure-exploiting interior-point solve
  per call;
- the peers built from CasADi's parts (``benchmarks/peers/casadi_parts.py``, unless
  ``--no-peers``; problems with rows are refused, as by every peer): ``nlpsol ipopt`` and
  ``nlpsol fatrop`` with their defaults, and ``sqpmethod RTI`` (qrqp, one SQP iteration per
  call), each warm started from its shifted previous answer.

``osqp-mpc`` is built with ``jit=True`` unless ``--no-jit`` (``--quick`` implies it).

1. **Time per control call.** A closed loop of our own, from the nominal start, with the noise
   draw of rollout 0 of part 2 (same seed; ``--timing-noise 0`` for a noiseless loop), replayed
   for every controller: ``ctrl.prepare(k)`` then ``ctrl(x, k)`` at each sample, both timed
   (wall, garbage collector off). ``--repeats`` loops per controller, interleaved across
   controllers, after one untimed loop; the first call of a loop (SQP to convergence, or IPOPT's
   cold solve) is reported apart and left out of the medians. *call* = prepare + feedback;
   *prep* and *fb* apart; ``/ipopt`` and ``fb/ipopt``: the row's call and feedback medians over
   ipopt-ms's call median of the same run. The solver's own ``preparation_time`` /
   ``feedback_time`` stats are shown beside.
2. **Closed-loop cost.** ``--rollouts`` noisy rollouts (``ot.simulate``, one phase, the OCP's
   diffusion times ``--noise``, seed ``--seed``, starts from ``ocp.sample_initial_states``: the
   same draws for every controller) priced by ``ot.evaluate``: ``cost_mean`` over ipopt-ms's,
   the per-rollout ratio on rollouts that succeed under both, success rates, statuses.
3. **The SQP optimum against ipopt-ms.** ``solve()`` of both from each problem's nominal start
   (and ``cartpole-swing-up``'s, built with ``jit=False``: only its answer matters): both plans
   re-priced by ``ocp.plan_cost`` (the model's rollout of each plan's controls), the cost
   difference (absolute and relative), the largest first-control difference, SQP iterations and
   KKT residual. Also SQP started from ipopt-ms's plan (``initial_guess``), which tells a
   different stationary point from a disagreement at the same optimum.
4. **Pendulum swing-up.** Of part 2's pendulum rollouts, the share that stand up: pole within
   0.1 rad of upright (angle wrapped to [-pi, pi)) at the end of the phase, and the share that
   stay within it over the last 0.5 s (10 samples).
5. **Horizon sweep.** ``RTI DAQP``, receding ``ipopt-ms`` and ``fatrop-ms`` on the cart-pole stabilisation at
   H = 25, 50, 100, 200 (``--horizon-sweep``), timed as in part 1 (interleaved per horizon):
   per-call medians, each over its value at the first horizon, and the exponent of a
   least-squares fit of log time on log H.

A list of checks closes the run: any non-finite number, unusable status, preparation done
inside the call after ``ctrl.prepare``, SQP not converged, or a plan whose solver-reported cost
differs from its re-priced cost.

BLAS threads: OpenBLAS threads that spin-wait on a shared machine can slow the small matrix
products of the condensing by an order of magnitude (seen once here, on a 2-core machine under
load, with an earlier condensing: 1.2 ms -> 48 ms per quadrotor linearisation). So this script
sets ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` to 1 before numpy is
imported, unless they are set in the environment (the header says which).

A full default run took about 6 minutes on 2 cores at the last measurement (``--quick``: ~10 s).

Usage::

    python benchmarks/bench_rti.py [--repeats 5] [--rollouts 16] [--no-jit] [--json PATH] [--quick]
"""

from __future__ import annotations

import os
import sys

_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_THREADS_GIVEN = {v: os.environ.get(v) for v in _THREAD_VARS}
_THREADS_SET_BEFORE_NUMPY = "numpy" not in sys.modules
for _var in _THREAD_VARS:
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from importlib import metadata  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import ocp_toolbox as ot  # noqa: E402
from ocp_toolbox.harness.simulation import draw_noise  # noqa: E402
from ocp_toolbox.lab.files import atomic_file, plain_json  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the peers package beside this script
from peers import casadi_parts  # noqa: E402

#: The timed problems and their horizons (None: the problem's default, one phase / its horizon).
PROBLEMS: dict[str, int | None] = {"cartpole-stabilization": 50, "pendulum": None, "planar-quadrotor": None}
#: Part 3 only (solve from the nominal start).
SOLVE_ONLY: dict[str, int | None] = {"cartpole-swing-up": None}
#: Part 5: the cart-pole stabilisation's per-call time against the horizon.
SWEEP_PROBLEM, SWEEP_HORIZONS = "cartpole-stabilization", (25, 50, 100, 200)
#: --quick: short horizons, so that nothing takes long to build.
QUICK_HORIZONS: dict[str, int] = {
    "cartpole-stabilization": 20,
    "pendulum": 20,
    "planar-quadrotor": 15,
    "cartpole-swing-up": 20,
}
IPOPT = "ipopt-ms"
FATROP = "fatrop-ms"  # the same NLP by fatrop: a full solve per call, the structure-exploiting peer of ipopt-ms
UPRIGHT_TOL = 0.1  # rad: the pendulum "stands up" within this of upright
HOLD_SAMPLES = 10  # ... and "holds" when it stays within it over the last samples (0.5 s at dt 0.05)
COST_AGREEMENT = 1e-5  # relative: above this an SQP optimum is flagged as not ipopt-ms's


@dataclass
class Config:
    """One controller of the comparison."""

    label: str
    backend: str
    options: dict[str, Any]
    rti: bool = False  # osqp-mpc with a preparation phase (RTI or SQP per call)


def controller_configs(jit: bool, sqp_per_call: int) -> list[Config]:
    """The four controllers: RTI with DAQP and OSQP, SQP per call with DAQP, receding ipopt-ms."""
    return [
        Config("RTI DAQP", "osqp-mpc", {"qp_solver": "daqp", "jit": jit}, True),
        Config("RTI OSQP", "osqp-mpc", {"qp_solver": "osqp", "jit": jit}, True),
        Config(
            f"SQP/call<={sqp_per_call} DAQP",
            "osqp-mpc",
            {"qp_solver": "daqp", "jit": jit, "sqp_iterations_per_call": sqp_per_call},
            True,
        ),
        Config(IPOPT, IPOPT, {}),
        Config(FATROP, FATROP, {}),
    ]


# ---------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    """Where the figures come from: processor, cores, versions, BLAS threads, load."""
    model = ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    versions = {}
    for pkg in ("numpy", "casadi", "osqp", "daqp"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {
        "processor": platform.processor() or platform.machine(),
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "blas_threads": {v: os.environ.get(v) for v in _THREAD_VARS},
        "blas_threads_from_environment": {v: val is not None for v, val in _THREADS_GIVEN.items()},
        "blas_threads_set_before_numpy": _THREADS_SET_BEFORE_NUMPY,
        "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


# ---------------------------------------------------------------------- part 1: the timed loop
@dataclass
class LoopRecord:
    """What one timed closed loop saw, call by call (index 0 is the loop's first call)."""

    prep: np.ndarray
    feedback: np.ndarray
    statuses: list[str]
    stat_prep: list[float]
    stat_feedback: list[float]
    prepared_in_call: list[bool]
    sqp_iterations: list[float]
    finite: bool
    note: str = ""


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle in [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def fixed_noise(ocp: ot.OCP, steps: int, seed: int, scale: float) -> np.ndarray:
    """The additive noise of rollout 0 of ``ot.simulate(..., noise_scale=scale, seed=seed)``, ``(steps, nx)``."""
    if scale <= 0 or not np.any(ocp.diffusion):
        return np.zeros((steps, ocp.nx))
    sigma = ocp.diffusion * float(scale) * np.sqrt(ocp.dt)
    return draw_noise(seed, 1, steps, ocp.nw)[0] @ sigma.T


def timed_loop(ocp: ot.OCP, ctrl: ot.Controller, noise: np.ndarray, prepare: bool = True) -> LoopRecord:
    """A closed loop from the nominal start: ``ctrl.prepare(k)`` (timed) then ``ctrl(x, k)`` (timed) per sample."""
    steps = noise.shape[0]
    table = ocp.parameter_values
    x = ocp.initial_state.copy()
    ctrl.reset()
    prep = np.full(steps, np.nan)
    fb = np.full(steps, np.nan)
    rec = LoopRecord(prep, fb, [], [], [], [], [], True)
    gc.disable()
    try:
        for k in range(steps):
            if prepare and k:
                t0 = time.perf_counter()
                ctrl.prepare(k)
                prep[k] = time.perf_counter() - t0
            else:
                prep[k] = 0.0
            t0 = time.perf_counter()
            u = ctrl(x, k)
            fb[k] = time.perf_counter() - t0
            rec.statuses.append(str(ctrl.last_status[0]))
            plans = getattr(ctrl, "last_plans", None)
            st = plans[0].stats if plans else {}
            rec.stat_prep.append(float(st.get("preparation_time", np.nan)))
            rec.stat_feedback.append(float(st.get("feedback_time", np.nan)))
            rec.prepared_in_call.append(bool(st.get("prepared_in_call", False)))
            if "preparation_time" in st:  # a real-time iteration: one QP, then the SQP iterations after it
                rec.sqp_iterations.append(1.0 + float(st.get("sqp_iterations", 0)))
            else:  # SQP to convergence (first call) or IPOPT
                rec.sqp_iterations.append(float(st.get("sqp_iterations", st.get("iterations", np.nan))))
            u = np.asarray(u, dtype=float)
            if not np.isfinite(u).all():
                rec.finite, rec.note = False, f"non-finite control at sample {k}"
                break
            u = np.clip(u, ocp.u_lb, ocp.u_ub)
            x = np.asarray(ocp.step(x, u, table[ocp.sample_row(k)])).reshape(-1) + noise[k]
            if (k + 1) % ocp.N == 0 and not ocp.time_invariant:
                x = np.asarray(ocp.reset(x, table[ocp.end_row])).reshape(-1)
            if not (np.abs(x) <= 100.0).all():
                rec.finite, rec.note = False, f"state left |x| <= 100 (or NaN) after sample {k}"
                break
    finally:
        gc.enable()
    return rec


def pct(a: np.ndarray, q: float) -> float:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else float("nan")


def summarise_timing(records: list[LoopRecord]) -> dict[str, Any]:
    """Medians and p99 over all timed calls after each loop's first (seconds), plus what the calls reported."""
    prep = np.concatenate([r.prep[1:] for r in records])
    fb = np.concatenate([r.feedback[1:] for r in records])
    total = prep + fb
    statuses = Counter(s for r in records for s in r.statuses[1:])
    first_statuses = Counter(r.statuses[0] for r in records if r.statuses)
    stat_prep = np.concatenate([np.asarray(r.stat_prep[1:]) for r in records])
    stat_fb = np.concatenate([np.asarray(r.stat_feedback[1:]) for r in records])
    its = np.concatenate([np.asarray(r.sqp_iterations[1:]) for r in records])
    in_call = sum(sum(r.prepared_in_call[1:]) for r in records)
    return {
        "calls": int(np.isfinite(total).sum()),
        "call_median": pct(total, 50),
        "call_p99": pct(total, 99),
        "prep_median": pct(prep, 50),
        "prep_p99": pct(prep, 99),
        "feedback_median": pct(fb, 50),
        "feedback_p99": pct(fb, 99),
        "first_call_median": pct(np.array([r.feedback[0] for r in records]), 50),
        "stats_preparation_time_median": pct(stat_prep, 50),
        "stats_feedback_time_median": pct(stat_fb, 50),
        "iterations_per_call_mean": float(np.nanmean(its)) if np.isfinite(its).any() else None,
        "iterations_per_call_max": float(np.nanmax(its)) if np.isfinite(its).any() else None,
        "prepared_in_call_count": int(in_call),
        "statuses": dict(statuses),
        "first_call_statuses": dict(first_statuses),
        "finite": all(r.finite for r in records),
        "notes": sorted({r.note for r in records if r.note}),
    }


# ---------------------------------------------------------------------- part 2: closed-loop cost
def closed_loop(ocp: ot.OCP, ctrl: ot.Controller, starts: np.ndarray, args: argparse.Namespace) -> dict[str, Any]:
    """``ot.simulate`` + ``ot.evaluate`` of one controller on the shared starts and noise draws."""
    t0 = time.perf_counter()
    traj = ot.simulate(ocp, ctrl, starts, n_phases=args.phases, noise_scale=args.noise, seed=args.seed)
    wall = time.perf_counter() - t0
    ev = ot.evaluate(ocp, traj)
    out = {
        "cost_mean": ev["cost_mean"],
        "cost": ev["cost"],
        "success_rate": ev["success_rate"],
        "rollout_success": [bool(s) for s in ev["rollout_success"]],
        "fallback_rate": ev.get("fallback_rate"),
        "statuses": traj.statuses(),
        "call_time_median": ev.get("call_time_median"),
        "wall": wall,
        "failures": sorted({f for f in traj.failure if f}),
    }
    if ocp.name == "pendulum-swing-up":
        end = wrap_angle(traj.phase_end[:, -1, 0])
        ok = np.asarray(traj.success, dtype=bool) & np.isfinite(end)
        stand = ok & (np.abs(end) <= UPRIGHT_TOL)
        K = traj.n_samples
        tail = wrap_angle(traj.x[:, K - HOLD_SAMPLES : K, 0])
        hold = stand & (np.abs(tail) <= UPRIGHT_TOL).all(axis=1)
        out["stand_up_rate"] = float(stand.mean())
        out["hold_rate"] = float(hold.mean())
        out["final_angle"] = [float(a) for a in end]
    return out


def paired_ratio(cost: list[float | None], ref: list[float | None], ok: list[bool], ref_ok: list[bool]) -> dict:
    """Per-rollout cost over the reference's, on the rollouts that succeed under both."""
    r = [
        c / c0 for c, c0, a, b in zip(cost, ref, ok, ref_ok) if a and b and c is not None and c0 is not None and c0 > 0
    ]
    if not r:
        return {"n": 0, "median": None, "max": None, "min": None}
    return {"n": len(r), "median": float(np.median(r)), "max": float(np.max(r)), "min": float(np.min(r))}


# ---------------------------------------------------------------------- part 3: the optimum
def compare_optimum(ocp: ot.OCP, sqp_solvers: dict[str, Any], ipopt: Any, horizon: int | None, jit: bool) -> dict:
    """``solve()`` from the nominal start: each SQP solver's plan against ipopt-ms's, both re-priced by the model."""
    x0 = ocp.initial_state
    t0 = time.perf_counter()
    ref = ipopt.solve(x0)
    ref_time = time.perf_counter() - t0
    _, ref_cost = ocp.plan_cost(x0, ref.u, 0)
    out: dict[str, Any] = {
        "ipopt": {
            "status": str(ref.status),
            "cost": float(ref_cost),
            "reported_cost": float(ref.cost),
            "iterations": ref.stats.get("iterations"),
            "solve_time": ref_time,
            "u0": np.asarray(ref.u[0]).tolist(),
        },
        "sqp": {},
    }
    solvers = dict(sqp_solvers)
    if ref.status.success:
        X_ref, U_ref = np.asarray(ref.x)[1:].copy(), np.asarray(ref.u).copy()
        solvers["SQP DAQP from ipopt's plan"] = ot.make_solver(
            "osqp-mpc",
            ocp,
            horizon=horizon,
            qp_solver="daqp",
            jit=jit,
            initial_guess=lambda x, k: (X_ref, U_ref),
        )
    for label, solver in solvers.items():
        t0 = time.perf_counter()
        sol = solver.solve(x0)
        wall = time.perf_counter() - t0
        _, cost = ocp.plan_cost(x0, sol.u, 0)
        st = sol.stats
        out["sqp"][label] = {
            "status": str(sol.status),
            "cost": float(cost),
            "reported_cost": float(sol.cost),
            "cost_diff": float(cost - ref_cost),
            "cost_rel_diff": float((cost - ref_cost) / abs(ref_cost)) if ref_cost else float("nan"),
            "du0_max": float(np.abs(np.asarray(sol.u[0]) - np.asarray(ref.u[0])).max()),
            "du_max": float(np.abs(np.asarray(sol.u) - np.asarray(ref.u)).max()),
            "sqp_iterations": st.get("sqp_iterations"),
            "qp_iterations": st.get("qp_iterations"),
            "kkt_residual": st.get("kkt_residual"),
            "line_search_steps": st.get("line_search_steps"),
            "hessian": st.get("hessian"),
            "solve_time": wall,
            "u0": np.asarray(sol.u[0]).tolist(),
        }
    return out


# ---------------------------------------------------------------------- the run
def build(ocp: ot.OCP, cfg: Config, horizon: int | None, prepare: bool) -> tuple[Any, float, float]:
    """A solver of ``cfg`` on ``ocp``: (solver, construction seconds, prepare seconds)."""
    t0 = time.perf_counter()
    solver = ot.make_solver(cfg.backend, ocp, horizon=horizon, **cfg.options)
    made = time.perf_counter() - t0
    setup = solver.prepare() if prepare else 0.0
    return solver, made, setup


def log(msg: str) -> None:
    print(f"  [{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_problem(name: str, horizon: int | None, args: argparse.Namespace, checks: list[str]) -> dict[str, Any]:
    """Parts 1, 2 (and 4) and 3 on one problem."""
    ocp = ot.make_problem(name)
    configs = controller_configs(args.jit, args.sqp_per_call)
    res: dict[str, Any] = {"problem": name, "ocp_name": ocp.name, "N": ocp.N, "dt": ocp.dt, "controllers": {}}
    solvers: dict[str, Any] = {}
    for cfg in configs:
        solver, made, setup = build(ocp, cfg, horizon, prepare=not args.quick or cfg.backend != IPOPT)
        solvers[cfg.label] = solver
        res["horizon"] = solver.horizon
        entry = {"backend": cfg.backend, "options": {k: v for k, v in cfg.options.items()}, "build": made}
        entry["prepare"] = setup
        if cfg.backend == "osqp-mpc":
            entry["hessian"] = solver.hessian
        res["controllers"][cfg.label] = entry
        log(f"{name}: built {cfg.label} in {made:.2f} s (+ prepare {setup:.2f} s)")

    # The peers built from CasADi's parts, on the same horizon (problems with rows are refused, as by every peer).
    peers: dict[str, Any] = {}
    if args.peers:
        for label in casadi_parts.VARIANTS:
            t0 = time.perf_counter()
            try:
                peers[label] = casadi_parts.build(ocp, res["horizon"], label)
            except ot.UnsupportedProblemError as exc:
                log(f"{name}: no {label} peer ({exc})")
                continue
            res["controllers"][label] = {"backend": "casadi-parts", "options": {}, "build": time.perf_counter() - t0}
            res["controllers"][label]["prepare"] = 0.0
            log(f"{name}: built the {label} peer in {time.perf_counter() - t0:.2f} s")

    # Part 1: interleaved timed loops.
    steps = args.steps or ocp.N
    noise = fixed_noise(ocp, steps, args.seed, args.timing_noise)
    ctrls = {label: s.controller() for label, s in solvers.items()} | peers
    records: dict[str, list[LoopRecord]] = {label: [] for label in ctrls}
    for ctrl in ctrls.values():
        timed_loop(ocp, ctrl, noise)  # untimed: caches and warm starts as in steady use
    for r in range(args.repeats):
        for label, ctrl in ctrls.items():
            records[label].append(timed_loop(ocp, ctrl, noise))
        log(f"{name}: timing repeat {r + 1}/{args.repeats}")
    for label, recs in records.items():
        t = summarise_timing(recs)
        res["controllers"][label]["timing"] = t
        cfg = next((c for c in configs if c.label == label), Config(label, "casadi-parts", {}))
        if not t["finite"]:
            checks.append(f"{name} / {label}: timed loop stopped: {'; '.join(t['notes'])}")
        bad = {s: n for s, n in t["statuses"].items() if s not in _usable()}
        if bad:
            checks.append(f"{name} / {label}: timed loop statuses not usable: {bad}")
        first = {s: n for s, n in t["first_call_statuses"].items() if s != str(ot.Status.SOLVED)}
        if first:
            checks.append(f"{name} / {label}: first call of the timed loop (from the nominal start) answered {first}")
        if cfg.rti and t["prepared_in_call_count"]:
            checks.append(
                f"{name} / {label}: {t['prepared_in_call_count']} of {t['calls']} calls prepared inside the call "
                "although ctrl.prepare(k) ran before"
            )
        if cfg.rti and cfg.options.get("sqp_iterations_per_call", 1) == 1:
            other = {s: n for s, n in t["statuses"].items() if s != str(ot.Status.REAL_TIME_ITERATE)}
            if other:
                checks.append(f"{name} / {label}: RTI calls after the first answered {other}")

    # Part 2 (and 4): closed-loop cost on shared noise draws.
    starts = ocp.sample_initial_states(args.rollouts, args.seed)
    for label, ctrl in ({label: s.controller() for label, s in solvers.items()} | peers).items():
        cl = closed_loop(ocp, ctrl, starts, args)
        res["controllers"][label]["closed_loop"] = cl
        log(f"{name}: closed loop {label}: cost mean {cl['cost_mean']}, success {cl['success_rate']:.2f}")
        if cl["success_rate"] < 1:
            checks.append(f"{name} / {label}: closed-loop success rate {cl['success_rate']:.2f} ({cl['failures']})")
        bad = {s: n for s, n in cl["statuses"].items() if s not in _usable()}
        if bad:
            checks.append(f"{name} / {label}: closed-loop statuses not usable: {bad}")
    ref = res["controllers"][IPOPT]["closed_loop"]
    for label in [*solvers, *peers]:
        cl = res["controllers"][label]["closed_loop"]
        cm, rm = cl["cost_mean"], ref["cost_mean"]
        cl["cost_mean_ratio"] = cm / rm if cm is not None and rm else None
        cl["paired_ratio"] = paired_ratio(cl["cost"], ref["cost"], cl["rollout_success"], ref["rollout_success"])

    # Part 3: the optimum from the nominal start.
    sqp = {f"SQP {c.options['qp_solver'].upper()}": solvers[c.label] for c in configs if c.label.startswith("RTI")}
    res["optimum"] = compare_optimum(ocp, sqp, solvers[IPOPT], horizon, args.jit)
    optimum_checks(name, res["optimum"], checks)
    log(f"{name}: optimum compared")
    return res


def solve_only(name: str, horizon: int | None, args: argparse.Namespace, checks: list[str]) -> dict[str, Any]:
    """Part 3 alone (jit off: only the answer matters here)."""
    ocp = ot.make_problem(name)
    t0 = time.perf_counter()
    sqp = {
        f"SQP {qp.upper()}": ot.make_solver("osqp-mpc", ocp, horizon=horizon, qp_solver=qp, jit=False)
        for qp in ("daqp", "osqp")
    }
    ipopt = ot.make_solver(IPOPT, ocp, horizon=horizon)
    built = time.perf_counter() - t0
    res = {"problem": name, "ocp_name": ocp.name, "horizon": ipopt.horizon, "N": ocp.N, "build": built}
    res["optimum"] = compare_optimum(ocp, sqp, ipopt, horizon, False)
    optimum_checks(name, res["optimum"], checks)
    log(f"{name}: optimum compared")
    return res


def horizon_sweep(name: str, horizons: list[int], args: argparse.Namespace, checks: list[str]) -> dict[str, Any]:
    """Part 5: RTI DAQP and receding ipopt-ms on ``name`` at each horizon, timed loops interleaved per horizon."""
    ocp = ot.make_problem(name)
    steps = args.steps or ocp.N
    noise = fixed_noise(ocp, steps, args.seed, args.timing_noise)
    configs = [controller_configs(args.jit, args.sqp_per_call)[0], Config(IPOPT, IPOPT, {}), Config(FATROP, FATROP, {})]
    rows = []
    for H in horizons:
        ctrls = {}
        for cfg in configs:
            solver, made, setup = build(ocp, cfg, H, prepare=True)
            ctrls[cfg.label] = solver.controller()
            log(f"{name} H = {H}: built {cfg.label} in {made:.2f} s (+ prepare {setup:.2f} s)")
        records: dict[str, list[LoopRecord]] = {label: [] for label in ctrls}
        for ctrl in ctrls.values():
            timed_loop(ocp, ctrl, noise)  # untimed, as in part 1
        for _ in range(args.repeats):
            for label, ctrl in ctrls.items():
                records[label].append(timed_loop(ocp, ctrl, noise))
        row: dict[str, Any] = {"horizon": H}
        for label, recs in records.items():
            row[label] = summarise_timing(recs)
            if not row[label]["finite"]:
                checks.append(f"{name} H = {H} / {label}: timed loop stopped: {'; '.join(row[label]['notes'])}")
        rows.append(row)
    return {"problem": name, "horizons": horizons, "rows": rows, "rti": configs[0].label}


def print_sweep(sweep: dict[str, Any]) -> None:
    """Part 5's table: per-call medians against the horizon, and each over its value at the first horizon."""
    rti = sweep["rti"]
    print(f"\n=== {sweep['problem']}: horizon sweep (part 5) ===")
    print(
        f"5. per control call, us ({rti}: call = prepare + feedback; x H0: over the row of H = {sweep['horizons'][0]})"
    )
    print(
        "|    H | RTI call | RTI prep |   RTI fb | RTI call x H0 | ipopt call | ipopt x H0 | fatrop call | fatrop x H0 "
        "| RTI/ipopt | fatrop/ipopt"
    )
    print(
        "|------|----------|----------|----------|---------------|------------|------------|-------------|------------"
        "|-----------|-------------"
    )
    first = sweep["rows"][0]
    for row in sweep["rows"]:
        a, b, c = row[rti], row[IPOPT], row[FATROP]
        print(
            f"| {row['horizon']:>4} | {us(a['call_median']):>8} | {us(a['prep_median']):>8} | "
            f"{us(a['feedback_median']):>8} | {a['call_median'] / first[rti]['call_median']:>13.2f} | "
            f"{us(b['call_median']):>10} | {b['call_median'] / first[IPOPT]['call_median']:>10.2f} | "
            f"{us(c['call_median']):>11} | {c['call_median'] / first[FATROP]['call_median']:>11.2f} | "
            f"{a['call_median'] / b['call_median']:>9.3f} | {c['call_median'] / b['call_median']:>12.3f}"
        )
    hs = np.log([row["horizon"] for row in sweep["rows"]])
    if hs.size >= 2:
        for label in (rti, IPOPT, FATROP):
            slope = np.polyfit(hs, np.log([row[label]["call_median"] for row in sweep["rows"]]), 1)[0]
            print(f"   {label}: per-call time ~ H^{slope:.2f} (least-squares fit of log time on log H)")


def _usable() -> set[str]:
    return {str(s) for s in ot.Status if s.success}


def optimum_checks(name: str, opt: dict[str, Any], checks: list[str]) -> None:
    ip = opt["ipopt"]
    if ip["status"] != str(ot.Status.SOLVED):
        checks.append(f"{name}: ipopt-ms solve() answered {ip['status']}")
    for label, s in opt["sqp"].items():
        what = f"{name} / {label}"
        if s["status"] != str(ot.Status.SOLVED):
            checks.append(f"{what}: solve() answered {s['status']} (KKT residual {s['kkt_residual']})")
        if not all(math.isfinite(v) for v in (s["cost"], s["reported_cost"])):
            checks.append(f"{what}: non-finite cost")
        elif abs(s["reported_cost"] - s["cost"]) > 1e-6 * max(1.0, abs(s["cost"])):
            checks.append(
                f"{what}: reported cost {s['reported_cost']:.10g} but its controls re-priced give {s['cost']:.10g}"
            )
        if math.isfinite(s["cost_rel_diff"]) and abs(s["cost_rel_diff"]) > COST_AGREEMENT:
            checks.append(
                f"{what}: SOLVED at cost {s['cost']:.6g} against ipopt-ms's {ip['cost']:.6g} "
                f"(relative {s['cost_rel_diff']:+.3g}; KKT residual {s['kkt_residual']:.2g}, "
                f"{s['sqp_iterations']} SQP iterations)"
                if s["status"] == str(ot.Status.SOLVED)
                else f"{what}: cost {s['cost']:.6g} against ipopt-ms's {ip['cost']:.6g}"
            )
    if abs(ip["reported_cost"] - ip["cost"]) > 1e-6 * max(1.0, abs(ip["cost"])):
        checks.append(f"{name}: ipopt-ms reported cost {ip['reported_cost']:.10g}, re-priced {ip['cost']:.10g}")


# ---------------------------------------------------------------------- printing
def us(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v * 1e6:.0f}"


def fmt(v: Any, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def short_statuses(counts: dict[str, int]) -> str:
    abbreviations = {"real-time iterate": "RTI", "solved": "solved"}
    return ", ".join(f"{abbreviations.get(s, s)} {n}" for s, n in sorted(counts.items()))


def print_report(results: list[dict[str, Any]], extra: list[dict[str, Any]], info: dict, args, checks) -> None:
    bt = info["blas_threads"]
    given = info["blas_threads_from_environment"]
    print()
    print(
        f"machine: {info['processor']} / {info['cpu_model'] or '?'}, cpu_count {info['cpu_count']} "
        f"({info['cpus_usable']} usable), {info['platform']}, Python {info['python']}"
    )
    print(
        "versions: "
        + ", ".join(f"{k} {v}" for k, v in info["versions"].items())
        + "; BLAS threads: "
        + ", ".join(f"{k}={v}{'' if given[k] else ' (set here)'}" for k, v in bt.items())
        + ("" if info["blas_threads_set_before_numpy"] else " (numpy was already imported: no effect)")
    )
    la0, la1 = info.get("load_average_start"), info.get("load_average_end")
    if la0 and la1:
        print(
            f"load average (1/5/15 min): start {la0[0]:.2f}/{la0[1]:.2f}/{la0[2]:.2f}, "
            f"end {la1[0]:.2f}/{la1[1]:.2f}/{la1[2]:.2f}"
        )
    print(
        f"osqp-mpc jit={args.jit}; repeats {args.repeats}; rollouts {args.rollouts}, {args.phases} phase(s), "
        f"noise x{args.noise:g}, seed {args.seed}; timing loop noise x{args.timing_noise:g}"
        f"{' (QUICK: short horizons, figures meaningless)' if args.quick else ''}"
    )

    for res in results:
        name, H, ctrls = res["problem"], res["horizon"], res["controllers"]
        ip = ctrls[IPOPT]["timing"]
        print()
        print(f"=== {name}: horizon {H}, dt {res['dt']:g} s, phase {res['N']} samples ===")
        hess = next((c["hessian"] for c in ctrls.values() if c.get("hessian")), None)
        print(
            f"1. time per control call, us ({ctrls[next(iter(ctrls))]['timing']['calls']} calls per row, "
            f"first call of each loop apart; call = prepare(k) + ctrl(x, k); osqp-mpc Hessian: {hess})"
        )
        print(
            f"| {'controller':18s} | {'build s':>7s} | {'1st ms':>7s} | {'call med':>8s} | {'call p99':>8s} | "
            f"{'/ipopt':>6s} | {'prep med':>8s} | {'prep p99':>8s} | {'fb med':>7s} | {'fb p99':>7s} | "
            f"{'fb/ipopt':>8s} | {'stat prep':>9s} | {'stat fb':>7s} | {'it/call':>7s} | statuses"
        )
        print("|" + "|".join("-" * (w + 2) for w in (18, 7, 7, 8, 8, 6, 8, 8, 7, 7, 8, 9, 7, 7)) + "|---------")
        for label, c in ctrls.items():
            t = c["timing"]
            rc = t["call_median"] / ip["call_median"]
            rf = t["feedback_median"] / ip["call_median"]
            print(
                f"| {label:18s} | {c['build'] + c['prepare']:7.2f} | {t['first_call_median'] * 1e3:7.2f} | "
                f"{us(t['call_median']):>8s} | {us(t['call_p99']):>8s} | {rc:6.3f} | {us(t['prep_median']):>8s} | "
                f"{us(t['prep_p99']):>8s} | {us(t['feedback_median']):>7s} | {us(t['feedback_p99']):>7s} | "
                f"{rf:8.3f} | {us(t['stats_preparation_time_median']):>9s} | "
                f"{us(t['stats_feedback_time_median']):>7s} | {fmt(t['iterations_per_call_mean'], '7.2f'):>7s} | "
                f"1st {short_statuses(t['first_call_statuses'])}; then {short_statuses(t['statuses'])}"
            )
        print(
            "   build s: construction (incl. JIT compile, paid by the first osqp-mpc solver of the problem) + "
            "prepare(); 1st ms: the loop's first call; /ipopt and fb/ipopt: the row's call and feedback medians "
            "over ipopt-ms's call median; stat prep/fb: the solver's own preparation_time/feedback_time medians; "
            "it/call: SQP iterations (QPs) per call, IPOPT iterations for ipopt-ms"
        )
        print(f"2. closed loop, {args.rollouts} noisy rollouts (same starts and draws for every controller)")
        print(
            f"| {'controller':18s} | {'cost mean':>10s} | {'/ipopt':>7s} | {'paired med':>10s} | {'paired max':>10s} | "
            f"{'success':>7s} | {'call med us':>11s} | {'wall s':>6s} | statuses"
        )
        print("|" + "|".join("-" * (w + 2) for w in (18, 10, 7, 10, 10, 7, 11, 6)) + "|---------")
        for label, c in ctrls.items():
            cl = c["closed_loop"]
            pr = cl["paired_ratio"]
            print(
                f"| {label:18s} | {fmt(cl['cost_mean'], '10.4f'):>10s} | {fmt(cl['cost_mean_ratio'], '7.4f'):>7s} | "
                f"{fmt(pr['median'], '10.4f'):>10s} | {fmt(pr['max'], '10.4f'):>10s} | {cl['success_rate']:7.2f} | "
                f"{us(cl['call_time_median'] / args.rollouts if cl['call_time_median'] else None):>11s} | "
                f"{cl['wall']:6.1f} | {short_statuses(cl['statuses'])}"
            )
        print(
            "   /ipopt: cost_mean over ipopt-ms's; paired: per-rollout cost over ipopt-ms's on rollouts that succeed "
            "under both; call med us: ot.evaluate's median batched call over the rollouts (prepared inside the call)"
        )
        if res["ocp_name"] == "pendulum-swing-up":
            print(
                f"4. pendulum stands up: |angle from upright| <= {UPRIGHT_TOL} rad (wrapped) at the end of the phase; "
                f"holds: also over the last {HOLD_SAMPLES} samples ({HOLD_SAMPLES * res['dt']:g} s)"
            )
            print(f"| {'controller':18s} | {'stands up':>9s} | {'holds':>7s} | final angles (rad)")
            print(f"|{'-' * 20}|{'-' * 11}|{'-' * 9}|-------------------")
            for label, c in ctrls.items():
                cl = c["closed_loop"]
                angles = " ".join(f"{a:+.2f}" for a in cl["final_angle"])
                print(f"| {label:18s} | {cl['stand_up_rate']:9.2f} | {cl['hold_rate']:7.2f} | {angles}")
        print_optimum(res)
    for res in extra:
        print()
        print(f"=== {res['problem']}: horizon {res['horizon']} (part 3 only, osqp-mpc jit=False) ===")
        print_optimum(res)
    print()
    if checks:
        print(f"checks: {len(checks)} flagged")
        for c in checks:
            print(f"  - {c}")
    else:
        print("checks: none flagged")


def print_optimum(res: dict[str, Any]) -> None:
    opt = res["optimum"]
    ip = opt["ipopt"]
    print(
        f"3. solve() from the nominal start against ipopt-ms (ipopt-ms: {ip['status']}, cost {ip['cost']:.8g}, "
        f"{ip['iterations']} iterations, {ip['solve_time'] * 1e3:.1f} ms; costs re-priced by ocp.plan_cost)"
    )
    print(
        f"| {'solver':26s} | {'status':>10s} | {'cost':>12s} | {'cost - ipopt':>12s} | {'relative':>9s} | "
        f"{'max|du0|':>8s} | {'max|dU|':>8s} | {'SQP it':>6s} | {'QP it':>5s} | {'KKT res':>8s} | {'ms':>6s}"
    )
    print("|" + "|".join("-" * (w + 2) for w in (26, 10, 12, 12, 9, 8, 8, 6, 5, 8, 6)) + "|")
    for label, s in opt["sqp"].items():
        print(
            f"| {label:26s} | {s['status']:>10s} | {s['cost']:12.8g} | {s['cost_diff']:12.3e} | "
            f"{fmt(s['cost_rel_diff'], '9.2e'):>9s} | {s['du0_max']:8.2e} | {s['du_max']:8.2e} | "
            f"{fmt(s['sqp_iterations'], '6d'):>6s} | {fmt(s['qp_iterations'], '5d'):>5s} | "
            f"{fmt(s['kkt_residual'], '8.1e'):>8s} | {s['solve_time'] * 1e3:6.1f}"
        )


# ---------------------------------------------------------------------- output
def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` whole or not at all (:func:`ocp_toolbox.lab.files.atomic_file`)."""
    atomic_file(path, lambda fh: json.dump(plain_json(data), fh, indent=2, allow_nan=False))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed closed loops per controller (default 5)")
    parser.add_argument("--rollouts", type=int, default=16, help="noisy rollouts of part 2 (default 16)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="write every figure to this file")
    parser.add_argument("--quick", action="store_true", help="smoke run: short horizons, 1 repeat, 2 rollouts, no JIT")
    parser.add_argument("--no-jit", dest="jit", action="store_false", help="osqp-mpc with jit=False")
    parser.add_argument("--sqp-per-call", type=int, default=20, help="sqp_iterations_per_call of the SQP row")
    parser.add_argument("--steps", type=int, default=None, help="samples per timed loop (default one phase)")
    parser.add_argument("--phases", type=int, default=1, help="phases per rollout of part 2 (default 1)")
    parser.add_argument("--noise", type=float, default=1.0, help="noise_scale of part 2 (x the OCP's diffusion)")
    parser.add_argument("--timing-noise", type=float, default=1.0, help="noise_scale of part 1's loop (0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--problems", nargs="*", default=list(PROBLEMS), choices=list(PROBLEMS), help="timed problems (default all)"
    )
    parser.add_argument("--no-swing-up", dest="swing_up", action="store_false", help="skip cartpole-swing-up")
    parser.add_argument(
        "--no-peers", dest="peers", action="store_false", help="skip the peers built from CasADi's parts"
    )
    parser.add_argument(
        "--horizon-sweep",
        type=int,
        nargs="*",
        default=list(SWEEP_HORIZONS),
        metavar="H",
        help=f"part 5's horizons on {SWEEP_PROBLEM} (default {' '.join(map(str, SWEEP_HORIZONS))}; none: skipped)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.horizon_sweep = [h for h in args.horizon_sweep if h <= 50][:2]
        args.jit = False
        args.repeats = min(args.repeats, 1)
        args.rollouts = min(args.rollouts, 2)
        args.steps = args.steps or 12
    if args.repeats < 1 or args.rollouts < 1:
        parser.error("--repeats and --rollouts must be positive")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the tables; returns every figure (what ``--json`` writes)."""
    args = parse_args(argv)
    warnings.simplefilter("ignore")
    info = machine_info()
    t_start = time.perf_counter()
    checks: list[str] = []
    results = []
    for name in args.problems:
        horizon = QUICK_HORIZONS[name] if args.quick else PROBLEMS[name]
        results.append(run_problem(name, horizon, args, checks))
    extra = []
    if args.swing_up:
        for name, horizon in SOLVE_ONLY.items():
            extra.append(solve_only(name, QUICK_HORIZONS[name] if args.quick else horizon, args, checks))
    sweep = horizon_sweep(SWEEP_PROBLEM, args.horizon_sweep, args, checks) if args.horizon_sweep else None
    info["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    info["wall_seconds"] = time.perf_counter() - t_start
    print_report(results, extra, info, args, checks)
    if sweep is not None:
        print_sweep(sweep)
    print(f"total wall time {info['wall_seconds']:.0f} s")
    data = {
        "benchmark": "bench_rti",
        "machine": info,
        "arguments": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "problems": results,
        "solve_only": extra,
        "horizon_sweep": sweep,
        "checks": checks,
    }
    if args.json is not None:
        write_json(args.json, data)
        print(f"wrote {args.json}")
    return plain_json(data)


if __name__ == "__main__":
    main()
