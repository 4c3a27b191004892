"""The stationary FBSDE policy of a time-invariant problem (``solvers.fbsde.stationary``).

On a time-invariant double integrator with a control box: the policy's start against the
textbook Riccati gain, one control per state whatever the sample, the parameter as an input
(a target changed at run time), checkpoints, the refusals, and that a short training lowers
the cost. Trainings here are a few dozen iterations on small batches (seconds); what the
policy reaches with the default training is measured by ``benchmarks/bench_fbsde_general.py
--only cartpole-ti quadrotor-ti``, not asserted here.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
import torch
from conftest import double_integrator_model

import ocp_toolbox as ot
from ocp_toolbox.errors import SolverOptionError
from solvers.fbsde import FBSDESolver, learner
from solvers.fbsde.calibration import calibrate
from solvers.fbsde.checkpoint import read_checkpoint, save_checkpoint
from solvers.fbsde.controller import FBSDEController
from solvers.fbsde.model import TorchProblem, control_map
from solvers.fbsde.network import FBSDENetwork
from solvers.fbsde.options import FBSDEOptions
from solvers.fbsde.rollout import training_starts
from solvers.fbsde.stationary import (
    StationaryNetwork,
    phased_twin,
    stationary_skip,
    stationary_start,
    training_ocp,
)
from solvers.fbsde.stationary_policy import StationaryController

DT, T = 0.1, 1.5
Q, R, QF = 1.0, 0.5, 5.0
BOX = 1.0
ROUND_OFF = 1e-10  # the start law through the network's normalisation and the pseudo-inverse of M, in float64
SAME_ARITHMETIC = 1e-12  # the numpy, torch and CasADi paths of the same small MLP

# Small trainings: a handful of reference solves and held-out rollouts, a short value fit.
#: The stationary MLP (not the default first-sample law), which this file tests.
MLP = {"time_invariant_policy": "stationary"}
FAST = {
    "batch_size": 64,
    "report_starts": 4,
    "report_rollouts": 256,
    "value_fit_iterations": 50,
    "value_fit_samples": 512,
}


def ti_double_integrator(target: float | None = None, **kw) -> ot.OCP:
    """``p' = v, v' = u``, ``|u| <= 1``, no phases, a 1.5 s horizon, noise on the velocity; optionally a target."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    params: dict = {}
    e = x[0]
    if target is not None:
        tgt = ca.SX.sym("target")
        params = {"parameters": tgt, "parameter_values": [target]}
        e = x[0] - tgt
    return ot.OCP(
        **double_integrator_model(x, u),
        dt=DT,
        phase_duration=None,
        horizon=T,
        running_cost=Q * (e**2 + x[1] ** 2) + R * u**2,
        terminal_cost=QF * (e**2 + x[1] ** 2),
        control_bounds=([-BOX], [BOX]),
        diffusion=np.array([[0.0], [1.0]]),
        initial_state=[1.0, 0.0],
        initial_spread=[0.5, 0.5],
        name="ti-double-integrator-box",
        **params,
        **kw,
    )


def hand_gain() -> np.ndarray:
    """The textbook Riccati gain at sample 0 of the horizon (Euler: ``A = [[1, dt], [0, 1]]``, ``B = [0, dt]``)."""
    A, B = np.array([[1.0, DT], [0.0, 1.0]]), np.array([[0.0], [DT]])
    P = QF * np.eye(2)
    for _ in range(round(T / DT)):
        K = -np.linalg.solve(R * DT + B.T @ P @ B, B.T @ P @ A)
        P = Q * DT * np.eye(2) + A.T @ P @ A + A.T @ P @ B @ K
    return K


def started_network(ocp: ot.OCP, opts: FBSDEOptions) -> tuple[StationaryNetwork, TorchProblem]:
    """The network as a first training starts it: calibrated, the skip at the start law (no training step)."""
    tocp = training_ocp(ocp, opts)
    start = stationary_start(tocp, opts, control_map(tocp))
    assert start is not None and start.kind == "riccati"
    net = StationaryNetwork(tocp.nx, opts.network.hidden, opts.network.value_hidden, tocp.N, opts.network.head).to(
        torch.float64
    )
    prob = TorchProblem(tocp, torch.float64, "cpu")
    calibrate(net, tocp, prob, 64, opts.sampling.train_noise, np.random.default_rng(1), opts.network.skip_scale, start)
    stationary_skip(net, start)
    return net, prob


