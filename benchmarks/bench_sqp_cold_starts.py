"""SQP ``solve()`` from cold starts against ``ipopt-ms``: every nonlinear registry problem and held-out ones.

For each problem, from its nominal start and its default horizon (the cart-pole stabilisation at
50 samples, as ``bench_rti.py`` runs it): ``ipopt-ms`` solved tight (tol 1e-12) is the reference
(its default-tolerance solve timed beside); ``osqp-mpc`` as a newcomer calls it (default options:
``hessian="auto"``, OSQP, the ``"terminal"`` guess), with DAQP, and with
``initial_guess="ipopt-ms"`` (SQP from the interior-point plan). By default a cold start that has not
converged in ``restart_after`` (20) iterations, or ended sooner unsolved, restarts from ``ipopt-ms``'s plan
(``restart_from``); the rows say where it did. Prints the status, SQP
iterations, cost minus the reference's (each plan's controls priced on the model's rollout,
``ocp.plan_cost``), the Hessian model ``"auto"`` chose, and one solve's wall
time after a warm-up solve (one machine's times; compare within a run)::

    python benchmarks/bench_sqp_cold_starts.py

Held out (not registry problems, written for the tests): the unicycle past a larger disc
(a binding non-convex path row, ``tests/test_sqp_curved_rows.py``), the kinematic car past a disc
(``check_car_obstacle.py``) and the discrete-time pendulum brought to rest from 2.5 rad (a terminal
equality, ``tests/test_sqp_cold_start.py``). The goal of issue 34 is ``SOLVED`` within 30
iterations at the reference's cost (1e-6) from the default guess, on every row.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import ocp_toolbox as ot

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [
    str(ROOT),
    str(ROOT / "tests"),
]  # the held-out problems are the tests' (which import each other by name)
from test_sqp_cold_start import pendulum_brought_to_rest  # noqa: E402
from test_sqp_curved_rows import unicycle_past_a_larger_disc  # noqa: E402

from benchmarks.check_car_obstacle import car_ocp  # noqa: E402

HORIZONS = {"cartpole-stabilization": 50}
HELD_OUT: dict[str, Callable[[], ot.OCP]] = {
    "unicycle-larger-disc": unicycle_past_a_larger_disc,
    "car-obstacle": car_ocp,
    "pendulum-brought-to-rest": pendulum_brought_to_rest,
}
VARIANTS = {"default": {}, "daqp": {"qp_solver": "daqp"}, "guess ipopt-ms": {"initial_guess": "ipopt-ms"}}


def timed_solve(solver: ot.Solver, x0: np.ndarray) -> tuple[ot.Solution, float]:
    """One solve after a warm-up solve (the first one sets the QP solvers up); its wall seconds."""
    solver.solve(x0)
    t0 = time.perf_counter()
    sol = solver.solve(x0)
    return sol, time.perf_counter() - t0


def priced(ocp: ot.OCP, x0: np.ndarray, sol: ot.Solution) -> float:
    """The cost of the plan's controls on the model's own rollout (both backends' plans priced alike)."""
    return float(ocp.plan_cost(x0, sol.u, 0)[1])


def main() -> int:
    problems: dict[str, Callable[[], ot.OCP]] = {
        name: (lambda name=name: ot.make_problem(name))
        for name in ot.available_problems()
        if name not in ("lipm", "point-mass-wall")  # the linear ones: SQP is one QP there
    }
    problems.update(HELD_OUT)
    misses = []
    for name, build in problems.items():
        ocp = build()
        H = HORIZONS.get(name, ocp.default_horizon)
        x0 = np.asarray(ocp.initial_state, dtype=float)
        want = ot.make_solver("ipopt-ms", ocp, horizon=H, solver_options={"tol": 1e-12, "acceptable_tol": 1e-12})
        ref = want.solve(x0)
        ref_cost = priced(ocp, x0, ref)
        plain, seconds = timed_solve(ot.make_solver("ipopt-ms", ocp, horizon=H), x0)
        print(
            f"{name} (H = {H}): ipopt-ms tight {ref.status}, cost {ref_cost:.8f}, {ref.stats.get('iterations')} it; "
            f"default tolerance {plain.stats.get('iterations')} it, {1e3 * seconds:.1f} ms"
        )
        for label, options in VARIANTS.items():
            solver = ot.make_solver("osqp-mpc", ocp, horizon=H, **options)
            sol, seconds = timed_solve(solver, x0)
            gap = priced(ocp, x0, sol) - ref_cost
            it = sol.stats.get("sqp_iterations")
            print(
                f"  osqp-mpc {label:<15} {str(sol.status):<16} {it:>3} it, cost - ref {gap:+.1e}, "
                f"hessian {solver.hessian}, {1e3 * seconds:.1f} ms"
                + (f", restarted from {sol.stats['restarted_from']}" if "restarted_from" in sol.stats else "")
            )
            met = sol.status is ot.Status.SOLVED and it <= 30 and gap <= 1e-6 * max(1.0, abs(ref_cost))
            if label == "default" and not met:
                misses.append(name)
    print(f"default options miss the goal (SOLVED, <= 30 it, cost within 1e-6) on: {', '.join(misses) or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
