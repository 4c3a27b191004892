"""Time-invariant problems (``phase_duration=None``): the horizon rule without phases, every backend, the analytic LQ.

The problems are built with ``phase_duration=None`` (the double integrator and the planar point
mass by the shared factories of ``conftest.py``, the cart-pole here); the expected values
come from the OCP's own functions summed by hand, and from a finite-horizon Riccati
recursion written in numpy.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import IPOPT_TOL, QP_TOL, ROUND_OFF, SAME_STEPS, double_integrator, planar_point_mass

import ocp_toolbox as ot
from problems.cartpole import cartpole_dynamics

ACCEPTING = ("lqr", "ipopt-ms", "osqp-mpc", "cvxpy-mpc")
LINEAR_MPC = ("ipopt-ms", "osqp-mpc", "cvxpy-mpc")
HAND_SUM = 1e-13  # 45 stage costs and a terminal cost summed by hand
# The same receding-horizon problem at another sample index: lqr repeats its arithmetic, the others their tolerance.
SAMPLE_INDEX_TOL = {"lqr": 0.0, "ipopt-ms": IPOPT_TOL, "osqp-mpc": QP_TOL, "cvxpy-mpc": QP_TOL}
IPOPT_REPEAT = 1e-8  # IPOPT on the same NLP from the same cold start, for another sample index
FORWARD_PLAN = 1e-10  # the hand recursion's gains applied forward over the horizon: round-off grows along the plan
MPC_PLAN = 1e-5  # IPOPT, OSQP and cvxpy at their default tolerances against the Riccati plan, control by control


def wall_ocp(goal=(1.5, 1.0), horizon: float = 1.0, dt: float = 0.05, wall: float = 1.0) -> ot.OCP:
    """A planar point mass pulled to a goal behind the wall ``px <= wall``; no phases, the goal a parameter."""
    return planar_point_mass(dt=dt, T=horizon, time_invariant=True, goal=goal, wall=wall, name="wall-time-invariant")


def cartpole_ocp(horizon: float = 1.0, dt: float = 0.05) -> ot.OCP:
    """Cart-pole balancing (nonlinear dynamics) without phases."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    running = x[0] ** 2 + 10 * (1 - ca.cos(x[1])) + 0.1 * x[2] ** 2 + 0.1 * x[3] ** 2 + 0.01 * u[0] ** 2
    terminal = 10 * x[0] ** 2 + 50 * (1 - ca.cos(x[1])) + x[2] ** 2 + x[3] ** 2
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=cartpole_dynamics(x, u),
        dt=dt,
        phase_duration=None,
        horizon=horizon,
        running_cost=running,
        terminal_cost=terminal,
        control_bounds=([-10.0], [10.0]),
        discretization="rk4",
        name="cartpole-time-invariant",
    )


def ti_double_integrator(dt: float = 0.1, horizon: float = 1.5) -> tuple[ot.OCP, dict[str, np.ndarray]]:
    """Unconstrained LQ problem without phases, and its matrices for the hand recursion."""
    Q, R, Qf = np.diag([1.0, 0.3]), 0.5, np.diag([8.0, 2.0])
    ocp = double_integrator(
        dt=dt, T=horizon, time_invariant=True, Q=Q, R=R, Qf=Qf, name="double-integrator-time-invariant"
    )
    mats = {
        "A": np.array([[1.0, dt], [0.0, 1.0]]),
        "B": np.array([[0.0], [dt]]),
        "Q": Q,
        "R": np.array([[R]]),
        "Qf": Qf,
    }
    return ocp, mats


def riccati_gains(m: dict[str, np.ndarray], dt: float, H: int) -> np.ndarray:
    """Textbook finite-horizon recursion for sum_j (x'Qx + u'Ru) dt + x_H' Qf x_H: gains K_0..K_{H-1}."""
    A, B, P = m["A"], m["B"], m["Qf"].copy()
    gains = []
    for _ in range(H):
        K = -np.linalg.solve(m["R"] * dt + B.T @ P @ B, B.T @ P @ A)
        P = m["Q"] * dt + A.T @ P @ A + A.T @ P @ B @ K
        gains.append(K)
    return np.array(gains[::-1])


@pytest.fixture(scope="module")
def ti_wall() -> ot.OCP:
    return wall_ocp()