@pytest.fixture(scope="module")
def trained() -> FBSDESolver:
    fb = FBSDESolver(ti_double_integrator(), **MLP, **FAST)
    fb.train(iterations=20, seed=0, progress=False)
    return fb


# ------------------------------------------------------------------ the start
def test_start_is_the_riccati_law_at_sample_0() -> None:
    ocp = ti_double_integrator()
    opts = FBSDEOptions()
    net, prob = started_network(ocp, opts)
    K = hand_gain()
    start = stationary_start(ocp, opts, control_map(ocp))
    np.testing.assert_allclose(start.K[0], K, rtol=1e-12)
    np.testing.assert_allclose(start.K[-1], K, rtol=1e-12)  # one law for every sample
    xs = np.random.default_rng(3).normal(size=(16, 2))
    with torch.no_grad():
        x = prob.tensor(xs)
        u = prob.unclipped_control(x, net.value_gradient(x)).numpy()
    np.testing.assert_allclose(u, xs @ K.T, atol=ROUND_OFF)  # before training: exactly the LQR law (unclipped)


def test_parameter_input_start_is_the_law_about_the_target() -> None:
    ocp = ti_double_integrator(target=0.0)
    opts = FBSDEOptions.from_kwargs("fbsde", dict(parameter_spread=0.5))
    net, prob = started_network(ocp, opts)
    assert net.nx == 3  # [x; p]
    K = hand_gain()
    rng = np.random.default_rng(4)
    xs, targets = rng.normal(size=(16, 2)), rng.uniform(-0.5, 0.5, size=16)
    with torch.no_grad():
        x = prob.tensor(np.column_stack([xs, targets]))
        u = prob.unclipped_control(x, net.value_gradient(x)).numpy()
    shifted = xs - np.column_stack([targets, np.zeros(16)])
    np.testing.assert_allclose(u, shifted @ K.T, atol=ROUND_OFF)  # the Riccati law about each target


# ------------------------------------------------------------------ the controller
def test_same_control_for_the_same_state_at_any_sample(trained: FBSDESolver) -> None:
    ctrl = trained.controller()
    assert isinstance(ctrl, StationaryController)
    x = np.array([0.4, -0.3])
    u0 = ctrl(x, 0)
    for k in (1, 7, 14, 15, 123):
        np.testing.assert_array_equal(ctrl(x, k), u0)
    assert ctrl.last_status == (ot.Status.SOLVED,)
    xs = trained.ocp.sample_initial_states(8, 1)
    batch = ctrl(xs, 5)  # the torch path
    single = np.stack([ctrl(row, 3) for row in xs])  # the numpy path
    np.testing.assert_allclose(batch, single, atol=SAME_ARITHMETIC)
    np.testing.assert_allclose(trained.controller(backend="numpy")(xs, 9), batch, atol=SAME_ARITHMETIC)
    fun = trained.policy_function()
    np.testing.assert_allclose(np.array(fun(x)).ravel(), u0, atol=SAME_ARITHMETIC)
    assert (np.abs(batch) <= BOX).all()


def test_closed_loop_and_plan(trained: FBSDESolver) -> None:
    ocp = trained.ocp
    traj = ot.simulate(ocp, trained.controller(), ocp.sample_initial_states(4, 2), n_phases=2, noise_scale=0.1, seed=0)
    assert traj.success.all()
    sol = trained.solve(ocp.initial_state)
    assert sol.status in (ot.Status.SOLVED, ot.Status.SOLVED_INACCURATE)
    assert sol.x.shape == (ocp.N + 1, 2) and np.isfinite(sol.cost)
    np.testing.assert_allclose(sol.u[3], trained.controller()(sol.x[3], 3), atol=SAME_ARITHMETIC)


def test_never_a_non_finite_control(trained: FBSDESolver) -> None:
    ctrl = trained.controller()
    u = ctrl(np.array([np.nan, 0.0]), 0)
    np.testing.assert_array_equal(u, [0.0])  # the safe control: zero projected onto the box
    assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
    u = ctrl(np.array([[0.1, 0.0], [np.inf, 0.0]]), 4)
    assert np.isfinite(u).all() and ctrl.last_status[1] is ot.Status.SAFE_FALLBACK


def test_untrained_policy_promises_nothing() -> None:
    fb = FBSDESolver(ti_double_integrator(), **MLP)
    assert fb.solve([1.0, 0.0]).status is ot.Status.NOT_SOLVED
    ctrl = fb.controller()
    ctrl([1.0, 0.0], 0)
    assert ctrl.last_status == (ot.Status.NOT_SOLVED,)


