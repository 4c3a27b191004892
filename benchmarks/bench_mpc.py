"""Time per control call of ``osqp-mpc`` (every QP solver here) against ``cvxpy-mpc`` on the LIPM.

One run, one machine: the LIPM walking problem (CoP box +-0.075, optionally the velocity
constraint), horizon 60, a noiseless closed loop of 140 steps (4 phases) from the nominal
start, every configuration driven through the same loop. Set-up (condensing, solver
workspaces, cvxpy canonicalisation) is done for every phase offset before the timed loop
(``prepare``) and reported apart. Each configuration runs ``--repeats`` loops; the table
gives the median and p99 over all timed calls, and the ratio of ``cvxpy-mpc``'s median to
each median. The first control of every call is checked against ``cvxpy-mpc``'s. ``cvxpy-mpc`` runs
twice: with ``direct_resolve=False`` (cvxpy's ``Problem.solve`` at every call) and on its defaults
(direct re-solves, the same answers bit for bit: its ``max |du0|`` is 0.0). The ``lqr``
controller (precomputed gains, no constraints: a floor for the cost of a call through the
same loop) is timed the same way and reported below the table.

With ``--osqp-profile``, the default OSQP's timed loops are run once more with OSQP's own timers
read after every solve (``res.info``: ADMM, polishing, data update, iterations), and the table is
followed by where each call's time goes; the timers are read outside the table's timings.

Usage::

    python benchmarks/bench_mpc.py [--steps 140] [--horizon 60] [--repeats 3] [--v-min 1.0] [--osqp-profile]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import time
import warnings

import numpy as np

import ocp_toolbox as ot
from problems import lipm
from solvers.osqp_mpc.backends import qp_solver_names


def run_loop(ocp: ot.OCP, ctrl: ot.Controller, steps: int) -> tuple[np.ndarray, np.ndarray, set[str]]:
    """A plain closed loop; returns the wall time of every controller call, the controls and the statuses seen."""
    x = ocp.initial_state.copy()
    ctrl.reset()
    times = np.empty(steps)
    controls = np.empty((steps, ocp.nu))
    statuses: set[str] = set()
    gc.disable()
    try:
        for k in range(steps):
            t0 = time.perf_counter()
            u = ctrl(x, k)
            times[k] = time.perf_counter() - t0
            controls[k] = u
            statuses.update(s.value for s in ctrl.last_status)
            x = np.array(ocp.step(x, u, ocp.parameter(k % ocp.N))).reshape(-1)
            if k % ocp.N == ocp.N - 1:
                x = np.array(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
    finally:
        gc.enable()
    return times, controls, statuses


#: OSQP's ``info.status_polish`` codes (osqp >= 1.0, ``osqp_api_constants.h``).
POLISH_STATUS = {1: "polished", 0: "not performed", -1: "polish failed", -2: "linear system error",
                 2: "no active set found"}  # fmt: skip


def osqp_profile(ocp: ot.OCP, ctrl: ot.Controller, steps: int) -> None:
    """Print where the default OSQP's calls spend their time, from OSQP's own timers of one more timed loop."""
    import osqp

    infos = []
    solve = osqp.OSQP.solve

    def recording(self, *args, **kwargs):
        result = solve(self, *args, **kwargs)
        infos.append(result.info)
        return result

    osqp.OSQP.solve = recording
    try:
        times = run_loop(ocp, ctrl, steps)[0]
    finally:
        osqp.OSQP.solve = solve
    us = lambda values: float(np.median(values)) * 1e6  # noqa: E731
    run_time = [i.run_time for i in infos]
    iters = np.array([i.iter for i in infos])
    polish = {}
    for i in infos:
        name = POLISH_STATUS.get(int(i.status_polish), str(i.status_polish))
        polish[name] = polish.get(name, 0) + 1
    print(f"\nwhere the default OSQP's calls go ({len(infos)} solves in {steps} calls; medians, OSQP's own timers):")
    print(f"  controller call            {us(times):8.1f} us")
    print(f"  OSQP run_time              {us(run_time):8.1f} us")
    print(f"    ADMM (solve_time)        {us([i.solve_time for i in infos]):8.1f} us")
    print(f"    polishing                {us([i.polish_time for i in infos]):8.1f} us  ({polish})")
    print(f"    data update              {us([i.update_time for i in infos]):8.1f} us")
    print(f"  outside OSQP               {us(times) - us(run_time):8.1f} us  (the state's QP data, warm start, checks)")
    print(
        f"  iterations                 median {np.median(iters):.0f} (min {iters.min()}, max {iters.max()}), "
        f"{us([i.solve_time / max(i.iter, 1) for i in infos]):.2f} us each"
    )


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=140)
    parser.add_argument("--horizon", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--v-min", type=float, default=None, help="add the velocity constraint v >= V_MIN")
    parser.add_argument("--solvers", nargs="*", default=None, help="QP solvers to time (default: all here)")
    parser.add_argument(
        "--osqp-profile", action="store_true", help="after the table, where the default OSQP's call time goes"
    )
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")

    ocp = lipm.walking_ocp(v_min=args.v_min)
    configs: list[tuple[str, str, dict]] = []
    for qp in args.solvers or qp_solver_names():
        interface = "direct" if qp in ("osqp", "daqp", "proxqp") else "qpsolvers"
        configs.append((f"osqp-mpc qp_solver={qp} ({interface})", "osqp-mpc", {"qp_solver": qp}))
    has_cvxpy = importlib.util.find_spec("cvxpy") is not None
    if has_cvxpy:
        # cvxpy's Problem.solve at every call first (the baseline of the default's direct re-solves), then the
        # default, the last row: the reference of the ratio and du0 columns (0.0 on the row above: the same answers).
        configs.append(("cvxpy-mpc (CLARABEL, Problem.solve)", "cvxpy-mpc", {"direct_resolve": False}))
        configs.append(("cvxpy-mpc (CLARABEL, direct re-solves)", "cvxpy-mpc", {}))

    rows = []
    reference = None
    profiled = None
    for label, name, opts in configs:
        solver = ot.make_solver(name, ocp, horizon=args.horizon, **opts)
        setup = solver.prepare()
        ctrl = solver.controller()
        run_loop(ocp, ctrl, min(args.steps, ocp.N))  # one untimed phase: caches and warm starts as in steady use
        times, controls, statuses = [], None, set()
        for _ in range(args.repeats):
            t, controls, st = run_loop(ocp, ctrl, args.steps)
            times.append(t)
            statuses |= st
        t = np.concatenate(times)
        rows.append([label, setup, np.median(t), np.percentile(t, 99), controls, statuses])
        if name == "cvxpy-mpc" and not opts:
            reference = controls
        if args.osqp_profile and opts.get("qp_solver") == "osqp":
            profiled = ctrl
        print(f"  done: {label}: median {np.median(t) * 1e6:.0f} us", flush=True)

    lqr = ot.make_solver("lqr", ocp, horizon=args.horizon)
    lqr.prepare()
    lqr_ctrl = lqr.controller()
    run_loop(ocp, lqr_ctrl, min(args.steps, ocp.N))
    lqr_times = np.concatenate([run_loop(ocp, lqr_ctrl, args.steps)[0] for _ in range(args.repeats)])

    cvx_median = rows[-1][2] if has_cvxpy else None
    header = (
        f"LIPM, box +-0.075{'' if args.v_min is None else f', v >= {args.v_min}'}, horizon {args.horizon}, "
        f"{args.steps} closed-loop steps x {args.repeats} repeats"
    )
    print()
    print(header)
    print(
        f"| {'configuration':44s} | {'setup s':>7s} | {'median us':>9s} | {'p99 us':>8s} | "
        f"{'cvxpy/this':>10s} | {'max |du0| vs cvxpy':>18s} | statuses"
    )
    print(f"|{'-' * 46}|{'-' * 9}|{'-' * 11}|{'-' * 10}|{'-' * 12}|{'-' * 20}|---------")
    for label, setup, med, p99, controls, statuses in rows:
        ratio = f"{cvx_median / med:10.1f}" if cvx_median else f"{'-':>10s}"
        diff = f"{np.abs(controls - reference).max():18.1e}" if reference is not None else f"{'-':>18s}"
        print(
            f"| {label:44s} | {setup:7.2f} | {med * 1e6:9.1f} | {p99 * 1e6:8.1f} | {ratio} | {diff} | "
            f"{', '.join(sorted(statuses))}"
        )
    best = min((row for row, (_, name, _) in zip(rows, configs) if name == "osqp-mpc"), key=lambda r: r[2])
    print()
    print(
        f"lqr controller (gains only, ignores the box): median {np.median(lqr_times) * 1e6:.1f} us, "
        f"p99 {np.percentile(lqr_times, 99) * 1e6:.1f} us"
    )
    print(f"fastest: {best[0]}: median {best[2] * 1e6:.1f} us (target <= 100 us)", end="")
    if cvx_median:
        print(f", {cvx_median / best[2]:.1f}x faster than cvxpy-mpc (target >= 30x)")
    else:
        print()
    if profiled is not None:
        osqp_profile(ocp, profiled, args.steps)
    elif args.osqp_profile:
        print("\n--osqp-profile: the default OSQP was not timed (add osqp to --solvers)")


if __name__ == "__main__":
    main()
