"""Cold starts of ``osqp-mpc``'s SQP from another backend's plan (``initial_guess="ipopt-ms"``).

The held-out problem: a pendulum as a discrete-time (Euler) map, hanging at 0, started at 2.5 rad
with ``|u| <= 3`` and brought to rest (``x_N = 0``, a terminal equality) in 5 s, so it must pump
energy out over several swings. From the default guess alone SQP does not get there; from
``ipopt-ms``'s plan (``initial_guess``, or the default ``restart_from`` after ``restart_after``
iterations) it converges to ``ipopt-ms``'s optimum (the reference, solved tight).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import integrator_before_a_wall

import ocp_toolbox as ot
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

IPOPT_TIGHT = {"tol": 1e-12, "acceptable_tol": 1e-12}


def pendulum_brought_to_rest(theta0: float = 2.5, horizon: float = 5.0) -> ot.OCP:
    """The discrete-time pendulum (dt 0.05 s) from ``theta0`` at rest to ``x_N = 0`` in ``horizon`` seconds."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    dt = 0.05
    step = ca.vertcat(x[0] + dt * x[1], x[1] + dt * (-9.81 * ca.sin(x[0]) - 0.1 * x[1] + u))
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=step,
        dt=dt,
        phase_duration=None,
        horizon=horizon,
        running_cost=ca.sumsqr(x) + 0.1 * u**2,
        terminal_cost=ca.sumsqr(x),
        control_bounds=([-3.0], [3.0]),
        terminal_constraints=x,
        terminal_bounds=([0.0, 0.0], [0.0, 0.0]),
        discretization="discrete",
        initial_state=[theta0, 0.0],
        name="pendulum-brought-to-rest",
    )


def test_from_ipopts_plan_sqp_converges_where_the_default_guess_does_not() -> None:
    ocp = pendulum_brought_to_rest()
    want = ot.make_solver("ipopt-ms", ocp, solver_options=IPOPT_TIGHT).solve(ocp.initial_state)
    assert want.status is Status.SOLVED
    alone = ot.make_solver("osqp-mpc", ocp, restart_from=None).solve(ocp.initial_state)
    # From the default guess every QP falls back to its soft version, and SQP reaches a point of local infeasibility:
    # the softened subproblems' fixed point, with the terminal equality broken. Said so, well before the iteration
    # limit (it ran all 100 iterations before the S-l1-QP line search).
    assert alone.status is Status.SOFT_FALLBACK and "restarted_from" not in alone.stats
    assert alone.stats["sqp_iterations"] < 30 and np.abs(alone.x[-1]).max() > 0.1
    # The defaults: restarted from ipopt-ms's plan when the first run ends unsolved, converged, and said so.
    default = ot.make_solver("osqp-mpc", ocp).solve(ocp.initial_state)
    assert default.status is Status.SOLVED, default.stats
    assert default.stats["restarted_from"] == "ipopt-ms" and default.stats["sqp_iterations"] <= 30
    assert len(default.stats["kkt_history"]) == default.stats["sqp_iterations"]
    assert "restarted from the ipopt-ms plan" in default.stats["note"]
    assert abs(default.cost - want.cost) <= 1e-6 * max(1.0, abs(want.cost))
    guessed = ot.make_solver("osqp-mpc", ocp, initial_guess="ipopt-ms").solve(ocp.initial_state)
    assert guessed.status is Status.SOLVED, guessed.stats
    assert guessed.stats["sqp_iterations"] <= 3
    assert guessed.stats["guess_solver"] == "ipopt-ms" and guessed.stats["guess_status"] == "solved"
    assert guessed.stats["guess_time"] > 0.0
    assert abs(guessed.cost - want.cost) <= 1e-6 * max(1.0, abs(want.cost))
    assert np.abs(guessed.u - want.u).max() <= 1e-3
    assert np.abs(guessed.x[-1]).max() <= 1e-6  # the terminal equality


def test_in_closed_loop_only_the_first_call_pays_for_the_guess() -> None:
    """The guess starts the loop's first SQP; later calls warm start from the shifted plan (the RTI)."""
    ocp = pendulum_brought_to_rest(theta0=1.0, horizon=3.0)
    solver = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", initial_guess="ipopt-ms")
    guessing = solver.sqp.guessers["ipopt-ms"]
    calls = []
    solve = guessing.solve
    guessing.solve = lambda *a, **k: calls.append(a) or solve(*a, **k)
    ctrl = solver.controller()
    x = np.asarray(ocp.initial_state, dtype=float)
    for k in range(5):
        u = ctrl(x, k)
        assert np.isfinite(u).all()
        x = np.asarray(ocp.step(x, u, ocp.parameter_values[0])).ravel()
    assert len(calls) == 1


def test_a_guess_that_is_not_a_backend_or_refuses_the_problem_is_refused_when_built() -> None:
    ocp = pendulum_brought_to_rest()
    with pytest.raises(SolverOptionError, match="ipopt-ms"):
        ot.make_solver("osqp-mpc", ocp, initial_guess="ipopt")
    with pytest.raises(SolverOptionError, match="restart_from"):
        ot.make_solver("osqp-mpc", ocp, restart_from="ipopt")
    refused = ot.refused_solvers(ocp)
    if "cvxpy-mpc" in refused:
        with pytest.raises(Exception, match="cvxpy-mpc"):
            ot.make_solver("osqp-mpc", ocp, initial_guess="cvxpy-mpc")