# ------------------------------------------------------------------ training
def test_short_training_lowers_the_cost() -> None:
    fb = FBSDESolver(ti_double_integrator(), **MLP, skip_init="zero", **FAST)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)  # two iterations from nothing are far, and say so
        fb.train(iterations=2, seed=0, progress=False)
    first = fb.training_report["cost_ratio"]
    fb.train(iterations=40, seed=1, progress=False)
    after = fb.training_report["cost_ratio"]
    assert fb.training_report["reference_solver"] == "ipopt-ms" and fb.training_report["reference_starts"] == 4
    assert after < first and after < 1.2, (first, after)
    assert fb.training_info["iterations"] == 42 and fb.training_info["network"] == "stationary"


def test_a_far_policy_reports_inaccurate() -> None:
    fb = FBSDESolver(ti_double_integrator(), **MLP, skip_init="zero", far_ratio=1.0001, **FAST)
    with pytest.warns(ot.TrainingWarning, match="open-loop reference"):
        fb.train(iterations=2, seed=0, progress=False)
    assert fb.training_report["far"] and fb.training_report["cost_ratio"] > 1.0001
    assert fb.policy.status is ot.Status.SOLVED_INACCURATE
    ctrl = fb.controller()
    ctrl([0.2, 0.0], 0)
    assert ctrl.last_status == (ot.Status.SOLVED_INACCURATE,)
    assert fb.solve([0.2, 0.0]).status is ot.Status.SOLVED_INACCURATE


# ------------------------------------------------------------------ parameters at run time
def test_parameter_input_follows_set_parameter_values() -> None:
    ocp = ti_double_integrator(target=0.0)
    fb = FBSDESolver(ocp, **MLP, parameter_spread=0.5, **FAST)
    fb.train(iterations=20, seed=0, progress=False)
    ctrl = fb.controller()  # made before the change: it follows it
    x = np.array([0.3, 0.0])  # the Riccati law about the targets 0 and +-0.4: -0.59, 0.20 and -1.38 (clipped)
    at_zero = ctrl(x, 0)
    fb.set_parameter_values([0.4])
    ahead = ctrl(x, 0)
    fb.set_parameter_values([-0.4])
    behind = ctrl(x, 0)
    assert ahead[0] > at_zero[0] + 0.05 and behind[0] < at_zero[0] - 0.05  # towards the target
    # The plan follows it too, priced with the table in effect.
    sol = fb.solve(x)
    assert sol.u[0, 0] < 0 and sol.x[-1, 0] < x[0]
    with pytest.raises(ot.UnsupportedProblemError, match="parameter_spread"):
        fb.set_parameter_values([0.9])  # outside the box it was trained on
    np.testing.assert_array_equal(fb.parameter_values, [[-0.4]])  # a refused table leaves the old one


def test_policy_without_parameter_input_refuses_a_new_table() -> None:
    fb = FBSDESolver(ti_double_integrator(target=0.0), **MLP)
    with pytest.raises(ot.UnsupportedProblemError, match="parameter_spread"):
        fb.set_parameter_values([0.4])


# ------------------------------------------------------------------ checkpoints
def test_checkpoint_round_trip(trained: FBSDESolver, tmp_path: Path) -> None:
    path = trained.save(tmp_path / "stationary.npz")
    assert FBSDESolver.checkpoint_info(path)["network"] == "stationary"
    loaded = FBSDESolver(trained.ocp, checkpoint=path)
    assert loaded.trained and isinstance(loaded.network, StationaryNetwork)
    xs = trained.ocp.sample_initial_states(5, 7)
    np.testing.assert_array_equal(loaded.controller()(xs, 3), trained.controller()(xs, 3))
    assert loaded.value(xs[0]) == trained.value(xs[0])
    assert loaded.training_report == trained.training_report
    # A header without the key is an LSTM checkpoint's (the format before the stationary network).
    arrays, meta = read_checkpoint(path)
    del meta["network"]
    old = save_checkpoint(tmp_path / "old.npz", arrays, meta)
    with pytest.raises(ot.CheckpointError, match="lstm network"):
        FBSDESolver(trained.ocp, checkpoint=old)


