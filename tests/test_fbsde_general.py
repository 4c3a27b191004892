"""``fbsde`` on problems it was not tuned for: the general start, the scaling and the training report.

Short trainings only; the quality figures (32 noisy rollouts per problem against receding-
horizon references) are printed by ``benchmarks/bench_fbsde_general.py``.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from problems import cartpole, lipm, pendulum
from solvers.fbsde import FBSDEOptions, FBSDESolver
from solvers.fbsde.training import skip_start

SHORT = {"batch_size": 32, "progress": False, "value_fit_iterations": 50, "value_fit_samples": 512}
# The time-varying LQR about the reference solver's (IPOPT's) plan against the Riccati start of an LQ problem:
TVLQR_GAINS = 1e-8  # the gains come from exact expansions, whatever the plan
TVLQR_FEEDFORWARD = 1e-5  # the feedforward follows the plan: IPOPT's tolerance, relative to the largest
SCALE_FOLLOWS = 1e-9  # the loss scale at costs x1000 against 1000 times the one at x1
SAME_POLICY_RTOL, SAME_POLICY_ATOL = 1e-6, 1e-8  # the policies trained at costs x1 and x1000: scaled float64 arithmetic


def test_tvlqr_start_on_a_linear_quadratic_problem_is_the_riccati_start() -> None:
    """About the reference solver's plan, the time-varying LQR is the Riccati feedback (to IPOPT's tolerance)."""
    ocp = lipm.walking_ocp()
    fb = FBSDESolver(ocp)
    riccati = skip_start(ocp, FBSDEOptions.from_kwargs("fbsde", dict(skip_init="riccati")), fb._control)
    tvlqr = skip_start(ocp, FBSDEOptions.from_kwargs("fbsde", dict(skip_init="tvlqr")), fb._control)
    assert riccati.kind == "riccati" and tvlqr.kind == "tvlqr"
    np.testing.assert_allclose(tvlqr.K, riccati.K, rtol=TVLQR_GAINS, atol=TVLQR_GAINS * np.abs(riccati.K).max())
    np.testing.assert_allclose(tvlqr.k, riccati.k, rtol=0, atol=TVLQR_FEEDFORWARD * np.abs(riccati.k).max())
    # "auto" takes the exact one where it applies, the trajectory one elsewhere.
    assert skip_start(ocp, FBSDEOptions(), fb._control).kind == "riccati"
    cp = cartpole.stabilization_ocp()
    assert skip_start(cp, FBSDEOptions(), FBSDESolver(cp)._control).kind == "tvlqr"


def test_a_good_start_trains_without_warning_and_reports_near_its_reference() -> None:
    ocp = cartpole.stabilization_ocp()
    fb = FBSDESolver(ocp)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ot.TrainingWarning)
        fb.train(seed=0, iterations=3, **SHORT)
    rep = fb.training_report
    assert "time-varying LQR" in fb.training_info["skip_start"]
    assert rep["reference_solver"] == "ipopt-ms" and rep["reference_starts"] == 16
    assert 0.95 < rep["cost_ratio"] < 1.1 and not rep["far"] and rep["warnings"] == []
    assert rep["finite_fraction"] == 1.0 and np.isfinite(rep["policy_cost_mean"])
    assert fb.controller().trained_policy.status is ot.Status.SOLVED
    # What the bar shows as it goes (J/ref): the same ratio, logged at every logged iteration.
    ratios = fb.history["reference_ratio"]
    assert len(ratios) == len(fb.history["iteration"]) and all(0.9 < r < 1.2 for r in ratios)


def test_a_poor_policy_warns_says_how_far_and_does_not_claim_solved(tmp_path) -> None:
    """Five iterations from a zero start on the cart-pole: the report's warning, and an honest status."""
    ocp = cartpole.stabilization_ocp(initial_angle=0.0, angle_spread=0.4, noise_scale=1.0)
    fb = FBSDESolver(ocp, skip_init="zero")
    with pytest.warns(ot.TrainingWarning, match=r"x the ipopt-ms open-loop reference on 16 held-out starts"):
        fb.train(seed=0, iterations=5, **SHORT)
    rep = fb.training_report
    assert rep["far"] and rep["cost_ratio"] > 1.5
    ctrl = fb.controller()
    ctrl(ocp.initial_state, 0)
    assert ctrl.last_status == (ot.Status.SOLVED_INACCURATE,)
    assert fb.solve(ocp.initial_state).status is ot.Status.SOLVED_INACCURATE
    # The report travels with the checkpoint, and so does the status it implies.
    loaded = FBSDESolver(ocp, checkpoint=fb.save(tmp_path / "poor.npz"))
    assert loaded.training_report == rep
    assert loaded.solve(ocp.initial_state).status is ot.Status.SOLVED_INACCURATE


