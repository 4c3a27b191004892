"""``fbsde``'s box homotopy, its exact start, ``iterations="auto"`` and the training budget in the report.

Small problems and short trainings only; what the homotopy does on the tilted cart-poles and
pendulum (and the budget per problem) is printed by ``benchmarks/bench_fbsde_general.py``.
"""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest
import torch

import ocp_toolbox as ot
from problems import cartpole
from solvers.fbsde import FBSDEOptions, FBSDESolver
from solvers.fbsde.calibration import RELAXATIONS, choose_relaxation
from solvers.fbsde.learner import AutoBudget
from solvers.fbsde.model import TorchProblem
from solvers.fbsde.report import budget_figures, make_reference
from solvers.fbsde.rollout import rollout
from solvers.fbsde.training import skip_start

QUICK = {"batch_size": 32, "value_fit_iterations": 0, "report_rollouts": 64, "report_starts": 8}
EXACT = 1e-12  # the start law reproduced by the network: float64 round-off


def _unstable_scalar(start: float, spread: float, force: float = 1.0) -> ot.OCP:
    """``x' = x + u``, ``|u| <= force``: a state beyond ``force`` cannot be brought back by any control in the box."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=x + u,
        dt=0.05,
        phase_duration=1.0,
        running_cost=x[0] ** 2 + 0.1 * u[0] ** 2,
        terminal_cost=10 * x[0] ** 2,
        control_bounds=([-force], [force]),
        diffusion=np.eye(1),
        initial_state=[start],
        initial_spread=[spread],
        name="unstable-scalar",
    )


def _tilted_cartpole() -> ot.OCP:
    """A heavy, long pole (0.5 kg at 0.8 m) tilted to 0.45 +- 0.1 rad, force box +-12 N, 1.5 s in 30 samples.

    The time-varying LQR about the plan from the nominal start loses starts with the true box
    (the force binds longer from the wider ones): 6.5x the open-loop optimum on the held-out
    starts, 0.67x with the box widened 1.25 times.
    """
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    p, theta, v, omega = x[0], x[1], x[2], x[3]
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=cartpole.cartpole_dynamics(x, u, pole_mass=0.5, length=0.8),
        dt=0.05,
        phase_duration=1.5,
        running_cost=2 * p**2 + 20 * (1 - ca.cos(theta)) + 0.1 * v**2 + 0.1 * omega**2 + 0.02 * u[0] ** 2,
        terminal_cost=20 * p**2 + 100 * (1 - ca.cos(theta)) + 2 * v**2 + 2 * omega**2,
        control_bounds=([-12.0], [12.0]),
        diffusion=np.diag([0.0, 0.0, 0.5, 0.5]),
        initial_state=[0.0, 0.45, 0.0, 0.0],
        initial_spread=[0.1, 0.1, 0.1, 0.1],
        name="cartpole-tilted-small",
    )


def _law_pieces(ocp: ot.OCP):
    fb = FBSDESolver(ocp)
    opts = FBSDEOptions()
    prob = TorchProblem(ocp, torch.float64, "cpu")
    return fb, opts, prob, skip_start(ocp, opts, fb._control)


def test_relaxation_widens_the_box_only_where_the_start_law_needs_it() -> None:
    """The tilted cart-pole's law loses starts with the true box and needs a wider one; the scalar's does not."""
    for ocp, widened in ((_tilted_cartpole(), True), (_unstable_scalar(0.3, 0.1), False)):
        _, opts, prob, law = _law_pieces(ocp)
        ref = make_reference(ocp, opts, 0)
        assert ref.usable.all()
        factor, ratios = choose_relaxation(prob, law, ref.starts, ref.mean, opts.report.far_ratio)
        assert factor in RELAXATIONS
        if widened:  # the true box loses the starts beyond 1; the widening chosen is the first that holds them
            assert factor > 1.0 and ratios["ratio_at_1"] > opts.report.far_ratio >= ratios[f"ratio_at_{factor:g}"]
        else:
            assert factor == 1.0 and list(ratios) == ["ratio_at_1"]
    # Nothing to judge the law against: no homotopy.
    assert choose_relaxation(prob, law, ref.starts[:0], ref.mean, 1.5) == (1.0, {})


def test_widened_box_is_about_its_centre_and_keeps_infinite_sides() -> None:
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 2)
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=x + u[0] + u[1],
        dt=0.1,
        phase_duration=1.0,
        running_cost=x[0] ** 2 + ca.sumsqr(u),
        control_bounds=([0.0, -np.inf], [2.0, 1.0]),
        diffusion=np.ones((1, 1)),
        initial_state=[0.0],
    )
    prob = TorchProblem(ocp, torch.float64, "cpu")
    wide = prob.with_box_scaled(1.5)
    np.testing.assert_array_equal(wide.u_lb.numpy(), [-0.5, -np.inf])
    np.testing.assert_array_equal(wide.u_ub.numpy(), [2.5, 1.0])
    np.testing.assert_array_equal(prob.u_ub.numpy(), [2.0, 1.0])  # the problem itself is untouched
    assert prob.with_box_scaled(1.0) is prob


def test_training_starts_wide_narrows_to_the_true_box_and_reports_against_it() -> None:
    ocp = _tilted_cartpole()
    fb = FBSDESolver(ocp, **QUICK, log_every=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)
        h = fb.train(iterations=20, seed=0, progress=False)
    info = fb.training_info
    assert info["box_relaxation"] > 1.0
    assert info["lr"] == 1e-3  # a start that needs the homotopy is refined in small steps
    widening = h["box_widening"]
    assert widening[0] == info["box_relaxation"] and widening[-1] == 1.0
    assert all(a >= b for a, b in zip(widening, widening[1:]))  # it only narrows
    assert widening.index(1.0) == pytest.approx(0.5 * 20, abs=1)  # over relaxation_ramp = 0.5 of the iterations
    # The relaxed box is a training device: the controller and the report use the true one.
    ctrl = fb.controller(backend="numpy")
    assert abs(float(ctrl(np.array([0.0, 1.2, 0.0, 0.0]), 0)[0])) <= 12.0 + 1e-12
    fixed = FBSDESolver(ocp, **QUICK, box_relaxation=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)
        h1 = fixed.train(iterations=3, seed=0, progress=False, log_every=1)
    assert h1["box_widening"] == [1.0, 1.0, 1.0] and fixed.training_info["lr"] == 1e-2


def test_the_network_starts_exactly_at_the_start_law() -> None:
    """The LSTM's part of the head starts at zero: the unclipped control is the law ``K_k x + k_k`` itself."""
    ocp = _unstable_scalar(0.3, 0.1, force=np.inf)
    fb = FBSDESolver(ocp, lr=1e-300, **QUICK)
    fb.train(iterations=1, seed=0, progress=False)
    law = skip_start(ocp, fb.options, fb._control)
    net, prob = fb.torch_policy()
    x = prob.tensor(ocp.sample_initial_states(16, 1))
    with torch.no_grad():
        state, xs = net.initial_hidden(x), x
        for k in range(ocp.N):
            Vx, state = net.step(xs, k, state)
            u = prob.unclipped_control(xs, Vx).numpy()
            np.testing.assert_allclose(u, xs.numpy() @ law.K[k].T + law.k[k], rtol=EXACT, atol=EXACT)
            xs = prob.step(xs, torch.as_tensor(u))