def test_parameter_input_checkpoint_keeps_its_box(tmp_path: Path) -> None:
    ocp = ti_double_integrator(target=0.0)
    fb = FBSDESolver(ocp, **MLP, parameter_spread=0.5, **FAST)
    fb.train(iterations=3, seed=0, progress=False)
    loaded = FBSDESolver(ocp, checkpoint=fb.save(tmp_path / "p.npz"))
    assert loaded.options.network.parameter_spread == 0.5
    loaded.set_parameter_values([0.3])
    fb.set_parameter_values([0.3])
    np.testing.assert_array_equal(loaded.controller()([0.1, 0.0], 0), fb.controller()([0.1, 0.0], 0))
    with pytest.raises(ot.SolverOptionError, match="parameter_spread"):
        FBSDESolver(ocp, checkpoint=tmp_path / "p.npz", parameter_spread=0.2)  # the architecture is the checkpoint's


# ------------------------------------------------------------------ refusals
def test_refusals_say_what_to_use(trained: FBSDESolver, tmp_path: Path) -> None:
    with pytest.raises(ot.SolverOptionError, match="backend='numpy'"):
        trained.controller(backend="compiled")
    with pytest.raises(ot.SolverOptionError, match="required|numpy"):
        trained.compiled_policy(required=True)
    assert trained.compiled_policy() is None
    with pytest.raises(ot.SolverOptionError, match="policy_function"):
        trained.export_onnx(tmp_path / "p.onnx")
    with pytest.raises(ot.SolverOptionError, match="no parameters"):
        FBSDESolver(ti_double_integrator(), **MLP, parameter_spread=0.5)
    with pytest.raises(ot.SolverOptionError, match="one number or 1"):
        FBSDESolver(ti_double_integrator(target=0.0), **MLP, parameter_spread=(0.5, 0.5))


def _rewritten(ocp: ot.OCP, **keywords: Any) -> ot.OCP:
    """``ocp``'s model, running cost and parameter with this file's box and noise, and ``keywords`` (time, table)."""
    return ot.OCP(
        states=ocp.x,
        controls=ocp.u,
        dynamics=ocp.dynamics_expr,
        dt=DT,
        running_cost=ocp.running_cost_expr,
        parameters=ocp.p,
        control_bounds=([-BOX], [BOX]),
        diffusion=np.array([[0.0], [1.0]]),
        **keywords,
    )


def test_refuses_a_parameter_trajectory_and_spread_with_phases() -> None:
    ocp = ti_double_integrator(target=0.0)
    moving = ti_double_integrator(target=0.0)
    moving = _rewritten(
        moving,
        phase_duration=None,
        horizon=T,
        terminal_cost=moving.terminal_cost_expr,
        parameter_values=np.linspace(0.0, 1.0, 5)[:, None],
    )
    with pytest.raises(ot.UnsupportedProblemError, match="parameter trajectory"):
        FBSDESolver(moving, **MLP)
    phased = _rewritten(ocp, phase_duration=T, parameter_values=[0.0])
    with pytest.raises(ot.SolverOptionError, match="time-invariant"):
        FBSDESolver(phased, parameter_spread=0.5)


def test_capabilities_take_time_invariant_problems() -> None:
    caps = FBSDESolver.capabilities
    assert caps.time_invariant and "phased" not in caps.hints
    assert "fbsde" in ot.available_solvers(ti_double_integrator())


# ------------------------------------------------------------------ on-policy starts (visited_fraction)
def test_visited_starts_are_rows_of_the_visited_states() -> None:
    ocp, opts = ti_double_integrator(), FBSDEOptions.from_kwargs("fbsde", dict(visited_fraction=0.25))
    visited = np.full((50, 2), 100.0) + np.arange(50.0)[:, None]  # far from any start the law draws
    visited[::2] = np.nan  # never drawn
    starts = training_starts(ocp, opts, 40, np.random.default_rng(3), visited=visited)
    fresh = training_starts(ocp, opts, 30, np.random.default_rng(3))
    np.testing.assert_array_equal(starts[:30], fresh)  # the others are drawn as without visited states
    finite_rows = {tuple(r) for r in visited[1::2]}
    assert all(tuple(r) in finite_rows for r in starts[30:])
    same = training_starts(ocp, opts, 40, np.random.default_rng(3))
    np.testing.assert_array_equal(training_starts(ocp, opts, 40, np.random.default_rng(3), visited=None), same)


