"""Correctness tests of the ``fbsde`` backend (tiny trainings only; quality is checked by benchmarks/bench_fbsde.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ocp_toolbox as ot
from problems import lipm
from solvers.fbsde import FBSDESolver, TorchProblem, shipped_checkpoints, train_cli
from solvers.fbsde.learner import rollout

TINY = {"iterations": 3, "batch_size": 8, "progress": False, "value_fit_iterations": 3, "value_fit_samples": 32}


@pytest.fixture(scope="module")
def ocp() -> ot.OCP:
    return lipm.walking_ocp()


@pytest.fixture(scope="module")
def trained(ocp: ot.OCP) -> FBSDESolver:
    fb = ot.make_solver("fbsde", ocp)
    fb.train(seed=3, **TINY)
    return fb


def test_registered_and_options(ocp: ot.OCP) -> None:
    assert "fbsde" in ot.available_solvers()
    assert isinstance(ot.make_solver("fbsde", ocp), FBSDESolver)
    with pytest.raises(ot.SolverOptionError, match="hiden"):
        ot.make_solver("fbsde", ocp, hiden=16)
    with pytest.raises(ot.SolverOptionError, match="loss"):
        ot.make_solver("fbsde", ocp, loss="nonsense")


def test_refuses_control_channels_without_noise() -> None:
    with pytest.raises(ot.UnsupportedProblemError, match="range of the diffusion"):
        ot.make_solver("fbsde", lipm.walking_ocp(noise_scale=0.0))


def test_control_is_clipped_hamiltonian_minimiser(ocp: ot.OCP) -> None:
    prob = TorchProblem(ocp, torch.float64, "cpu")
    _, G = ocp.control_affine()
    R = ocp.control_cost_matrix()
    Vx = torch.randn(50, ocp.nx, dtype=torch.float64) * 5
    x = torch.as_tensor(ocp.sample_initial_states(50, 0))
    u = prob.control(x, Vx).numpy()
    Gx = np.array(G(ocp.initial_state))
    expected = np.clip(-0.5 * Vx.numpy() @ Gx @ np.linalg.inv(R).T, ocp.u_lb, ocp.u_ub)
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize("kw", [{}, {"v_min": 1.0}])
def test_bridge_and_matrix_evaluation_agree(kw: dict) -> None:
    ocp = lipm.walking_ocp(**kw)
    fb = FBSDESolver(ocp)
    x0 = torch.as_tensor(ocp.sample_initial_states(6, 1))
    dW = torch.randn(6, ocp.N, ocp.nw, dtype=torch.float64) * np.sqrt(ocp.dt)
    runs = [
        rollout(fb.network, TorchProblem(ocp, torch.float64, "cpu", ev), x0, dW, 0.1, penalty_weight=10.0)
        for ev in ("auto", "bridge")
    ]
    for name in ("x", "u", "cost", "plain_cost", "yN", "terminal", "worst_violation"):
        np.testing.assert_allclose(
            getattr(runs[0], name).detach(), getattr(runs[1], name).detach(), rtol=1e-11, atol=1e-14
        )


def test_same_seed_same_numbers(ocp: ot.OCP) -> None:
    a, b, c = (FBSDESolver(ocp) for _ in range(3))
    ha, hb = a.train(seed=7, **TINY), b.train(seed=7, **TINY)
    hc = c.train(seed=8, **TINY)
    assert ha["loss"] == hb["loss"] and ha["cost"] == hb["cost"]
    assert ha["loss"] != hc["loss"]
    for key, value in a.network.arrays().items():
        np.testing.assert_array_equal(value, b.network.arrays()[key])
    assert set(ha) >= {"iteration", "loss", "cost", "value_mismatch", "periodicity", "violation", "lr"}


def test_paths_agree_and_reinitialise_at_phase_start(trained: FBSDESolver, ocp: ot.OCP) -> None:
    X = ocp.sample_initial_states(4, 2)
    torch_ctrl, numpy_ctrl = trained.controller(backend="torch"), trained.controller(backend="numpy")
    singles = [trained.controller() for _ in range(4)]
    net, prob = trained.torch_policy()
    x = X.copy()
    state = None
    for k in range(2 * ocp.N + 3):
        ut, un = torch_ctrl(x, k), numpy_ctrl(x, k)
        us = np.stack([singles[i](x[i], k) for i in range(4)])
        with torch.no_grad():  # the network as trained (unfused) gives the same numbers
            xt = torch.as_tensor(x)
            if k % ocp.N == 0:
                state = net.initial_hidden(xt)
            Vx, state = net.step(xt, k, state)
            np.testing.assert_allclose(prob.control(xt, Vx).numpy(), ut, rtol=0, atol=1e-12)
        np.testing.assert_allclose(un, ut, rtol=0, atol=1e-12)
        np.testing.assert_allclose(us, ut, rtol=0, atol=1e-12)
        assert torch_ctrl.last_status == (ot.Status.SOLVED,) * 4
        x = np.array([np.asarray(ocp.step(r, u)).ravel() for r, u in zip(x, ut)])
        if k % ocp.N == ocp.N - 1:
            x = np.array([np.asarray(ocp.reset(r)).ravel() for r in x])
    # At a phase start the hidden state comes from the state alone: same as a fresh controller at k = 0.
    old, fresh = trained.controller(), trained.controller()
    for k in range(5):
        old(X[0], k)
    np.testing.assert_allclose(old(X[1], ocp.N), fresh(X[1], 0), rtol=0, atol=0)
    assert trained.controller()(X[0][None, :], 0).shape == (1, ocp.nu)


def test_solve_is_noiseless_policy_rollout(trained: FBSDESolver, ocp: ot.OCP) -> None:
    sol = trained.solve(ocp.initial_state)
    assert sol.x.shape == (ocp.N + 1, ocp.nx) and sol.u.shape == (ocp.N, ocp.nu)
    assert sol.status is ot.Status.SOLVED
    X, cost = ocp.plan_cost(ocp.initial_state, sol.u)
    np.testing.assert_allclose(sol.x, X)
    assert sol.cost == pytest.approx(cost)
    ctrl = trained.controller()
    np.testing.assert_allclose(sol.u[0], ctrl(ocp.initial_state, 0))
    assert np.all(np.abs(sol.u) <= ocp.u_ub + 1e-15)
    batch = trained.solve(ocp.sample_initial_states(3, 0))
    assert batch.x.shape == (3, ocp.N + 1, ocp.nx)
    assert np.isfinite(trained.value(ocp.initial_state))


def test_checkpoint_round_trip_and_errors(trained: FBSDESolver, ocp: ot.OCP, tmp_path) -> None:
    path = trained.save(tmp_path / "policy.npz", command="test")
    assert path.stat().st_size < 100_000
    loaded = ot.make_solver("fbsde", ocp, checkpoint=path)
    assert loaded.options == trained.options and loaded.training_info["command"] == "test"
    X = ocp.sample_initial_states(3, 5)
    np.testing.assert_array_equal(loaded.controller()(X, 0), trained.controller()(X, 0))
    np.testing.assert_array_equal(loaded.solve(X[0]).u, trained.solve(X[0]).u)

    with pytest.raises(ot.CheckpointError, match="another problem"):
        ot.make_solver("fbsde", lipm.walking_ocp(cop_limit=0.15), checkpoint=path)
    data = path.read_bytes()
    for name, content in (("trunc.npz", data[: len(data) // 2]), ("junk.npz", b"not a checkpoint at all")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ot.CheckpointError):
            ot.make_solver("fbsde", ocp, checkpoint=tmp_path / name)
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(ot.CheckpointError):
        ot.make_solver("fbsde", ocp, checkpoint=tmp_path / "flip.npz")
    with pytest.raises(ot.CheckpointError, match="no checkpoint file"):
        ot.make_solver("fbsde", ocp, checkpoint=tmp_path / "missing.npz")


def test_pretrained_lookup(ocp: ot.OCP) -> None:
    entries = shipped_checkpoints()
    if not any(e["fingerprint"] == ocp.fingerprint() for e in entries):
        pytest.skip("no shipped checkpoint for the default scenario yet")
    fb = ot.make_solver("fbsde", ocp, pretrained=True)
    assert fb.trained and fb.options["loss"] == "cost"
    with pytest.raises(ot.CheckpointError, match="lipm-box0.075"):
        ot.make_solver("fbsde", lipm.walking_ocp(step_time=0.6), pretrained=True)


def test_paper_loss_and_adaptive_penalty() -> None:
    ocp = lipm.walking_ocp(v_min=1.5)  # violated from the start: the weight must grow
    fb = FBSDESolver(ocp, loss="paper", penalty_every=2, penalty_weight=10.0)
    hist = fb.train(seed=0, **{**TINY, "iterations": 4})
    assert hist["penalty_weight"][-1] > 10.0
    assert fb.training_info["value_fit_rmse"] >= 0
    assert np.isfinite(hist["loss"]).all() and hist["violation"][0] > 0


def test_float32_and_nonlinear_problem() -> None:
    from problems.pendulum import swing_up_ocp

    pend = swing_up_ocp()
    fb = ot.make_solver("fbsde", pend)
    fb.train(seed=0, dtype="float32", **TINY)
    assert fb.options["dtype"] == "float32"
    sol = fb.solve(pend.initial_state)
    assert np.isfinite(sol.cost)
    traj = ot.simulate(pend, fb.controller(), np.tile(pend.initial_state, (2, 1)), n_phases=1, noise_scale=0.1)
    assert traj.u.shape == (2, pend.N, pend.nu)


def test_train_cli_writes_checkpoint(tmp_path, capsys) -> None:
    out = tmp_path / "cli.npz"
    args = ["--kw", "cop_limit=0.15", "--iterations", "2", "--batch-size", "4", "--seed", "1", "--out", str(out)]
    args += ["--option", "value_fit_iterations=2", "--option", "value_fit_samples=16"]
    assert train_cli([*args, "--no-progress"]) == 0
    fb = ot.make_solver("fbsde", lipm.walking_ocp(cop_limit=0.15), checkpoint=out)
    assert fb.training_info["seed"] == 1 and "--iterations 2" in fb.training_info["command"]
    assert train_cli(["--option", "loss=bad", "--iterations", "1", "--out", str(out)]) == 2