def test_auto_budget_stops_at_target_plateau_and_time_limit() -> None:
    b = AutoBudget(target=1.02, time_limit=100.0, patience=20, cuts=1, cut_factor=0.5)
    assert not b.stop(0, 1.5, 0.0)
    assert b.stop(10, 1.01, 1.0) and "target" in b.reason
    b = AutoBudget(target=1.02, time_limit=100.0, patience=20, cuts=1, cut_factor=0.5)
    for it in range(0, 20, 10):
        assert not b.stop(it, 1.5, 0.0)
    assert not b.stop(20, 1.5, 0.0) and b.lr_factor == 0.5 and b.cuts_made == 1  # a plateau: first a cut
    assert not b.stop(30, 1.5, 0.0)
    assert b.stop(40, 1.5, 0.0) and "no improvement" in b.reason
    b = AutoBudget(target=1.02, time_limit=5.0, patience=20)
    assert b.stop(0, 2.0, 6.0) and "time limit" in b.reason


def test_iterations_auto_trains_until_the_target_and_says_why_it_stopped() -> None:
    ocp = _unstable_scalar(0.3, 0.1)
    fb = FBSDESolver(ocp, **QUICK, iterations="auto", max_iterations=200, patience=20)
    fb.train(seed=0, progress=False)
    info, rep = fb.training_info, fb.training_report
    assert 1 <= info["iterations"] < 200 and "target" in info["stop_reason"]
    assert fb.history["reference_ratio"][-1] <= fb.options.schedule.target_ratio
    assert rep["iterations_to_1.02"] is not None and rep["iterations_to_1.02"] <= info["iterations"]
    # A budget that cannot reach its target stops at the most iterations it is given.
    capped = FBSDESolver(ocp, **QUICK, iterations="auto", max_iterations=3, target_ratio=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)
        capped.train(seed=0, progress=False)
    assert capped.training_info["iterations"] == 3 and "most iterations" in capped.training_info["stop_reason"]


