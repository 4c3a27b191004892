"""Tests of the ``ipopt-ms`` backend (CasADi/IPOPT multiple shooting)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import IPOPT_TOL, ROUND_OFF

import ocp_toolbox as ot
from problems import cartpole, lipm, pendulum, point_mass

pytest.importorskip("solvers.ipopt_ms")

IPOPT_BOUND_RELAX = 1e-8  # IPOPT relaxes every bound by its bound_relax_factor, 1e-8: a box holds to that
DEFECTS = 1e-8  # a plan's states against a rollout of its controls: IPOPT meets the dynamics to its tolerance
LQ_DEFECTS = 1e-10  # the same for an unconstrained LQ plan: linear equalities, met more closely
REPORTED_COST = 1e-9  # IPOPT's objective against plan_cost of its controls: the dynamics residual it leaves, priced
NO_WORSE = 1e-9  # "no worse than" another feasible plan's cost, up to IPOPT's tolerance
IPOPT_FEASIBLE = 1e-7  # a state constraint at IPOPT's optimum: met but for the bound relaxation and its residual
RECOMPUTED = 1e-9  # the violation the backend reports, recomputed here from its plan
SOFT_U, SOFT_COST = 1e-4, 1e-5  # the exact-penalty (soft) optimum against the hard one: slacks converge less tightly
SOLVED_AGAIN = 1e-7  # one start alone and in a batch: the same NLP solved twice
WARM_COLD = 1e-5  # warm and cold started closed loops: the same optima, each to IPOPT's tolerance, over 75 steps


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Relative difference, scaled by the larger of the two norms."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def start_with_velocity(ocp: ot.OCP, v: float) -> np.ndarray:
    """The nominal start with both velocities set to ``v``."""
    x0 = ocp.initial_state.copy()
    x0[2:4] = v
    return x0


def rollout(ocp: ot.OCP, x0: np.ndarray, U: np.ndarray, start_sample: int = 0) -> np.ndarray:
    """States of the controls ``U`` on the discrete model, with the reset at phase ends inside the horizon."""
    layout = ocp.horizon_layout(start_sample, U.shape[0])
    X = [np.asarray(x0, dtype=float)]
    for j, u in enumerate(U):
        nxt = np.array(ocp.step(X[-1], u, ocp.parameter(layout.stage_row[j]))).reshape(-1)
        if layout.phase_end[j] and j < U.shape[0] - 1:
            nxt = np.array(ocp.reset(nxt, ocp.parameter(ocp.N))).reshape(-1)
        X.append(nxt)
    return np.array(X)


@pytest.fixture(scope="module")
def free_ocp() -> ot.OCP:
    return lipm.walking_ocp(cop_limit=float("inf"))


@pytest.fixture(scope="module")
def box_ocp() -> ot.OCP:
    return lipm.walking_ocp()  # CoP box +-0.075


@pytest.fixture(scope="module")
def vmin_ocp() -> ot.OCP:
    return lipm.walking_ocp(v_min=1.0)


@pytest.fixture(scope="module")
def vmin_solver(vmin_ocp: ot.OCP) -> ot.Solver:
    return ot.make_solver("ipopt-ms", vmin_ocp)


def test_registered() -> None:
    assert "ipopt-ms" in ot.available_solvers()
    cls = ot.solver_class("ipopt-ms")
    assert cls.__name__ == "IpoptMultipleShooting" and cls.name == "ipopt-ms"


def test_unconstrained_equals_lqr(free_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", free_ocp)
    assert solver.horizon == free_ocp.N and solver.linear_quadratic
    lqr = ot.make_solver("lqr", free_ocp)
    for x0 in (free_ocp.initial_state, start_with_velocity(free_ocp, 1.3)):
        sol, ref = solver.solve(x0), lqr.solve(x0)
        assert sol.status is ot.Status.SOLVED and sol.success
        assert sol.x.shape == (free_ocp.N + 1, 4) and sol.u.shape == (free_ocp.N, 2)
        assert rel(sol.u, ref.u) < IPOPT_TOL
        assert rel(sol.x, ref.x) < IPOPT_TOL
        assert abs(sol.cost - ref.cost) <= IPOPT_TOL * abs(ref.cost)
        _, cost = free_ocp.plan_cost(x0, sol.u)
        assert abs(sol.cost - cost) <= REPORTED_COST * abs(cost)
        assert sol.stats["iterations"] >= 1 and sol.stats["solver_status"] == "Solve_Succeeded"
        assert sol.solve_time > 0 and sol.stats["solver_time"] > 0


def test_horizon_60_crosses_reset(free_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", free_ocp, horizon=60)
    lqr = ot.make_solver("lqr", free_ocp, horizon=60)
    layout = free_ocp.horizon_layout(10, 60)
    assert layout.phase_end[:-1].any()  # a reset inside the horizon
    x0 = start_with_velocity(free_ocp, 1.45)
    x0[:2] = [-0.2, -0.25]  # somewhere mid-step
    sol, ref = solver.solve(x0, start_sample=10), lqr.solve(x0, start_sample=10)
    assert sol.status is ot.Status.SOLVED
    assert rel(sol.u, ref.u) < IPOPT_TOL and rel(sol.x, ref.x) < IPOPT_TOL
    assert abs(sol.cost - ref.cost) <= IPOPT_TOL * abs(ref.cost)
    X, cost = free_ocp.plan_cost(x0, sol.u, start_sample=10)
    assert np.abs(X - sol.x).max() < LQ_DEFECTS and abs(cost - sol.cost) <= REPORTED_COST * cost


def test_box_feasible_and_no_worse_than_clipped_lqr(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp)
    lqr = ot.make_solver("lqr", box_ocp)
    for dv in (-0.3, 0.3):
        x0 = start_with_velocity(box_ocp, box_ocp.initial_state[2] + dv)
        ref = lqr.solve(x0)
        assert np.abs(ref.u).max() > 0.075  # the box binds
        sol = solver.solve(x0)
        assert sol.status is ot.Status.SOLVED
        assert (sol.u >= box_ocp.u_lb - IPOPT_BOUND_RELAX).all() and (sol.u <= box_ocp.u_ub + IPOPT_BOUND_RELAX).all()
        assert np.abs(rollout(box_ocp, x0, sol.u) - sol.x).max() < DEFECTS
        _, clipped_cost = box_ocp.plan_cost(x0, np.clip(ref.u, box_ocp.u_lb, box_ocp.u_ub))
        _, cost = box_ocp.plan_cost(x0, sol.u)
        assert abs(cost - sol.cost) <= REPORTED_COST * cost
        assert sol.cost <= clipped_cost + NO_WORSE


def test_velocity_constraint_holds(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    for x0 in (vmin_ocp.initial_state,) + tuple(start_with_velocity(vmin_ocp, v) for v in (1.468, 1.568, 1.668)):
        sol = vmin_solver.solve(x0)
        assert sol.status is ot.Status.SOLVED, (x0, sol.stats)
        assert (sol.x[1:, 2:4] >= 1.0 - IPOPT_FEASIBLE).all()
        assert sol.stats["violation"] < IPOPT_FEASIBLE
        assert (np.abs(sol.u) <= 0.075 + IPOPT_BOUND_RELAX).all()
    # The constraint binds from the nominal start (the nominal orbit dips to about 0.944 m/s).
    unconstrained = ot.make_solver("ipopt-ms", lipm.walking_ocp()).solve(vmin_ocp.initial_state)
    assert unconstrained.x[1:, 2:4].min() < 1.0


def test_infeasible_start_soft_fallback(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    x0 = start_with_velocity(vmin_ocp, 1.368)
    sol = vmin_solver.solve(x0)
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert sol.stats["hard_solver_status"] == "Infeasible_Problem_Detected"
    assert sol.stats["violation"] > 1e-3 and sol.stats["violation_sum"] >= sol.stats["violation"]
    assert sol.stats["violated_samples"] >= 1
    assert np.isclose(sol.stats["violation"], max(0.0, 1.0 - sol.x[1:, 2:4].min()), atol=RECOMPUTED)
    assert (np.abs(sol.u) <= 0.075 + IPOPT_BOUND_RELAX).all()
    _, cost = vmin_ocp.plan_cost(x0, sol.u)
    assert abs(cost - sol.cost) <= REPORTED_COST * cost
    # Without the fallback the infeasibility is reported, never as a success.
    hard = ot.make_solver("ipopt-ms", vmin_ocp, soft_fallback=False).solve(x0)
    assert hard.status is ot.Status.INFEASIBLE and not hard.success


def test_soft_penalty_is_exact_when_feasible(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    x0 = start_with_velocity(vmin_ocp, 1.468)
    hard, soft = vmin_solver.solve(x0), vmin_solver.solve_soft(x0)
    # The soft answer meets every hard row: the pipeline calls that the hard optimum reached the long way round.
    assert soft.status is ot.Status.SOLVED_INACCURATE and soft.success
    assert soft.stats["violation"] < IPOPT_FEASIBLE
    assert np.abs(hard.u - soft.u).max() < SOFT_U
    assert abs(hard.cost - soft.cost) <= SOFT_COST * hard.cost


def test_pendulum_swing_up() -> None:
    ocp = pendulum.swing_up_ocp()
    solver = ot.make_solver("ipopt-ms", ocp)
    assert not solver.linear_quadratic
    sol = solver.solve(ocp.initial_state)
    assert sol.status is ot.Status.SOLVED
    assert np.abs(sol.u).max() <= 5.0 + IPOPT_BOUND_RELAX
    assert 1 - np.cos(sol.x[-1, 0]) < 1e-3 and abs(sol.x[-1, 1]) < 0.1  # upright at the end
    hanging = ocp.plan_cost(ocp.initial_state, np.zeros((ocp.N, 1)))[1]
    assert sol.cost < 0.5 * hanging
    _, cost = ocp.plan_cost(ocp.initial_state, sol.u)
    assert abs(cost - sol.cost) <= REPORTED_COST * cost


def test_not_converged_is_not_success() -> None:
    ocp = pendulum.swing_up_ocp()
    solver = ot.make_solver("ipopt-ms", ocp, solver_options={"max_iter": 2})
    sol = solver.solve(ocp.initial_state)
    assert sol.status is ot.Status.ITERATION_LIMIT and not sol.success
    # The answer is the safe plan (zero torque held: inside the +-5 box), priced on the model, not IPOPT's iterate.
    np.testing.assert_array_equal(sol.u, np.zeros((ocp.N, 1)))
    X, cost = ocp.plan_cost(ocp.initial_state, sol.u)
    np.testing.assert_allclose(sol.x, X, rtol=0, atol=0)
    assert sol.cost == cost and "safe control" in sol.stats["note"]
    assert sol.stats["solver_status"] == "Maximum_Iterations_Exceeded" and sol.stats["iterations"] == 2
    ctrl = solver.controller()
    u = ctrl(ocp.initial_state, 0)
    assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
    assert np.isfinite(u).all() and u.shape == (1,)


def test_status_table() -> None:
    from solvers.ipopt_ms import IPOPT_STATUS, ipopt_status

    assert ipopt_status("Solve_Succeeded") is ot.Status.SOLVED
    assert ipopt_status("Infeasible_Problem_Detected") is ot.Status.INFEASIBLE
    assert ipopt_status("Maximum_Iterations_Exceeded") is ot.Status.ITERATION_LIMIT
    assert ipopt_status("something new") is ot.Status.NOT_SOLVED
    usable = {name for name, status in IPOPT_STATUS.items() if status.success}
    assert usable == {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


@pytest.mark.parametrize(
    "options, fragment",
    [
        ({"max_itr": 3}, r"Did you mean the IPOPT option 'max_iter'\? IPOPT options go in solver_options"),
        ({"max_iter": 3}, r"IPOPT options go in solver_options=\{\.\.\.\}, e\.g\. solver_options=\{'max_iter': 3\}"),
        ({"ipopt.tol": 1e-9}, r"IPOPT options go in solver_options"),
        ({"soft_max_iter": 0}, "soft_max_iter"),
        ({"soft_max_iter": 2.5}, "soft_max_iter"),
        ({"no_such_option": 1}, "no option 'no_such_option'"),
        ({"solver_options": {"tol": "tight"}}, "'tol'"),
        ({"solver_options": {"tol": -1.0}}, "'tol'"),
        ({"solver_options": {"mu_strategy": "fancy"}}, "'mu_strategy'"),
        ({"solver_options": {"max_itr": 3}}, "IPOPT has no option 'max_itr'.*Did you mean 'max_iter'"),
        ({"solver_options": {"soft_penalty": 1.0}}, "option of ipopt-ms itself"),
        ({"soft_penalty": -1.0}, "soft_penalty"),
        ({"initial_guess": "guess"}, "initial_guess"),
        ({"ipopt_options": {"tol": 1e-9}}, "ipopt_options is now solver_options"),
        ({"solver_options": 3}, "solver_options"),
    ],
)
def test_bad_options_are_typed(box_ocp: ot.OCP, options: dict, fragment: str) -> None:
    with pytest.raises(ot.SolverOptionError, match=fragment):
        ot.make_solver("ipopt-ms", box_ocp, **options)


def test_ipopt_options_accepted(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp, solver_options={"tol": 1e-10, "ipopt.max_iter": 50})
    assert solver.ipopt_options_cold["tol"] == 1e-10 and solver.ipopt_options_cold["max_iter"] == 50
    assert solver.ipopt_options_cold["print_level"] == 0
    assert solver.solve(box_ocp.initial_state).status is ot.Status.SOLVED


def test_warm_start_is_an_option_not_a_controller_argument(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp, warm_start=False)
    assert solver.options.warm_start is False
    with pytest.raises(TypeError):
        solver.controller(warm_start=True)  # an option of the solver, not of its controller
    # With warm starts off, a warm start handed to solve() is not used either.
    first = solver.solve(box_ocp.initial_state)
    again = solver.solve(box_ocp.initial_state, warm_start=first.warm_start)
    assert not again.stats["warm_started"] and first.warm_start is not None


def test_wrong_shaped_start(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp)
    for bad in (np.zeros(3), np.zeros((2, 3)), np.zeros((4, 1)).T[:, :3], [np.nan, 0, 1, 1]):
        with pytest.raises(ot.InvalidInputError):
            solver.solve(bad)


def test_batch_solve(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp)
    X0 = box_ocp.sample_initial_states(3, rng=0)
    sol = solver.solve(X0)
    assert sol.x.shape == (3, box_ocp.N + 1, 4) and sol.u.shape == (3, box_ocp.N, 2)
    assert sol.success.all() and sol.cost.shape == (3,)
    one = solver.solve(X0[1])
    assert np.abs(one.u - sol.u[1]).max() < SOLVED_AGAIN


def manual_loop(ocp: ot.OCP, ctrl: ot.Controller, x0: np.ndarray, steps: int) -> tuple[np.ndarray, list, list]:
    """Closed loop without noise: ``x+ = step(x, u)``, the reset applied at each phase end."""
    ctrl.reset()
    x = np.array(x0, dtype=float)
    us, statuses, sols = [], [], []
    for k in range(steps):
        u = ctrl(x, k)
        us.append(u)
        statuses.append(ctrl.last_status[0])
        sols.append(ctrl.last_plans[0] if ctrl.last_plans else None)
        x = np.array(ocp.step(x, u, ocp.parameter(k % ocp.N))).reshape(-1)
        if k % ocp.N == ocp.N - 1:
            x = np.array(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
        assert np.isfinite(x).all()
    return np.array(us), statuses, sols


def test_receding_horizon_warm_start(vmin_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", vmin_ocp, horizon=60)
    steps = 2 * vmin_ocp.N + 5  # crosses two phase ends
    x0 = start_with_velocity(vmin_ocp, 1.5)
    u_warm, st_warm, sols = manual_loop(vmin_ocp, solver.controller(), x0, steps)
    assert all(s is ot.Status.SOLVED for s in st_warm), st_warm
    assert all(s.stats["dual_warm_started"] for s in sols[1:])
    assert not sols[0].stats["warm_started"]
    cold = ot.make_solver("ipopt-ms", vmin_ocp, horizon=60, warm_start=False)
    u_cold, st_cold, sols_cold = manual_loop(vmin_ocp, cold.controller(), x0, steps)
    assert all(s is ot.Status.SOLVED for s in st_cold)
    assert not any(s.stats["warm_started"] for s in sols_cold)
    # Warm starts change the work, not the answer.
    assert np.abs(u_warm - u_cold).max() < WARM_COLD
    assert np.mean([s.stats["iterations"] for s in sols[1:]]) < np.mean([s.stats["iterations"] for s in sols_cold])
    assert (np.abs(u_warm) <= 0.075 + IPOPT_BOUND_RELAX).all()


# The second case makes every hard solve stop at IPOPT's iteration limit, as it did on a slower CPU:
# the soft fallback must run then too.
@pytest.mark.parametrize("options", [{}, {"solver_options": {"max_iter": 5}}], ids=["default", "hard-iteration-limit"])
def test_receding_horizon_keeps_running_when_infeasible(vmin_ocp: ot.OCP, options: dict) -> None:
    solver = ot.make_solver("ipopt-ms", vmin_ocp, horizon=35, **options)
    us, statuses, sols = manual_loop(vmin_ocp, solver.controller(), start_with_velocity(vmin_ocp, 1.368), 40)
    assert statuses[0] is ot.Status.SOFT_FALLBACK
    assert sols[0].stats["hard_solver_status"] in ("Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded")
    assert all(s.success for s in statuses)
    assert np.isfinite(us).all() and (np.abs(us) <= 0.075 + IPOPT_BOUND_RELAX).all()


def test_hard_iteration_limit_falls_back_to_the_soft_plan(vmin_ocp: ot.OCP) -> None:
    """A hard solve cut off by max_iter (not by detected infeasibility) still gets the soft plan."""
    x0 = start_with_velocity(vmin_ocp, 1.2)  # well below the 1.368 m/s of the infeasibility test
    solver = ot.make_solver("ipopt-ms", vmin_ocp, solver_options={"max_iter": 3})
    assert solver.soft_max_iter >= 500  # the soft solve has its own budget
    # The hard problem is infeasible from x0: the exact-penalty problem leaves a positive violation
    # (it would be zero if the constraints could be met, see test_soft_penalty_is_exact_when_feasible).
    soft = solver.solve_soft(x0)
    assert soft.status is ot.Status.SOFT_FALLBACK and soft.stats["violation"] > 1e-2

    sol = solver.solve(x0)
    assert sol.stats["hard_solver_status"] == "Maximum_Iterations_Exceeded" and sol.stats["hard_iterations"] == 3
    assert sol.stats["hard_status"] == ot.Status.ITERATION_LIMIT.value
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert sol.stats["soft_solver_status"] == sol.stats["solver_status"] == "Solve_Succeeded"
    assert sol.stats["iterations"] == 3 + sol.stats["soft_iterations"]
    assert np.isfinite(sol.x).all() and np.isfinite(sol.u).all() and np.isfinite(sol.cost)
    assert (np.abs(sol.u) <= 0.075 + IPOPT_BOUND_RELAX).all()
    # It is the soft problem's optimum (reached from another start than solve_soft's), and its own violation.
    assert np.abs(sol.u - soft.u).max() < SOFT_U and abs(sol.cost - soft.cost) <= SOFT_COST * soft.cost
    assert np.isclose(sol.stats["violation"], max(0.0, 1.0 - sol.x[1:, 2:4].min()), atol=RECOMPUTED)

    ctrl = solver.controller()
    traj = ot.simulate(vmin_ocp, ctrl, x0, n_phases=1)
    statuses = traj.statuses()
    assert traj.success[0] and np.isfinite(traj.u).all()
    assert ot.Status.from_code(traj.status[0, 0]) is ot.Status.SOFT_FALLBACK
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    assert str(ot.Status.SAFE_FALLBACK) not in statuses and sum(statuses.values()) == vmin_ocp.N
    np.testing.assert_allclose(traj.u[0, 0], sol.u[0], atol=IPOPT_TOL)  # the soft plan's first control is applied


# ---------------------------------------------------------------------- the problem files
def cartpole_lagrange(x: np.ndarray, F: float, M: float = 1.0, m: float = 0.1, ell: float = 0.5) -> np.ndarray:
    """Cart-pole accelerations from the Euler-Lagrange equations (mass matrix solve), angle from upright."""
    g = 9.81
    _, th, _, om = x
    mass = np.array([[M + m, m * ell * np.cos(th)], [m * ell * np.cos(th), m * ell**2]])
    rhs = np.array([F + m * ell * np.sin(th) * om**2, m * g * ell * np.sin(th)])
    return np.linalg.solve(mass, rhs)


@pytest.mark.parametrize("factory", [cartpole.stabilization_ocp, cartpole.swing_up_ocp])
def test_cartpole_builds_and_solves_open_loop(factory) -> None:
    ocp = factory()
    assert (ocp.nx, ocp.nu) == (4, 1) and not ocp.has_affine_dynamics
    assert np.allclose(ocp.u_lb, -10.0) and np.allclose(ocp.u_ub, 10.0)
    rng = np.random.default_rng(0)
    for x in rng.uniform(-3, 3, size=(5, 4)):
        F = rng.uniform(-10, 10)
        xdot = np.array(ocp.continuous_dynamics(x, F, ocp.parameter(0))).reshape(-1)
        np.testing.assert_allclose(xdot[:2], x[2:])
        np.testing.assert_allclose(xdot[2:], cartpole_lagrange(x, F), rtol=ROUND_OFF, atol=ROUND_OFF)
    ocp.control_affine()  # control-affine, as the fbsde backend needs
    sol = ot.make_solver("ipopt-ms", ocp).solve(ocp.initial_state)
    assert sol.success, sol.stats
    assert (np.abs(sol.u) <= 10.0 + IPOPT_BOUND_RELAX).all()
    assert 1 - np.cos(sol.x[-1, 1]) < 1e-2  # the pole ends near upright
    idle = ocp.plan_cost(ocp.initial_state, np.zeros((ocp.N, 1)))[1]
    assert sol.cost < 0.5 * idle


def test_wall_builds_solves_and_the_wall_is_active() -> None:
    ocp = point_mass.wall_ocp()
    assert ocp.is_linear() and ocp.nh == 1 and ocp.h_ub[0] == 1.0
    free = point_mass.wall_ocp(wall=np.inf)  # the same problem without the wall
    solver, free_solver = ot.make_solver("ipopt-ms", ocp), ot.make_solver("ipopt-ms", free)
    for x0 in (ocp.initial_state, *ocp.sample_initial_states(3, rng=1)):
        sol, unconstrained = solver.solve(x0), free_solver.solve(x0)
        assert sol.success and unconstrained.success, sol.stats
        assert unconstrained.x[:, 0].max() > 1.0 + 0.1  # without the wall the optimum passes it: it binds
        assert sol.x[1:, 0].max() <= 1.0 + IPOPT_FEASIBLE  # the constrained optimum respects it ...
        assert sol.x[1:, 0].max() >= 1.0 - IPOPT_TOL  # ... and touches it
        assert sol.cost > unconstrained.cost
        assert (np.abs(sol.u) <= 2.0 + IPOPT_BOUND_RELAX).all()


@pytest.mark.parametrize(
    "factory", [cartpole.stabilization_ocp, cartpole.swing_up_ocp, point_mass.wall_ocp], ids=lambda f: f.__name__
)
def test_problem_noise_is_in_the_actuated_channels(factory) -> None:
    """The fbsde backend's declared needs (control-affine, u^T R u, controls in the noise's range) accept them."""
    ocp = factory()
    assert "fbsde" in ot.available_solvers(ocp), ot.refused_solvers(ocp)
    assert np.array_equal(np.flatnonzero(ocp.diffusion.any(axis=1)), [2, 3])  # the velocity channels