def _pendulum(cost_factor: float) -> ot.OCP:
    """The pendulum swing-up with every cost term multiplied by ``cost_factor``."""
    base = pendulum.swing_up_ocp()
    return ot.OCP(
        states=base.x,
        controls=base.u,
        dynamics=base.dynamics_expr,
        dt=base.dt,
        phase_duration=base.N * base.dt,
        running_cost=cost_factor * base.running_cost_expr,
        terminal_cost=cost_factor * base.terminal_cost_expr,
        control_bounds=(base.u_lb, base.u_ub),
        diffusion=base.diffusion,
        initial_state=base.initial_state,
        initial_spread=base.initial_spread,
        discretization="rk4",
    )


def test_training_is_invariant_to_the_cost_scale() -> None:
    """Costs x1000: the loss scale, the head scale and the value scale follow, so the policy is the same.

    From the zero start, so that nothing but the learner is compared (the time-varying LQR
    start comes from an IPOPT plan, whose iterates on a scaled objective differ within its
    tolerance, about 1e-4 here).
    """
    controls = []
    for factor in (1.0, 1000.0):
        ocp = _pendulum(factor)
        fb = FBSDESolver(ocp, skip_init="zero")
        with pytest.warns(ot.TrainingWarning):  # 8 iterations from nothing: poor, and said so at either scale
            fb.train(seed=0, iterations=8, **SHORT)
        traj = ot.simulate(ocp, fb.controller(), ocp.sample_initial_states(4, 1), n_phases=1, noise_scale=0.1, seed=2)
        controls.append(traj.u_requested)
        if factor == 1.0:
            scale1 = fb.history["loss_scale"][0]
        else:
            assert fb.history["loss_scale"][0] == pytest.approx(1000.0 * scale1, rel=SCALE_FOLLOWS)
    np.testing.assert_allclose(controls[1], controls[0], rtol=SAME_POLICY_RTOL, atol=SAME_POLICY_ATOL)


def test_value_is_never_negative_where_no_cost_term_is() -> None:
    ocp = pendulum.swing_up_ocp()
    fb = FBSDESolver(ocp)
    fb.train(seed=0, iterations=2, **SHORT)
    assert fb.training_info["value_floor"] == 0.0
    x = ocp.sample_initial_states(8, 3)
    with np.errstate(all="ignore"):
        fb.network.value_offset.data.fill_(-1e6)  # a value network gone wrong
    fb._policy = None
    assert np.all(fb.value(x) == 0.0)
    # A cost that can be negative keeps its sign.
    xs, us = ca.SX.sym("x"), ca.SX.sym("u")
    neg = ot.OCP(
        states=xs,
        controls=us,
        dynamics=us,
        dt=0.1,
        phase_duration=1.0,
        running_cost=xs**2 + us**2 - 1.0,
        terminal_cost=xs**2,
        diffusion=np.eye(1),
        initial_state=[1.0],
        initial_spread=[0.5],
    )
    fn = FBSDESolver(neg)
    fn.train(seed=0, iterations=2, **SHORT)
    assert fn.training_info["value_floor"] == -np.inf
    assert np.all(np.asarray(fn.value(np.zeros((3, 1)))) < 0)  # E[J] near -1 from the origin


def test_a_policy_that_cuts_through_a_constraint_is_reported_poor() -> None:
    """The wall: a cost below the reference's is no success where the policy violates what the reference keeps."""
    from problems import point_mass

    fb = FBSDESolver(point_mass.wall_ocp())
    with pytest.warns(ot.TrainingWarning, match="violates the path constraints by"):
        fb.train(seed=0, iterations=3, **SHORT)
    rep = fb.training_report
    assert rep["far"] and rep["noiseless_worst_violation"] > 0.1 and rep["cost_ratio"] < 1.0
