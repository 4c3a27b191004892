"""Tests of the ``ipopt-ms`` backend (CasADi/IPOPT multiple shooting)."""

from __future__ import annotations

import numpy as np
import pytest

import ocp_toolbox as ot
from problems import lipm, pendulum

pytest.importorskip("solvers.ipopt_ms")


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
        nxt = np.array(ocp.step(X[-1], u)).reshape(-1)
        if layout.phase_end[j] and j < U.shape[0] - 1:
            nxt = np.array(ocp.reset(nxt)).reshape(-1)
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
        assert rel(sol.u, ref.u) < 1e-6
        assert rel(sol.x, ref.x) < 1e-6
        assert abs(sol.cost - ref.cost) <= 1e-6 * abs(ref.cost)
        _, cost = free_ocp.plan_cost(x0, sol.u)
        assert abs(sol.cost - cost) <= 1e-9 * abs(cost)
        assert sol.stats["iterations"] >= 1 and sol.stats["ipopt_status"] == "Solve_Succeeded"
        assert sol.solve_time > 0 and sol.stats["ipopt_time"] > 0


def test_horizon_60_crosses_reset(free_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", free_ocp, horizon=60)
    lqr = ot.make_solver("lqr", free_ocp, horizon=60)
    layout = free_ocp.horizon_layout(10, 60)
    assert layout.phase_end[:-1].any()  # a reset inside the horizon
    x0 = start_with_velocity(free_ocp, 1.45)
    x0[:2] = [-0.2, -0.25]  # somewhere mid-step
    sol, ref = solver.solve(x0, start_sample=10), lqr.solve(x0, start_sample=10)
    assert sol.status is ot.Status.SOLVED
    assert rel(sol.u, ref.u) < 1e-6 and rel(sol.x, ref.x) < 1e-6
    assert abs(sol.cost - ref.cost) <= 1e-6 * abs(ref.cost)
    X, cost = free_ocp.plan_cost(x0, sol.u, start_sample=10)
    assert np.abs(X - sol.x).max() < 1e-10 and abs(cost - sol.cost) <= 1e-9 * cost


def test_box_feasible_and_no_worse_than_clipped_lqr(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp)
    lqr = ot.make_solver("lqr", box_ocp)
    for dv in (-0.3, 0.3):
        x0 = start_with_velocity(box_ocp, box_ocp.initial_state[2] + dv)
        ref = lqr.solve(x0)
        assert np.abs(ref.u).max() > 0.075  # the box binds
        sol = solver.solve(x0)
        assert sol.status is ot.Status.SOLVED
        assert (sol.u >= box_ocp.u_lb - 1e-8).all() and (sol.u <= box_ocp.u_ub + 1e-8).all()
        assert np.abs(rollout(box_ocp, x0, sol.u) - sol.x).max() < 1e-8
        _, clipped_cost = box_ocp.plan_cost(x0, np.clip(ref.u, box_ocp.u_lb, box_ocp.u_ub))
        _, cost = box_ocp.plan_cost(x0, sol.u)
        assert abs(cost - sol.cost) <= 1e-9 * cost
        assert sol.cost <= clipped_cost + 1e-9


def test_velocity_constraint_holds(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    for x0 in (vmin_ocp.initial_state,) + tuple(start_with_velocity(vmin_ocp, v) for v in (1.468, 1.568, 1.668)):
        sol = vmin_solver.solve(x0)
        assert sol.status is ot.Status.SOLVED, (x0, sol.stats)
        assert (sol.x[1:, 2:4] >= 1.0 - 1e-7).all()
        assert sol.stats["violation"] < 1e-7
        assert (np.abs(sol.u) <= 0.075 + 1e-8).all()
    # The constraint binds from the nominal start (the nominal orbit dips to about 0.944 m/s).
    unconstrained = ot.make_solver("ipopt-ms", lipm.walking_ocp()).solve(vmin_ocp.initial_state)
    assert unconstrained.x[1:, 2:4].min() < 1.0


def test_infeasible_start_soft_fallback(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    x0 = start_with_velocity(vmin_ocp, 1.368)
    sol = vmin_solver.solve(x0)
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert sol.stats["hard_status"] == "Infeasible_Problem_Detected"
    assert sol.stats["violation"] > 1e-3 and sol.stats["violation_sum"] >= sol.stats["violation"]
    assert sol.stats["violated_samples"] >= 1
    assert np.isclose(sol.stats["violation"], max(0.0, 1.0 - sol.x[1:, 2:4].min()), atol=1e-9)
    assert (np.abs(sol.u) <= 0.075 + 1e-8).all()
    _, cost = vmin_ocp.plan_cost(x0, sol.u)
    assert abs(cost - sol.cost) <= 1e-9 * cost
    # Without the fallback the infeasibility is reported, never as a success.
    hard = ot.make_solver("ipopt-ms", vmin_ocp, soft_fallback=False).solve(x0)
    assert hard.status is ot.Status.INFEASIBLE and not hard.success


def test_soft_penalty_is_exact_when_feasible(vmin_ocp: ot.OCP, vmin_solver: ot.Solver) -> None:
    x0 = start_with_velocity(vmin_ocp, 1.468)
    hard, soft = vmin_solver.solve(x0), vmin_solver.solve_soft(x0)
    assert soft.status is ot.Status.SOFT_FALLBACK
    assert soft.stats["violation"] < 1e-7
    assert np.abs(hard.u - soft.u).max() < 1e-4
    assert abs(hard.cost - soft.cost) <= 1e-5 * hard.cost


def test_pendulum_swing_up() -> None:
    ocp = pendulum.swing_up_ocp()
    solver = ot.make_solver("ipopt-ms", ocp)
    assert not solver.linear_quadratic
    sol = solver.solve(ocp.initial_state)
    assert sol.status is ot.Status.SOLVED
    assert np.abs(sol.u).max() <= 5.0 + 1e-8
    assert 1 - np.cos(sol.x[-1, 0]) < 1e-3 and abs(sol.x[-1, 1]) < 0.1  # upright at the end
    hanging = ocp.plan_cost(ocp.initial_state, np.zeros((ocp.N, 1)))[1]
    assert sol.cost < 0.5 * hanging
    _, cost = ocp.plan_cost(ocp.initial_state, sol.u)
    assert abs(cost - sol.cost) <= 1e-9 * cost


def test_not_converged_is_not_success() -> None:
    ocp = pendulum.swing_up_ocp()
    solver = ot.make_solver("ipopt-ms", ocp, max_iter=2)
    sol = solver.solve(ocp.initial_state)
    assert sol.status is ot.Status.ITERATION_LIMIT and not sol.success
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
        ({"max_itr": 3}, "max_iter"),
        ({"no_such_option": 1}, "no option 'no_such_option'"),
        ({"tol": "tight"}, "'tol'"),
        ({"tol": -1.0}, "'tol'"),
        ({"mu_strategy": "fancy"}, "'mu_strategy'"),
        ({"soft_penalty": -1.0}, "soft_penalty"),
        ({"initial_guess": "guess"}, "initial_guess"),
        ({"ipopt_options": 3}, "dict"),
    ],
)
def test_bad_options_are_typed(box_ocp: ot.OCP, options: dict, fragment: str) -> None:
    with pytest.raises(ot.SolverOptionError, match=fragment):
        ot.make_solver("ipopt-ms", box_ocp, **options)


def test_ipopt_options_accepted(box_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", box_ocp, ipopt_options={"tol": 1e-10}, **{"ipopt.max_iter": 50})
    assert solver.ipopt_options_cold["tol"] == 1e-10 and solver.ipopt_options_cold["max_iter"] == 50
    assert solver.ipopt_options_cold["print_level"] == 0
    assert solver.solve(box_ocp.initial_state).status is ot.Status.SOLVED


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
    assert np.abs(one.u - sol.u[1]).max() < 1e-7


def manual_loop(ocp: ot.OCP, ctrl: ot.Controller, x0: np.ndarray, steps: int) -> tuple[np.ndarray, list, list]:
    """Closed loop without noise: ``x+ = step(x, u)``, the reset applied at each phase end."""
    ctrl.reset()
    x = np.array(x0, dtype=float)
    us, statuses, sols = [], [], []
    for k in range(steps):
        u = ctrl(x, k)
        us.append(u)
        statuses.append(ctrl.last_status[0])
        sols.append(ctrl.last_solutions[0] if ctrl.last_solutions else None)
        x = np.array(ocp.step(x, u)).reshape(-1)
        if k % ocp.N == ocp.N - 1:
            x = np.array(ocp.reset(x)).reshape(-1)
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
    u_cold, st_cold, sols_cold = manual_loop(vmin_ocp, solver.controller(warm_start=False), x0, steps)
    assert all(s is ot.Status.SOLVED for s in st_cold)
    assert not any(s.stats["warm_started"] for s in sols_cold)
    # Warm starts change the work, not the answer.
    assert np.abs(u_warm - u_cold).max() < 1e-5
    assert np.mean([s.stats["iterations"] for s in sols[1:]]) < np.mean([s.stats["iterations"] for s in sols_cold])
    assert (np.abs(u_warm) <= 0.075 + 1e-8).all()


def test_receding_horizon_keeps_running_when_infeasible(vmin_ocp: ot.OCP) -> None:
    solver = ot.make_solver("ipopt-ms", vmin_ocp, horizon=35)
    us, statuses, _ = manual_loop(vmin_ocp, solver.controller(), start_with_velocity(vmin_ocp, 1.368), 40)
    assert statuses[0] is ot.Status.SOFT_FALLBACK
    assert all(s.success for s in statuses)
    assert np.isfinite(us).all() and (np.abs(us) <= 0.075 + 1e-8).all()


def test_shifted_warm_start_is_consistent(box_ocp: ot.OCP) -> None:
    """The shifted plan obeys the dynamics and the reset of the new layout."""
    solver = ot.make_solver("ipopt-ms", box_ocp, horizon=60)
    x0 = box_ocp.initial_state
    for start in (0, box_ocp.N - 1, 24):
        sol = solver.solve(x0, start_sample=start)
        new = (start + 1) % box_ocp.N
        shifted = solver._shift(sol.warm_start, new)
        nu = box_ocp.nu
        U, X = shifted.w[:, :nu], shifted.w[:, nu:]
        x1 = sol.warm_start.w[0, nu:]  # IPOPT's own x_1 (sol.x is the re-simulated plan)
        assert np.abs(x1 - sol.x[1]).max() < 1e-7
        X_roll = rollout(box_ocp, x1, U, start_sample=new)[1:]
        assert np.abs(X_roll - X).max() < 1e-8