# ------------------------------------------------------------------ the problem itself
def test_definition_and_layout(ti_wall: ot.OCP) -> None:
    ocp = ti_wall
    assert ocp.time_invariant and ocp.phase_duration is None and ocp.horizon_duration == 1.0
    assert ocp.N == ocp.default_horizon == 20 and ocp.n_offsets == 1
    assert ocp.parameter_values.shape == (1, 2)  # one row
    np.testing.assert_array_equal(ocp.parameter(17), [1.5, 1.0])
    assert "time-invariant" in ocp.describe()
    for start in (0, 5, 123):
        layout = ocp.horizon_layout(start, 30)  # longer than the default horizon: still no phase end
        assert layout.start_sample == 0 and not layout.phase_end.any() and not layout.reset.any()
        assert (layout.terminal_row == -1).all() and layout.final_row == 0
        assert (layout.stage_row == 0).all() and (layout.state_row == 0).all()
    with pytest.raises(ot.ProblemDefinitionError, match="horizon"):
        ot.OCP(states=ocp.x, controls=ocp.u, dynamics=ocp.dynamics_expr, dt=0.05, running_cost=ocp.u[0] ** 2)
    with pytest.raises(ot.ProblemDefinitionError, match="time-invariant"):
        ot.OCP(
            states=ocp.x,
            controls=ocp.u,
            dynamics=ocp.dynamics_expr,
            dt=0.05,
            phase_duration=1.0,
            horizon=1.0,
            running_cost=ocp.u[0] ** 2,
        )
    with pytest.raises(ot.ProblemDefinitionError, match="whole number of samples"):
        wall_ocp(horizon=1.01)
    # A table of several rows is a trajectory by global sample (a reference along the horizon), of fixed length.
    moving = wall_ocp(goal=np.zeros((21, 2)))
    assert moving.parameter_trajectory and moving.n_offsets == 21 and not wall_ocp().parameter_trajectory
    with pytest.raises(ot.InvalidInputError, match=r"must have shape \(21, 2\).*trajectory"):
        moving.check_parameter_values(np.zeros((5, 2)))


def test_identity_differs_from_the_phased_problem() -> None:
    ti = wall_ocp()
    x, u = ti.x, ti.u
    phased = ot.OCP(
        states=x,
        controls=u,
        dynamics=ti.dynamics_expr,
        dt=ti.dt,
        phase_duration=1.0,
        running_cost=ti.running_cost_expr,
        terminal_cost=ti.terminal_cost_expr,
        parameters=ti.p,
        parameter_values=[1.5, 1.0],
        control_bounds=(ti.u_lb, ti.u_ub),
        path_constraints=ti.path_expr,
        path_bounds=(ti.h_lb, ti.h_ub),
        discretization="exact",
    )
    assert ti.fingerprint() != phased.fingerprint()
    assert ti.fingerprint() == wall_ocp().fingerprint()


def test_plan_cost_charges_the_terminal_cost_once_and_never_resets(ti_wall: ot.OCP) -> None:
    ocp = ti_wall
    rng = np.random.default_rng(0)
    x0, U = np.array([0.1, -0.2, 0.3, 0.0]), rng.uniform(-1, 1, (45, 2))
    X, cost = ocp.plan_cost(x0, U, start_sample=9)
    p = ocp.parameter_values[0]
    xs, expected = [x0], 0.0
    for u in U:  # by hand: stage costs on every step, the step alone (no reset), terminal cost at the end only
        expected += float(ocp.stage_cost(xs[-1], u, p))
        xs.append(np.array(ocp.step(xs[-1], u, p)).reshape(-1))
    expected += float(ocp.terminal_cost(xs[-1], p))
    np.testing.assert_allclose(X, np.array(xs), rtol=SAME_STEPS, atol=SAME_STEPS)
    assert cost == pytest.approx(expected, rel=HAND_SUM)


def test_simulate_and_evaluate_blocks_without_reset(ti_wall: ot.OCP) -> None:
    ocp = ti_wall
    ctrl = ot.make_solver("osqp-mpc", ocp).controller()
    x0 = np.array([[0.0, 0.0, 0.0, 0.0], [0.2, -0.1, 0.1, 0.1]])
    traj = ot.simulate(ocp, ctrl, x0, n_phases=3)
    N = ocp.N
    assert traj.x.shape == (2, 3 * N + 1, 4) and traj.phase_length == N and traj.success.all()
    # Blocks of the default horizon: no reset, so each block ends where the next one starts.
    np.testing.assert_array_equal(traj.phase_end[:, :2], traj.phase_start[:, 1:])
    np.testing.assert_array_equal(traj.phase_end[:, 2], traj.x[:, -1])
    np.testing.assert_array_equal(traj.frame_offset, 0.0)
    np.testing.assert_array_equal(traj.world_states(), traj.x)
    # The rollout is priced once: stage costs on every sample, the terminal cost on the final state alone.
    p = ocp.parameter_values[0]
    for b in range(2):
        stage = [float(ocp.stage_cost(traj.x[b, k], traj.u[b, k], p)) for k in range(3 * N)]
        expected = sum(stage) + float(ocp.terminal_cost(traj.x[b, -1], p))
        total, per_block = ot.rollout_costs(ocp, traj)
        assert total[b] == pytest.approx(expected, rel=ROUND_OFF)
        assert per_block[b, 0] == pytest.approx(sum(stage[:N]), rel=ROUND_OFF)
    ev = ot.evaluate(ocp, traj)
    assert ev["success_rate"] == 1.0 and ev["n_phases"] == 3
    assert ev["cost"][1] == pytest.approx(total[1], rel=ROUND_OFF)
    assert ev["max_state_violation"] <= QP_TOL  # the wall holds


