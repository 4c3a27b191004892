"""``osqp-mpc``'s stage-wise QP on HPIPM (``qp_solver="hpipm"``) against its condensed QP on DAQP.

The two are the same strictly convex QP of one linearisation in other coordinates (the stage-wise
one keeps every state as a variable, the condensed one eliminates them), solved by an interior
point and by an exact active-set method: their plans agree to 1e-8 on a linear problem with phase
resets and terminal costs inside the horizon, a nonlinear one with a curved row, a chain of masses
with a wall, and a problem with mixed and terminal rows. Then the whole solvers: SQP's optima and
the real-time iteration's closed loops agree, a problem HPIPM cannot pose (declared soft rows) is
refused with the fix, and a linearisation whose hard QP is infeasible falls back to the condensed
soft QP.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import double_integrator_model, integrator_before_a_wall
from test_sqp import unicycle_around_a_disc

import ocp_toolbox as ot
from ocp_toolbox.errors import SolverOptionError
from solvers.osqp_mpc.backends import qp_solver_names
from solvers.osqp_mpc.sparse_qp import SparseStageQP

pytestmark = pytest.mark.skipif(
    "daqp" not in qp_solver_names() or not ca.has_conic("hpipm"), reason="needs DAQP and CasADi's hpipm plugin"
)
SAME_QP = 1e-8  # one QP, two exact-to-tolerance solvers (HPIPM's residuals at 1e-10, DAQP's active set)


def rows_ocp() -> ot.OCP:
    """A double integrator with a mixed row (a slew-like cap on ``v + 0.5 u``) and a terminal row (arrive slow)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=None,
        horizon=2.0,
        running_cost=(x[0] - 1.0) ** 2 + 0.1 * x[1] ** 2 + 0.1 * u**2,
        terminal_cost=10 * (x[0] - 1.0) ** 2,
        control_bounds=([-1.0], [1.0]),
        path_constraints=x[1] + 0.5 * u,
        path_bounds=([-np.inf], [0.4]),
        terminal_constraints=x[1],
        terminal_bounds=([-0.05], [0.05]),
        name="rows-double-integrator",
    )


#: Per case: the problem, the horizon, and whether the QP's plan is determined sharply. On the cart-pole's
#: exact-Hessian QP the condensed DAQP answer sits 3e-5 from the stage-wise optimum (HPIPM and CasADi's qrqp agree
#: to 3e-9) at an objective 1.5e-12 higher: a nearly flat direction, where the controls are compared through the
#: objective only.
CASES = {
    "lipm H=60 (resets, phase-end costs)": (lambda: ot.make_problem("lipm"), 60, True),
    "cartpole (nonlinear)": (lambda: ot.make_problem("cartpole-stabilization"), 30, False),
    "chain M=3 (wall rows)": (lambda: ot.make_problem("hanging-chain", masses=3), 15, True),
    "mixed and terminal rows": (rows_ocp, 20, True),
}


def stacked(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``(x_0, u_0, x_1, u_1, ..., x_H)``: the stage-wise QP's variables."""
    return np.concatenate([np.concatenate([x, u]) for x, u in zip(X[:-1], U)] + [X[-1]])


@pytest.mark.parametrize("case", list(CASES))
def test_the_stage_wise_qp_on_hpipm_equals_the_condensed_qp_on_daqp(case: str) -> None:
    build, H, sharp = CASES[case]
    ocp = build()
    solver = ot.make_solver("osqp-mpc", ocp, horizon=H, qp_solver="daqp")
    if solver.sqp is None:  # an affine-quadratic problem: its SQP path (one iteration) is what hpipm takes
        solver = ot.make_solver("osqp-mpc", ocp, horizon=H, qp_solver="hpipm")
    drv = solver.sqp
    ws = drv.workspace(0)
    x0 = ocp.initial_state
    X, U = drv.cold_start(x0, 0)
    zero = np.zeros((H, ocp.nx))
    lin = ws.linearize(X, U, zero, zero)
    ws.condense(lin)
    assert not lin.unusable, lin.unusable
    stage_wise = SparseStageQP(ocp, H, ws.layout, drv.rows)
    moved = x0 + 0.01 * np.arange(1, ocp.nx + 1) / ocp.nx  # a measured state off the plan's start
    data = stage_wise.assemble(lin.stages, lin.nodes, X, U)
    Xs, Us, status, stats = stage_wise.solve(data, moved)
    assert status is ot.Status.SOLVED, stats
    drv.sparse = False  # the condensed QP of the same linearisation, on DAQP
    Xd, Ud, dense_status, dense_stats, _ = drv.solve_qp(lin, moved)
    assert dense_status is ot.Status.SOLVED, dense_stats
    # The stage-wise QP by an exact active-set method (CasADi's qrqp) on the same data.
    exact = ca.conic("exact", "qrqp", {"h": stage_wise.h_sparsity, "a": stage_wise.a_sparsity}, {"print_iter": False})
    lbx, ubx = stage_wise.lbx.copy(), stage_wise.ubx.copy()
    lbx[: ocp.nx] = ubx[: ocp.nx] = moved
    h, a = data["h"], data["a"]
    ref = np.asarray(exact(h=h, a=a, g=data["g"], lba=data["lba"], uba=data["uba"], lbx=lbx, ubx=ubx)["x"]).ravel()
    np.testing.assert_allclose(stacked(Xs, Us), ref, rtol=0, atol=SAME_QP * max(1.0, float(np.abs(ref).max())))
    Hm = np.array(ca.densify(h))

    def objective(z: np.ndarray) -> float:
        return float(0.5 * z @ Hm @ z + data["g"] @ z)

    js, jd = objective(stacked(Xs, Us)), objective(stacked(Xd, Ud))
    assert abs(js - jd) <= 1e-10 * (1.0 + abs(jd)), (js, jd)
    if sharp:
        np.testing.assert_allclose(Us, Ud, rtol=0, atol=SAME_QP)
        np.testing.assert_allclose(Xs, Xd, rtol=0, atol=SAME_QP * max(1.0, float(np.abs(Xd).max())))


SOLVES = {
    "cartpole-stabilization": lambda: ot.make_problem("cartpole-stabilization"),
    "pendulum": lambda: ot.make_problem("pendulum"),
    "lipm": lambda: ot.make_problem("lipm"),
    # A curved row binding along an arc; HPIPM's interior point stops short (min step) on its first QPs, which
    # the condensed QP then answers (the driver's fallback).
    "unicycle": lambda: unicycle_around_a_disc(4.0, 0.5, (1.5, 0.02), (3.0, 0.0), "unicycle-larger-disc"),
}


@pytest.mark.parametrize("problem", list(SOLVES))
def test_sqp_from_the_default_guess_reaches_the_same_optimum_either_way(problem: str) -> None:
    ocp = SOLVES[problem]()
    H = 30 if problem != "unicycle" else None
    hpipm = ot.make_solver("osqp-mpc", ocp, qp_solver="hpipm", horizon=H)
    daqp = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", horizon=H)
    assert hpipm.qp_solver == "hpipm" and hpipm.sqp is not None  # an affine-quadratic problem takes SQP too
    a, b = hpipm.solve(ocp.initial_state), daqp.solve(ocp.initial_state)
    assert a.status is ot.Status.SOLVED and b.status is ot.Status.SOLVED, (a.stats, b.stats)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-8)  # both to kkt_tol on the same optimum
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-4)