@pytest.mark.parametrize(
    "bad", [{"iterations": "forever"}, {"iterations": 0}, {"target_ratio": 0}, {"box_relaxation": 0.5}]
)
def test_budget_options_are_checked(bad: dict) -> None:
    with pytest.raises(ot.SolverOptionError, match=next(iter(bad))):
        FBSDESolver(_unstable_scalar(0.3, 0.1), **bad)


def test_budget_figures_are_the_first_logged_ratio_under_each_target() -> None:
    history = {"iteration": [0, 10, 20, 30], "time": [0.1, 1.0, 2.0, 3.0], "reference_ratio": [3.0, 1.05, 1.2, 1.01]}
    figures = budget_figures(history)
    assert figures["iterations_to_1.10"] == 11 and figures["seconds_to_1.10"] == 1.0
    assert figures["iterations_to_1.02"] == 31 and figures["seconds_to_1.02"] == 3.0
    never = budget_figures({"iteration": [0], "time": [0.1], "reference_ratio": [math.nan]})
    assert never["iterations_to_1.10"] is None and never["seconds_to_1.02"] is None


def test_rollout_clips_to_the_box_it_is_given() -> None:
    """The homotopy's rollouts see the widened box; the plain problem's rollouts the true one."""
    ocp = _unstable_scalar(0.95, 0.1)
    fb = FBSDESolver(ocp, **QUICK)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)
        fb.train(iterations=1, seed=0, progress=False, lr=1e-300, box_relaxation=3)
    net, prob = fb.torch_policy()
    x0 = prob.tensor(np.full((4, 1), 1.2))  # far beyond what |u| <= 1 holds: the law asks for more
    with torch.no_grad():
        u_true = rollout(net, prob, x0, None, 0.0).u
        u_wide = rollout(net, prob.with_box_scaled(3.0), x0, None, 0.0).u
    assert float(u_true.abs().max()) <= 1.0 + 1e-12 and float(u_wide.abs().max()) > 1.0
    assert make_reference(ocp, fb.options, 0).usable.all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("time_invariant", [False, True])
def test_cuda_training_exports_as_on_the_cpu(tmp_path, time_invariant: bool) -> None:
    """``device="cuda"``: the trained weights come back as float64 on the CPU, and every export path runs them."""
    ocp = _unstable_scalar(0.3, 0.1)
    if time_invariant:
        ocp = ot.OCP(
            states=ocp.x,
            controls=ocp.u,
            dynamics=ocp.dynamics_expr,
            dt=ocp.dt,
            phase_duration=None,
            horizon=1.0,
            running_cost=ocp.running_cost_expr,
            terminal_cost=ocp.terminal_cost_expr,
            control_bounds=(ocp.u_lb, ocp.u_ub),
            diffusion=ocp.diffusion,
            initial_state=ocp.initial_state,
            initial_spread=ocp.initial_spread,
        )
    runs = {}
    for device in ("cpu", "cuda"):
        fb = FBSDESolver(ocp, **QUICK)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ot.TrainingWarning)
            fb.train(iterations=5, seed=0, device=device, progress=False)
        assert fb.training_info["device"].startswith(device)
        assert all(p.device.type == "cpu" and p.dtype == torch.float64 for p in fb.network.parameters())
        loaded = FBSDESolver(ocp, checkpoint=fb.save(tmp_path / f"{device}-{time_invariant}.npz"))
        x = ocp.sample_initial_states(4, 2)
        runs[device] = np.array([loaded.controller(backend="numpy")(xi, 0) for xi in x])
        np.testing.assert_allclose(loaded.controller(backend="torch")(x, 0), runs[device], rtol=1e-9, atol=1e-9)
    # Different arithmetic (GPU kernels), the same training: the controls agree to a loose tolerance.
    np.testing.assert_allclose(runs["cuda"], runs["cpu"], rtol=1e-3, atol=1e-3)


def test_budget_figures_do_not_count_a_policy_that_cuts_through_a_constraint() -> None:
    """A ratio below 1.02 bought by violating a path constraint the reference keeps is not the target reached."""
    history = {
        "iteration": [0, 10, 20],
        "time": [0.1, 1.0, 2.0],
        "reference_ratio": [0.4, 1.05, 1.01],
        "reference_violation": [0.3, 0.0, 0.0],
    }
    figures = budget_figures(history, far_violation=1e-2)
    assert figures["iterations_to_1.10"] == 11 and figures["iterations_to_1.02"] == 21
    assert budget_figures(history)["iterations_to_1.02"] == 1  # without a threshold every ratio counts
    b = AutoBudget(target=1.02, time_limit=100.0, patience=20)
    assert not b.stop(0, math.inf, 0.0)  # the score a violating policy gets in train_network: never the target
