"""Closed-loop timing of the ``ipopt-ms`` backend on the LIPM walking problem.

Runs the receding-horizon controller (horizon 60 by default, crossing one phase reset)
for 140 steps (4 footsteps) from the nominal start, noiseless, once started cold at every
call (``warm_start=False``) and once warm started from the shifted previous plan (primal and
dual, ``warm_start=True``), and prints the wall time per control call (median, p95, max) and
IPOPT's iteration counts. The NLPs of every phase offset are built before the clock starts
(``prepare()``; their build time is printed).

The objects alive after set-up are frozen out of Python's garbage collector (``gc.freeze``):
with torch imported a full collection takes ~70 ms and would land in some call at random;
``--no-gc-freeze`` keeps that in.

The loop is a plain one (``x+ = step(x, u)``, the reset at each phase end), independent of
the toolbox's shared simulator. Timings on a shared machine are noisy: repeat a run before
reading much into a difference of a few tenths of a millisecond.

Usage::

    python benchmarks/bench_ipopt_ms.py [--horizon 60] [--steps 140] [--v-min 1.0] [--cop-limit 0.075]
                                        [--dv -0.3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

import ocp_toolbox as ot
from problems import lipm


def closed_loop(solver: ot.Solver, x0: np.ndarray, steps: int) -> dict[str, np.ndarray]:
    """Run the receding-horizon controller for ``steps`` samples with a plain loop.

    Returns
    -------
    dict
        ``time`` (wall s per call), ``cpu`` (process CPU s per call), ``iterations``, ``status``
        (strings), ``x`` (states) and ``u``.
    """
    ocp = solver.ocp
    ctrl = solver.controller()
    ctrl.reset()
    x = np.array(x0, dtype=float)
    times, cpu, iters, statuses, xs, us = [], [], [], [], [x.copy()], []
    for k in range(steps):
        c0 = time.process_time()
        t0 = time.perf_counter()
        u = ctrl(x, k)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        sols = ctrl.last_plans
        iters.append(sols[0].stats.get("iterations", -1) if sols else -1)
        statuses.append(str(ctrl.last_status[0]))
        x = np.array(ocp.step(x, u, ocp.parameter(k % ocp.N))).reshape(-1)
        if k % ocp.N == ocp.N - 1:
            x = np.array(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
        xs.append(x.copy())
        us.append(np.asarray(u, dtype=float).copy())
    return {
        "time": np.array(times),
        "cpu": np.array(cpu),
        "iterations": np.array(iters),
        "status": np.array(statuses),
        "x": np.array(xs),
        "u": np.array(us),
    }


def main(argv: list[str] | None = None) -> int:
    """Print the benchmark table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=60)
    parser.add_argument("--steps", type=int, default=140)
    parser.add_argument("--cop-limit", type=float, default=0.075, help="CoP box half-width (inf for none)")
    parser.add_argument("--v-min", type=float, default=None, help="velocity constraint (default none)")
    parser.add_argument("--dv", type=float, default=0.0, help="offset of both start velocities from the nominal")
    parser.add_argument("--repeats", type=int, default=1, help="run each mode this many times, report all calls")
    parser.add_argument(
        "--no-gc-freeze", action="store_true", help="leave Python's garbage collector as it is (see the module notes)"
    )
    args = parser.parse_args(argv)

    ocp = lipm.walking_ocp(cop_limit=args.cop_limit, v_min=args.v_min)
    # Warm starts are an option of the solver: one solver per mode, each prepared before the clock starts.
    solvers = {warm: ot.make_solver("ipopt-ms", ocp, horizon=args.horizon, warm_start=warm) for warm in (False, True)}
    solver = solvers[True]
    build = {warm: s.prepare() for warm, s in solvers.items()}
    print(
        f"ipopt-ms on {ocp.name}: horizon {args.horizon}, {args.steps} steps, CoP box +-{args.cop_limit:g}, "
        f"v_min {args.v_min}, linear-quadratic={solver.linear_quadratic}"
    )
    x0 = ocp.initial_state.copy()
    x0[2:4] += args.dv
    print(f"start {np.round(x0, 4).tolist()}")
    layouts = len({solver.ocp.horizon_layout(i, args.horizon).key for i in range(ocp.n_offsets)})
    print(
        f"{layouts} layouts; prepare() took {build[False]:.2f} s with warm_start=False, {build[True]:.2f} s with "
        "warm_start=True (which also builds the warm-start NLPs)"
    )
    if not args.no_gc_freeze:
        # torch (imported by ocp_toolbox) brings ~170k objects: a full collection costs ~70 ms, a spike that has
        # nothing to do with the solver. Freezing the objects that exist after set-up takes them out of collections.
        gc.collect()
        gc.freeze()
        print("gc.freeze() after set-up (pass --no-gc-freeze to keep full collections inside the timings)")
    print(
        f"{'mode':<6} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'cpu med ms':>11} {'iter median':>12} "
        f"{'iter mean':>10} {'iter max':>9} statuses"
    )
    for warm in (False, True):
        runs = [closed_loop(solvers[warm], x0, args.steps) for _ in range(args.repeats)]
        t = np.concatenate([r["time"] for r in runs]) * 1e3
        cpu = np.concatenate([r["cpu"] for r in runs]) * 1e3
        it = np.concatenate([r["iterations"] for r in runs])
        st = np.concatenate([r["status"] for r in runs])
        names, counts = np.unique(st, return_counts=True)
        summary = ", ".join(f"{n}: {c}" for n, c in zip(names, counts))
        print(
            f"{'warm' if warm else 'cold':<6} {np.median(t):>10.2f} {np.percentile(t, 95):>8.2f} {t.max():>8.2f} "
            f"{np.median(cpu):>11.2f} {np.median(it):>12.0f} {it.mean():>10.2f} {it.max():>9d} {summary}"
        )
    print(
        "(wall and process-CPU time per controller call, including the shift and the plan's simulation; "
        "on a shared machine wall times are noisy, the CPU column less so)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
