"""The time-varying LQR about a trajectory (``ocp_toolbox.lq.tvlqr``) against what no one here chose."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import IPOPT_TOL, ROUND_OFF

import ocp_toolbox as ot
from ocp_toolbox.lq.riccati import LQApproximation
from ocp_toolbox.lq.tvlqr import trajectory_lqr
from problems import cartpole, lipm, pendulum, point_mass

SAME_LAW = 1e-9  # the same Riccati recursion on expansions taken about another trajectory (exact for LQ problems)
VALUE_REL, VALUE_ABS = 1e-8, 1e-10  # a difference of two values of the cost-to-go: cancellation costs digits
CLIPPED_PLAN = 1e-5  # the clipped law's first control against the IPOPT plan it was made about
# The law rolled out through the nonlinear swing-up: the plan's own error (IPOPT's tolerance) grows along it.
ROLLOUT_DRIFT, ROLLOUT_COST = 1e-3, 1e-4


@pytest.mark.parametrize("make", [lipm.walking_ocp, point_mass.wall_ocp], ids=["lipm", "point-mass"])
def test_on_a_linear_quadratic_problem_it_is_the_riccati_feedback_about_any_trajectory(make) -> None:
    """Exact expansions: the law is the Riccati law whatever trajectory it is computed about."""
    ocp = make()
    K, k, values = LQApproximation(ocp).backward_pass(0, ocp.N)
    rng = np.random.default_rng(0)
    for scale in (0.0, 0.3):
        X = ocp.initial_state + scale * rng.standard_normal((ocp.N + 1, ocp.nx))
        U = scale * rng.standard_normal((ocp.N, ocp.nu))
        law = trajectory_lqr(ocp, X, U)
        np.testing.assert_allclose(law.K, K, rtol=SAME_LAW, atol=SAME_LAW * np.abs(K).max())
        np.testing.assert_allclose(law.k, k, rtol=SAME_LAW, atol=SAME_LAW * np.abs(k).max())
        # Its value form prices deviations: at x = X[0] + d it is the Riccati value (exact quadratic).
        d = 0.1 * rng.standard_normal(ocp.nx)
        exact = values[0](X[0] + d) - values[0](X[0])
        assert law.values[0](d) - law.values[0](np.zeros(ocp.nx)) == pytest.approx(exact, rel=VALUE_REL, abs=VALUE_ABS)


def test_about_the_unconstrained_optimum_tracking_the_plan_is_the_riccati_feedback() -> None:
    """Along the IPOPT plan of the unconstrained LIPM, ``U + K (x - X)`` is the Riccati law (to IPOPT's tolerance)."""
    ocp = lipm.walking_ocp(cop_limit=float("inf"))
    K, k, _ = LQApproximation(ocp).backward_pass(0, ocp.N)
    sol = ot.make_solver("ipopt-ms", ocp).solve(ocp.initial_state)
    law = trajectory_lqr(ocp, sol.x, sol.u, feedforward="plan")
    np.testing.assert_allclose(law.K, K, rtol=SAME_LAW, atol=SAME_LAW * np.abs(K).max())
    np.testing.assert_allclose(law.k, k, rtol=0, atol=IPOPT_TOL * np.abs(k).max())


def test_about_an_equilibrium_it_is_the_lqr_of_the_linearization() -> None:
    ocp = pendulum.swing_up_ocp()
    K, k, _ = LQApproximation(ocp, x_op=np.zeros(2), u_op=np.zeros(1)).backward_pass(0, ocp.N)
    law = trajectory_lqr(ocp, np.zeros((ocp.N + 1, 2)), np.zeros((ocp.N, 1)))
    np.testing.assert_allclose(law.K, K, rtol=SAME_LAW, atol=ROUND_OFF)
    np.testing.assert_allclose(law.k, k, atol=ROUND_OFF)


def test_about_an_optimal_plan_it_reproduces_the_plan_and_corrects_deviations() -> None:
    """Cart-pole swing-up (nonlinear, box binding): the clipped law tracks the IPOPT plan it was made about."""
    ocp = cartpole.swing_up_ocp()
    sol = ot.make_solver("ipopt-ms", ocp).solve(ocp.initial_state)
    assert sol.status is ot.Status.SOLVED
    law = trajectory_lqr(ocp, sol.x, sol.u, feedforward="plan")
    np.testing.assert_allclose(np.clip(law.control(0, sol.x[0]), ocp.u_lb, ocp.u_ub), sol.u[0], atol=CLIPPED_PLAN)

    def clipped(j: int, x: np.ndarray) -> np.ndarray:
        return np.clip(law.control(j, x), ocp.u_lb, ocp.u_ub)

    X, cost = ocp.rollout(ocp.initial_state, clipped, 0, ocp.N)
    assert np.abs(X - sol.x).max() < ROLLOUT_DRIFT and cost == pytest.approx(sol.cost, rel=ROLLOUT_COST)
    # From a perturbed start the feedback keeps the cost near the plan's; the open-loop plan does not.
    x0 = ocp.initial_state + np.array([0.05, 0.05, 0.1, -0.1])
    _, fb_cost = ocp.rollout(x0, clipped, 0, ocp.N)
    _, open_cost = ocp.rollout(x0, lambda j, x: sol.u[j], 0, ocp.N)
    assert fb_cost < 0.5 * open_cost


def test_bad_trajectories_and_problems_are_refused_with_the_reason() -> None:
    ocp = pendulum.swing_up_ocp()
    with pytest.raises(ot.ProblemDefinitionError, match=r"X of shape \(61, 2\)"):
        trajectory_lqr(ocp, np.zeros((5, 2)), np.zeros((ocp.N, 1)))
    X = np.zeros((ocp.N + 1, 2))
    X[3, 0] = np.nan
    with pytest.raises(ot.ProblemDefinitionError, match="not finite"):
        trajectory_lqr(ocp, X, np.zeros((ocp.N, 1)))
    x, u = ca.SX.sym("x"), ca.SX.sym("u")  # a time-invariant problem: no phase to cover
    q = ot.OCP(
        states=x,
        controls=u,
        dynamics=-x + u,
        dt=0.1,
        phase_duration=None,
        horizon=1.0,
        running_cost=x**2 + u**2,
        terminal_cost=x**2,
    )
    with pytest.raises(ot.UnsupportedProblemError, match="time-invariant"):
        trajectory_lqr(q, np.zeros((q.N + 1, 1)), np.zeros((q.N, 1)))