def _batch_starts(monkeypatch: pytest.MonkeyPatch, net: torch.nn.Module, ocp: ot.OCP, fraction: float) -> list:
    """``(x0, x)`` of every batch of a 3-iteration :func:`~solvers.fbsde.learner.train_network`."""
    seen: list = []
    real = learner.rollout

    def spy(net_, prob_, x0, *args, **kw):
        r = real(net_, prob_, x0, *args, **kw)
        seen.append((x0.detach().numpy().copy(), r.x.detach().numpy().copy()))
        return r

    monkeypatch.setattr(learner, "rollout", spy)
    opts = FBSDEOptions.from_kwargs("fbsde", dict(visited_fraction=fraction, batch_size=16))
    prob = TorchProblem(ocp, torch.float64, "cpu")
    learner.train_network(
        net, ocp, prob, opts, iterations=3, batch_size=16, seed=0, progress=False, lr=1e-3, relaxation=1.0
    )
    return seen


def test_stationary_training_starts_from_the_previous_batch_states(monkeypatch: pytest.MonkeyPatch) -> None:
    ocp = ti_double_integrator()
    net, _ = started_network(ocp, FBSDEOptions())
    seen = _batch_starts(monkeypatch, net, ocp, 0.5)
    for (_, x_prev), (x0, _) in zip(seen[:-1], seen[1:], strict=True):
        rows = x_prev.reshape(-1, 2)
        hits = [(np.abs(rows - s).max(1) == 0).any() for s in x0]
        assert hits[8:] == [True] * 8 and not any(hits[:8]), hits  # the last half: states it visited


def test_phased_training_starts_ignore_visited_fraction(monkeypatch: pytest.MonkeyPatch) -> None:
    ocp = phased_twin(ti_double_integrator())
    starts = []
    for fraction in (0.0, 0.5):
        torch.manual_seed(0)
        net = FBSDENetwork(ocp.nx, 8, 8, ocp.N).to(torch.float64)
        starts.append([x0 for x0, _ in _batch_starts(monkeypatch, net, ocp, fraction)])
        monkeypatch.undo()
    for a, b in zip(*starts, strict=True):
        np.testing.assert_array_equal(a, b)  # phase starts, whatever the option


@pytest.mark.parametrize("fraction", [1.5, -0.1])
def test_visited_fraction_outside_0_1_is_refused(fraction: float) -> None:
    with pytest.raises(ot.SolverOptionError, match="visited_fraction"):
        FBSDEOptions.from_kwargs("fbsde", {"visited_fraction": fraction})


# ---------------------------------------------------------------------- the default: the first-sample law
def test_default_time_invariant_policy_is_the_first_sample_law_of_the_phased_policy(tmp_path) -> None:
    """The phased policy trained on the horizon as one phase; its controller restarts at every call."""
    ocp = ti_double_integrator()
    fb = FBSDESolver(ocp, **FAST)
    assert fb.first_sample and not fb.stationary and fb.options.network.time_invariant_policy == "first_sample"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ot.TrainingWarning)
        fb.train(iterations=5, seed=0, progress=False)
    assert isinstance(fb.network, FBSDENetwork) and fb.network.N == ocp.N
    ctrl = fb.controller(backend="numpy")
    x = np.array([0.7, -0.2])
    u0 = ctrl(x, 0)
    ctrl(np.array([-0.3, 0.4]), 1)  # another state in between: nothing is carried to the next call
    np.testing.assert_array_equal(ctrl(x, 17), u0)
    # It is the phased controller's control at a phase start, from the same weights.
    phased = FBSDEController(fb.policy, backend="numpy")
    np.testing.assert_array_equal(phased(x, 0), u0)
    xs = ocp.sample_initial_states(5, 3)
    torch_ctrl = fb.controller(backend="torch")
    np.testing.assert_allclose(torch_ctrl(xs, 9), np.array([ctrl(xi, 0) for xi in xs]), rtol=1e-9, atol=1e-12)
    # The checkpoint keeps the kind; a new parameter row is refused, naming what takes one.
    loaded = FBSDESolver(ocp, checkpoint=fb.save(tmp_path / "first.npz"))
    assert loaded.first_sample
    np.testing.assert_array_equal(loaded.controller(backend="numpy")(x, 3), u0)
    with pytest.raises(SolverOptionError, match="contradicts the checkpoint"):
        FBSDESolver(ocp, checkpoint=tmp_path / "first.npz", time_invariant_policy="stationary")
    target = ti_double_integrator(target=0.0)
    with pytest.raises(ot.UnsupportedProblemError, match="time_invariant_policy='stationary'"):
        FBSDESolver(target, **FAST).set_parameter_values([0.5])
    with pytest.raises(SolverOptionError, match="time_invariant_policy='stationary'"):
        FBSDESolver(target, parameter_spread=0.5)