def test_where_the_restart_has_no_plan_the_first_run_goes_on() -> None:
    """A restart backend that refuses the problem: the note says why, and SQP continues from where it was."""
    from test_sqp import unicycle_around_a_disc

    ocp = unicycle_around_a_disc()
    if "cvxpy-mpc" not in ot.refused_solvers(ocp):
        pytest.skip("cvxpy-mpc is not installed here, or takes this problem")
    plain = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", restart_from=None).solve(ocp.initial_state)
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", restart_from="cvxpy-mpc", restart_after=1).solve(
        ocp.initial_state
    )
    assert plain.status is Status.SOLVED and sol.status is Status.SOLVED
    assert "cvxpy-mpc could not be built" in sol.stats["note"] and "restarted_from" not in sol.stats
    # Not the same iterates (the second run starts its merit penalty and line-search memory afresh), the same optimum.
    assert abs(sol.stats["sqp_iterations"] - plain.stats["sqp_iterations"]) <= 3
    assert sol.cost == pytest.approx(plain.cost, abs=1e-8)
    np.testing.assert_allclose(sol.u, plain.u, atol=1e-4)  # the KKT tolerance 1e-6 on a flat optimum


def test_the_soft_qp_is_set_up_once_and_takes_each_linearisation_in_place(monkeypatch) -> None:
    """Every QP of this start falls back to its soft version: the soft adapter is built once, then updated.

    Against the same SQP with a soft adapter set up afresh at every iteration: the same iterates.
    """
    from solvers.osqp_mpc.qp_workspace import QPWorkspace

    ocp = pendulum_brought_to_rest()
    opts = {"qp_solver": "daqp", "restart_from": None, "sqp_max_iter": 6}
    reused = ot.make_solver("osqp-mpc", ocp, **opts)
    built = reused.build_count  # the compiled horizon model, where no earlier solver left it on the problem
    sol = reused.solve(ocp.initial_state)
    assert sol.stats["sqp_iterations"] == 6 and sol.status is Status.ITERATION_LIMIT
    assert reused.build_count - built == 2  # one hard and one soft adapter for all six QPs
    fresh_soft = QPWorkspace.soft_adapter

    soft_qps = []

    def set_up_afresh(self, off):
        if off.soft_stale:
            off.soft = None
        soft_qps.append(off)
        return fresh_soft(self, off)

    monkeypatch.setattr(QPWorkspace, "soft_adapter", set_up_afresh)
    fresh = ot.make_solver("osqp-mpc", ocp, **opts)
    built = fresh.build_count
    want = fresh.solve(ocp.initial_state)
    assert len(soft_qps) >= 5 and fresh.build_count - built == 1 + len(soft_qps)  # one hard, a soft one per QP
    np.testing.assert_allclose(sol.u, want.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sol.stats["kkt_history"], want.stats["kkt_history"], rtol=1e-6)


def test_from_a_start_whose_first_qps_are_infeasible_sqp_reaches_ipopts_optimum() -> None:
    """S-l1-QP: the first linearisations' hard QPs have no solution (their soft QPs answer), the NLP has one."""
    ocp = pendulum_brought_to_rest(theta0=1.5, horizon=3.0)
    solver = ot.make_solver("osqp-mpc", ocp, restart_from=None)
    statuses = []
    solve_qp = solver.sqp.solve_qp

    def recorded(lin, x0):
        out = solve_qp(lin, x0)
        statuses.append(out[2])
        return out

    solver.sqp.solve_qp = recorded
    sol = solver.solve(ocp.initial_state)
    want = ot.make_solver("ipopt-ms", ocp, solver_options=IPOPT_TIGHT).solve(ocp.initial_state)
    assert statuses[:3].count(Status.SOFT_FALLBACK) >= 2  # the linearisations about the first iterates are infeasible
    assert sol.status is Status.SOLVED and sol.stats["sqp_iterations"] <= 30, sol.stats
    assert abs(sol.cost - want.cost) <= 1e-6 * max(1.0, abs(want.cost))
    assert np.abs(sol.x[-1]).max() <= 1e-6  # the terminal equality holds


def test_where_no_control_meets_the_rows_sqp_stops_at_the_softened_optimum_as_the_linear_mpc_does() -> None:
    """An affine-quadratic problem from a start past a wall, through SQP (``qp_solver="hpipm"`` takes it that way).

    Every QP falls back to its soft version: SQP takes the soft step whole (the merit prices the rows at the
    soft QP's penalty) and stops at the fixed point, with the linear MPC's soft answer and status.
    """
    wall = integrator_before_a_wall()
    start = [0.8, 1.0]
    linear = ot.make_solver("osqp-mpc", wall).solve(start)
    sqp = ot.make_solver("osqp-mpc", wall, qp_solver="hpipm", restart_from=None).solve(start)
    assert linear.status is Status.SOFT_FALLBACK and sqp.status is Status.SOFT_FALLBACK, sqp.stats
    assert sqp.stats["sqp_iterations"] <= 3 and sqp.stats["line_search_steps"] == 0
    np.testing.assert_allclose(sqp.u, linear.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sqp.cost, linear.cost, rtol=1e-9)