# ------------------------------------------------------------------ backends
@pytest.mark.parametrize("name", ACCEPTING)
def test_receding_horizon_does_not_depend_on_the_sample_index(name: str, ti_wall: ot.OCP) -> None:
    solver = ot.make_solver(name, ti_wall)
    assert solver.horizon == ti_wall.default_horizon
    ctrl = solver.controller()
    x = np.array([0.8, 0.2, 0.6, -0.1])  # heading into the wall: the constraint binds (except for lqr)
    u = []
    for k in (0, 7, 123):
        ctrl.reset()
        u.append(ctrl(x, k))
        assert ctrl.last_status[0].success
    tol = SAMPLE_INDEX_TOL[name]
    np.testing.assert_allclose(u[1], u[0], atol=tol)
    np.testing.assert_allclose(u[2], u[0], atol=tol)
    # The open-loop plan does not depend on the start sample either.
    np.testing.assert_allclose(solver.solve(x, start_sample=123).u, solver.solve(x, start_sample=0).u, atol=tol)


@pytest.mark.parametrize("name", ("lqr", "ipopt-ms"))
def test_nonlinear_receding_horizon_does_not_depend_on_the_sample_index(name: str) -> None:
    ocp = cartpole_ocp()
    ctrl = ot.make_solver(name, ocp).controller()
    x = np.array([0.1, 0.25, 0.0, -0.2])
    u = []
    for k in (0, 7, 123):
        ctrl.reset()
        u.append(ctrl(x, k))
    np.testing.assert_allclose(u[1], u[0], atol=0.0 if name == "lqr" else IPOPT_REPEAT)
    np.testing.assert_allclose(u[2], u[0], atol=0.0 if name == "lqr" else IPOPT_REPEAT)
    traj = ot.simulate(ocp, ot.make_solver(name, ocp).controller(), x, n_phases=2)
    assert traj.success[0] and abs(traj.x[0, -1, 1]) < abs(x[1])  # it balances


def test_lqr_gain_is_the_finite_horizon_riccati_gain_and_the_mpcs_agree() -> None:
    ocp, m = ti_double_integrator()
    H = ocp.N
    gains = riccati_gains(m, ocp.dt, H)
    lqr = ot.make_solver("lqr", ocp)
    ctrl = lqr.controller()
    np.testing.assert_allclose(ctrl.K[0], gains[0], rtol=ROUND_OFF)
    x = np.array([0.7, -0.4])
    for k in (0, 3, 40):
        np.testing.assert_allclose(ctrl(x, k), gains[0] @ x, rtol=ROUND_OFF)
    # The optimal plan from x: the time-varying gains of the recursion, applied along the way.
    xs, plan = x.copy(), []
    for K in gains:
        plan.append(K @ xs)
        xs = m["A"] @ xs + m["B"] @ plan[-1]
    plan = np.array(plan)
    np.testing.assert_allclose(lqr.solve(x).u, plan, rtol=FORWARD_PLAN, atol=ROUND_OFF)
    for name in LINEAR_MPC:
        sol = ot.make_solver(name, ocp).solve(x, start_sample=11)
        assert sol.success, name
        np.testing.assert_allclose(sol.u, plan, atol=MPC_PLAN, err_msg=name)


def test_fbsde_takes_time_invariant_problems_and_refuses_for_the_noise(ti_wall: ot.OCP) -> None:
    # Time invariance is no longer in the way (its stationary policy); the wall problem has no noise, which is.
    with pytest.raises(ot.UnsupportedProblemError, match="diffusion") as info:
        ot.make_solver("fbsde", ti_wall)
    assert "phases" not in str(info.value)


def test_lqr_shrinking_mode_needs_phases(ti_wall: ot.OCP) -> None:
    with pytest.raises(ot.SolverOptionError, match="receding"):
        ot.make_solver("lqr", ti_wall, mode="shrinking")


def test_the_index_maps_without_phases() -> None:
    still, moving = wall_ocp(), wall_ocp(goal=np.zeros((21, 2)))
    # One row: every horizon alike (one offset), but a plan's start (a warm start's shift) still counts k % N.
    assert [still.horizon_offset(k) for k in (0, 7, 45)] == [0, 0, 0]
    assert [still.plan_start(k) for k in (0, 7, 45)] == [0, 7, 45 % still.N]
    assert [still.sample_row(k) for k in (0, 7, 45)] == [0, 0, 0]
    # A trajectory of K rows: the rows a horizon reads move with k, held at the last past the end.
    for k, expected in ((0, 0), (7, 7), (45, 20)):
        assert moving.horizon_offset(k) == moving.plan_start(k) == moving.sample_row(k) == expected
