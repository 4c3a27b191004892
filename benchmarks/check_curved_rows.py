"""SQP where a curved constraint row binds: each Hessian model and QP solver against IPOPT.

Three obstacle problems (the unicycle of ``tests/test_sqp.py``, the unicycle past a larger disc of
``tests/test_sqp_curved_rows.py``, the car of ``check_car_obstacle.py``), each from the default
cold start: ``ipopt-ms`` (tight tolerance) as the reference, then ``osqp-mpc`` under each Hessian
model with each QP solver, without the restart from ipopt-ms's plan (``restart_from=None``: SQP's
own convergence). Prints the status, SQP iterations, cost minus IPOPT's, the last KKT
residuals and the wall time of one solve (after a warm-up solve; times are one machine's)::

    python benchmarks/check_curved_rows.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import ocp_toolbox as ot

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # the problems are the tests' (which import each other by name)
from test_sqp import unicycle_around_a_disc  # noqa: E402
from test_sqp_curved_rows import unicycle_past_a_larger_disc  # noqa: E402

from benchmarks.bench_sqp_cold_starts import timed_solve  # noqa: E402
from benchmarks.check_car_obstacle import car_ocp  # noqa: E402

PROBLEMS = {
    "unicycle-disc": unicycle_around_a_disc,
    "unicycle-larger-disc": unicycle_past_a_larger_disc,
    "car": car_ocp,
}
QP_SOLVERS = ("osqp", "daqp", "proxqp")


def main() -> None:
    from solvers.osqp_mpc.backends import qp_solver_names

    available = [q for q in QP_SOLVERS if q in qp_solver_names()]
    for name, build in PROBLEMS.items():
        ocp = build()
        ref = ot.make_solver("ipopt-ms", ocp, solver_options={"tol": 1e-12, "acceptable_tol": 1e-12})
        want = ref.solve(ocp.initial_state)
        print(f"{name}: ipopt-ms {want.status}, cost {want.cost:.8f}, {want.stats.get('iterations')} iterations")
        for hessian in ("gauss-newton", "exact"):
            for qp in available:
                # SQP's own convergence under each Hessian model: no restart from ipopt-ms's plan.
                solver = ot.make_solver("osqp-mpc", ocp, qp_solver=qp, hessian=hessian, restart_from=None)
                sol, seconds = timed_solve(solver, np.asarray(ocp.initial_state, dtype=float))
                kkt = " ".join(f"{v:.0e}" for v in sol.stats.get("kkt_history", [])[-3:])
                gap = sol.cost - want.cost if np.isfinite(sol.cost) else np.nan
                print(
                    f"  {hessian:>12} {qp:>7}: {str(sol.status):<16} {sol.stats.get('sqp_iterations'):>3} it, "
                    f"cost - ipopt {gap:+.1e}, last KKT {kkt}, {1e3 * seconds:.1f} ms"
                )


if __name__ == "__main__":
    main()