@pytest.mark.parametrize("problem", ["cartpole-stabilization", "lipm"])
def test_the_real_time_iteration_runs_the_same_closed_loop_either_way(problem: str) -> None:
    ocp = SOLVES[problem]()
    hpipm = ot.make_solver("osqp-mpc", ocp, qp_solver="hpipm", horizon=30)
    daqp = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", horizon=30)
    starts = ocp.sample_initial_states(2, 0)
    ta = ot.simulate(ocp, hpipm.controller(), starts, n_phases=1, noise_scale=0.5, seed=1)
    tb = ot.simulate(ocp, daqp.controller(), starts, n_phases=1, noise_scale=0.5, seed=1)
    ma, mb = ot.evaluate(ocp, ta), ot.evaluate(ocp, tb)
    assert ma["success_rate"] == mb["success_rate"] == 1.0
    np.testing.assert_allclose(ma["cost"], mb["cost"], rtol=1e-6)


def test_declared_soft_rows_are_refused_with_the_fix() -> None:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    soft = ot.OCP(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=None,
        horizon=1.0,
        running_cost=ca.sumsqr(x) + u**2,
        path_constraints=x[0],
        path_bounds=([-np.inf], [0.5]),
        path_soft={0: (10.0, 1.0)},
    )
    with pytest.raises(SolverOptionError, match=r"hard rows only .* use qp_solver='daqp'"):
        ot.make_solver("osqp-mpc", soft, qp_solver="hpipm")


def test_an_infeasible_linearisation_falls_back_to_the_condensed_soft_qp() -> None:
    """A state already past a wall: no control in the box meets the rows, so HPIPM fails and the soft QP answers.

    One QP (the real-time iteration's call), compared with the linear MPC's soft QP from the same state.
    """
    wall = integrator_before_a_wall()
    ctrl = ot.make_solver("osqp-mpc", wall, qp_solver="hpipm").controller()
    ctrl(np.array([0.0, 0.0]), 0)  # feasible: the plan to shift
    assert ctrl.last_status == (ot.Status.SOLVED,)  # the first call runs SQP to convergence
    past = np.array([0.8, 1.0])  # past the wall and moving away from it
    ctrl.prepare(1)
    u_rti = ctrl(past, 1)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    note = ctrl.last_plans[0].stats.get("note", "")
    assert "HPIPM ended" in note and "solved condensed" in note, note
    linear = ot.make_solver("osqp-mpc", wall).solve(past)
    assert linear.status is ot.Status.SOFT_FALLBACK
    np.testing.assert_allclose(u_rti, linear.u[0], rtol=0, atol=1e-6)  # the linearisation of a linear model is exact


def test_hpipms_own_settings_reach_it_and_a_qp_it_stops_short_on_is_answered_condensed() -> None:
    """With ``qp_solver="hpipm"``, ``solver_options`` are HPIPM's: one iteration solves no QP; the condensed does."""
    ocp = ot.make_problem("cartpole-stabilization")
    starved = ot.make_solver("osqp-mpc", ocp, qp_solver="hpipm", horizon=20, solver_options={"iter_max": 1})
    plain = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", horizon=20)
    ctrl, ref = starved.controller(), plain.controller()
    x = ocp.initial_state
    np.testing.assert_allclose(ctrl(x, 0), ref(x, 0), rtol=0, atol=1e-6)  # SQP to convergence, every QP condensed
    ctrl.prepare(1)
    ctrl(x, 1)
    note = ctrl.last_plans[0].stats.get("note", "")
    assert "HPIPM ended iteration limit (hpipm 1); solved condensed" in note, note
