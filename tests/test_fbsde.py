"""Correctness tests of the ``fbsde`` backend (tiny trainings only; quality is checked by benchmarks/bench_fbsde.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import FEW_OPERATIONS, ROUND_OFF

import ocp_toolbox as ot
from problems import lipm
from solvers.fbsde import (
    DEFAULT_OPTIONS,
    FBSDEOptions,
    FBSDESolver,
    TorchProblem,
    read_checkpoint,
    read_meta,
    save_checkpoint,
    shipped_checkpoints,
    train_cli,
)
from solvers.fbsde.rollout import rollout

TINY = {"iterations": 3, "batch_size": 8, "progress": False, "value_fit_iterations": 3, "value_fit_samples": 32}
HAMILTONIAN = 1e-14  # the clipped Hamiltonian minimiser against the same formula in numpy: a few products
BRIDGE_RTOL, BRIDGE_ATOL = 1e-11, 1e-14  # the CasADi bridge and the matrix evaluation of one model, through a rollout
RICCATI_SKIP = 1e-9  # the Riccati-started skip, head silenced after one step at lr 1e-12, against the lqr policy
NOTHING_LEARNED = 1e-9  # skip weights after one step at lr 1e-12 from zero
FD_RTOL, FD_ATOL = 1e-5, 1e-7  # a central difference with h = 1e-6: truncation O(h^2), round-off O(eps / h)
FLOAT32 = 1e-5  # the float32 batch path against float64, relative to the largest control: ~100 float32 ulps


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


def test_options_are_typed_documented_and_refuse_what_a_policy_cannot_use(ocp: ot.OCP) -> None:
    rows = {r.name: r for r in FBSDEOptions.describe()}
    assert set(DEFAULT_OPTIONS) == set(rows) - {"horizon", "warm_start", "solver_options"}
    assert all(rows[k].default == v and rows[k].doc for k, v in DEFAULT_OPTIONS.items())
    with pytest.raises(TypeError):
        DEFAULT_OPTIONS["hidden"] = 8  # a read-only view
    fb = ot.make_solver("fbsde", ocp, horizon=70, dtype=torch.float32, iterations=np.int64(5))
    assert isinstance(fb.options, FBSDEOptions) and fb.horizon == fb.options.horizon == 70
    assert (
        fb.options.compute.dtype == "float32"
        and fb.options.schedule.iterations == 5
        and type(fb.options.schedule.iterations) is int
    )
    for key, value in (("warm_start", False), ("solver_options", {"tol": 1e-3})):
        assert rows[key].doc.startswith("Not used")
        with pytest.raises(ot.SolverOptionError, match=f"does not use option '{key}'"):
            ot.make_solver("fbsde", ocp, **{key: value})
    with pytest.raises(ot.SolverOptionError, match="near_fraction must be in"):
        ot.make_solver("fbsde", ocp, near_fraction=1.5)
    with pytest.raises(ot.SolverOptionError, match="'penalty_adapt' must be bool"):
        ot.make_solver("fbsde", ocp, penalty_adapt="yes")
    with pytest.raises(ot.SolverOptionError, match="hidden is fixed"):
        fb.train(hidden=8, progress=False)
    with pytest.raises(ot.SolverOptionError, match="horizon is fixed"):
        fb.train(horizon=10, progress=False)


def test_shipped_checkpoint_headers_are_read_whole() -> None:
    """Every shipped checkpoint's stored options are options of this version, read back unchanged.

    Options added after a checkpoint was trained take the value that reproduces how it was
    trained (``loss_scale`` 1: unscaled) or their default (the report's settings).
    """
    entries = shipped_checkpoints()
    assert entries
    for entry in entries:
        saved = read_meta(entry["path"])["options"]
        opts, notes = FBSDEOptions.from_checkpoint(saved)
        read = opts.training_dict()
        assert notes == [] and {k: read[k] for k in saved} == saved, entry["scenario"]
        if "loss_scale" not in saved:
            assert read["loss_scale"] == 1.0


def test_old_checkpoint_header_unknown_dropped_missing_defaulted(ocp: ot.OCP, tmp_path, caplog) -> None:
    """A header from another version: an unknown option is dropped with a note, a missing one defaulted."""
    arrays, meta = read_checkpoint(_default_checkpoint(ocp))
    options = dict(meta["options"])
    options.pop("near_scale")
    options["retired_option"] = 3
    old = save_checkpoint(tmp_path / "old.npz", arrays, {**meta, "options": options})
    with caplog.at_level("WARNING", logger="ocp_toolbox.solvers.fbsde"):
        fb = ot.make_solver("fbsde", ocp, checkpoint=old)
    assert fb.options.sampling.near_scale == FBSDEOptions().sampling.near_scale
    assert len(fb.checkpoint_notes) == 1 and "retired_option=3" in fb.checkpoint_notes[0]
    assert "retired_option" in caplog.text
    shipped = ot.make_solver("fbsde", ocp, pretrained=True)
    X = ocp.sample_initial_states(3, 1)
    np.testing.assert_array_equal(fb.controller()(X, 0), shipped.controller()(X, 0))
    # Before the option existed, checkpoints held the paper's head: a header without it means "lstm".
    options.pop("head")
    older = save_checkpoint(tmp_path / "older.npz", arrays, {**meta, "options": options})
    assert ot.make_solver("fbsde", ocp, checkpoint=older).options.network.head == "lstm"


def _default_checkpoint(ocp: ot.OCP) -> str:
    return next(e["path"] for e in shipped_checkpoints() if e["fingerprint"] == ocp.fingerprint() and e["default"])


def test_dependencies_go_one_way(trained: FBSDESolver, ocp: ot.OCP) -> None:
    """The solver makes policies and controllers; a controller needs only its policy, which knows no solver."""
    import ast
    from pathlib import Path

    import solvers.fbsde
    from solvers.fbsde import FBSDEController, TrainedPolicy

    root = Path(solvers.fbsde.__file__).parent

    def imports(name: str) -> set[str]:
        tree = ast.parse((root / f"{name}.py").read_text())
        return {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1}

    upstream = {"solver", "training", "learner", "checkpoint", "pretrained", "cli", "options"}
    for name in ("controller", "policy", "fused", "export"):
        assert not imports(name) & upstream, name
    alone = FBSDEController(TrainedPolicy(trained.network, ocp))  # no solver involved
    X = ocp.sample_initial_states(3, 8)
    run = {"n_phases": 1, "noise_scale": 0.1, "seed": 1}
    np.testing.assert_array_equal(
        ot.simulate(ocp, alone, X, **run).u_requested, ot.simulate(ocp, trained.controller(), X, **run).u_requested
    )
    assert trained.prepare() >= 0.0
    with pytest.raises(ot.SolverOptionError, match="TrainedPolicy"):
        FBSDEController(trained)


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
    np.testing.assert_allclose(u, expected, rtol=0, atol=HAMILTONIAN)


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
            getattr(runs[0], name).detach(), getattr(runs[1], name).detach(), rtol=BRIDGE_RTOL, atol=BRIDGE_ATOL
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
    run = {"n_phases": 2, "noise_scale": 0.1, "seed": 5}
    ref = ot.simulate(ocp, trained.controller(backend="torch"), X, **run)
    assert ref.statuses() == {"solved": ref.status.size}
    for traj in (
        ot.simulate(ocp, trained.controller(backend="numpy"), X, **run),
        ot.simulate(ocp, trained.controller(), X, batched=False, **run),  # one state per call
        # simulate copies the controller per rollout here: the copy needs buffers of its own
        ot.simulate(ocp, trained.controller(backend="numpy"), X, batched=False, **run),
    ):
        assert traj.statuses() == {"solved": traj.status.size}
        np.testing.assert_allclose(traj.u_requested, ref.u_requested, rtol=0, atol=ROUND_OFF)
    # The network as trained (unfused) gives the same controls along the same states.
    net, prob = trained.torch_policy()
    with torch.no_grad():
        for k in range(ref.n_samples):
            xt = torch.as_tensor(ref.x[:, k])
            if k % ocp.N == 0:
                state = net.initial_hidden(xt)
            Vx, state = net.step(xt, k, state)
            np.testing.assert_allclose(prob.control(xt, Vx).numpy(), ref.u_requested[:, k], rtol=0, atol=ROUND_OFF)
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
    assert np.all(np.abs(sol.u) <= ocp.u_ub + FEW_OPERATIONS)
    batch = trained.solve(ocp.sample_initial_states(3, 0))
    assert batch.x.shape == (3, ocp.N + 1, ocp.nx)
    assert np.isfinite(trained.value(ocp.initial_state))


def test_checkpoint_round_trip_and_errors(trained: FBSDESolver, ocp: ot.OCP, tmp_path) -> None:
    path = trained.save(tmp_path / "policy.npz", command="test")
    assert path.stat().st_size < 100_000
    loaded = ot.make_solver("fbsde", ocp, checkpoint=path)
    assert loaded.options == trained.options and loaded.training_info["command"] == "test"
    assert loaded.checkpoint_notes == [] and loaded.checkpoint_path == str(path)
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
    # A shipped default for the paper's problem must exist: a missing match is a failure, never a skip.
    assert any(e["fingerprint"] == ocp.fingerprint() and e["default"] for e in shipped_checkpoints())
    fb = ot.make_solver("fbsde", ocp, pretrained=True)
    assert fb.trained and fb.options.objective.loss == "cost"
    with pytest.raises(ot.CheckpointError, match="lipm-box0.075"):
        ot.make_solver("fbsde", lipm.walking_ocp(step_time=0.6), pretrained=True)


@pytest.mark.filterwarnings("ignore::ocp_toolbox.errors.TrainingWarning")  # 4 iterations: poor by design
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
    assert fb.options.compute.dtype == "float32"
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


def test_riccati_start_is_the_lqr_policy() -> None:
    """With the LSTM head silenced, the Riccati-started skip is exactly the LQR feedback (no box here)."""
    ocp = lipm.walking_ocp(cop_limit=float("inf"))
    fb = FBSDESolver(ocp, lr=1e-12, value_fit_iterations=0)
    assert fb.options.network.skip_init == "auto"
    fb.train(seed=0, iterations=1, batch_size=8, progress=False)
    with torch.no_grad():
        fb.network.head.weight.zero_()
        fb.network.head.bias.zero_()
    from solvers.fbsde import export

    x0 = ocp.sample_initial_states(1, 4)
    lqr = ot.simulate(ocp, ot.make_solver("lqr", ocp, mode="shrinking").controller(), x0, n_phases=1)
    fused = ot.simulate(ocp, fb.controller(backend="numpy"), x0, n_phases=1)  # fused from the current weights
    np.testing.assert_allclose(fused.u_requested, lqr.u_requested, rtol=RICCATI_SKIP, atol=RICCATI_SKIP)
    if export.compiler() is not None:  # unbounded controls: the kernel's clip must pass them through
        compiled = ot.simulate(ocp, fb.controller(backend="compiled"), x0, n_phases=1, batched=False)
        np.testing.assert_allclose(compiled.u_requested, fused.u_requested, rtol=0, atol=ROUND_OFF)
    zero = FBSDESolver(ocp, skip_init="zero", lr=1e-12, value_fit_iterations=0)
    with pytest.warns(ot.TrainingWarning, match="x the ipopt-ms open-loop reference"):  # nothing learned
        zero.train(seed=0, iterations=1, batch_size=8, progress=False)
    assert np.abs(zero.network.skip_A.detach().numpy()).max() < NOTHING_LEARNED


def test_riccati_start_refused_where_it_does_not_apply() -> None:
    from problems.pendulum import swing_up_ocp

    with pytest.raises(ot.UnsupportedProblemError, match="skip_init='zero'"):
        FBSDESolver(swing_up_ocp(), skip_init="riccati")
    with pytest.raises(ot.SolverOptionError, match="skip_init"):
        FBSDESolver(lipm.walking_ocp(), skip_init="lqr")
    fb = FBSDESolver(swing_up_ocp())
    fb.train(seed=0, **TINY)  # "auto" takes the time-varying LQR start where the Riccati one does not apply
    assert fb.training_info["skip_start"].startswith("time-varying LQR about the ipopt-ms plan")


class CasadiController(ot.Controller):
    """The policy's CasADi step as a controller: the LSTM state carried between calls, restarted at phase starts."""

    def __init__(self, ocp: ot.OCP, fun) -> None:
        self.ocp, self.fun = ocp, fun
        self.reset()

    def reset(self) -> None:
        self.s = np.zeros(self.fun.size1_in(1))

    def __call__(self, x, k: int) -> np.ndarray:
        i = int(k) % self.ocp.N
        u, s = self.fun(x, self.s, i, float(i == 0))
        self.s = np.asarray(s).ravel()
        self.last_status = (ot.Status.SOLVED,)
        return np.asarray(u).ravel()


def test_casadi_function_matches_the_numpy_path(trained: FBSDESolver, ocp: ot.OCP) -> None:
    import casadi as ca

    fun = trained.policy_function()
    assert fun.name_in() == ["x", "s", "k", "restart"] and fun.name_out() == ["u", "s_next"]
    x0 = ocp.sample_initial_states(1, 9)
    run = {"n_phases": 2, "noise_scale": 0.1, "seed": 2, "batched": False}
    via_casadi = ot.simulate(ocp, CasadiController(ocp, fun), x0, **run)
    via_numpy = ot.simulate(ocp, trained.controller(backend="numpy"), x0, **run)
    np.testing.assert_allclose(via_casadi.u_requested, via_numpy.u_requested, rtol=0, atol=ROUND_OFF)
    # Usable inside a CasADi graph: its Jacobian matches finite differences.
    xs = ca.MX.sym("x", ocp.nx)
    J = ca.Function("J", [xs], [ca.jacobian(fun(xs, np.zeros(fun.size1_in(1)), 3, 1.0)[0], xs)])
    x0 = ocp.initial_state + 0.01
    fd = np.column_stack(
        [
            (np.asarray(fun(x0 + e, 0, 3, 1.0)[0]) - np.asarray(fun(x0 - e, 0, 3, 1.0)[0])).ravel() / 2e-6
            for e in 1e-6 * np.eye(ocp.nx)
        ]
    )
    np.testing.assert_allclose(np.asarray(J(x0)), fd, rtol=FD_RTOL, atol=FD_ATOL)


def test_compiled_path_and_fallback(trained: FBSDESolver, ocp: ot.OCP, monkeypatch, tmp_path) -> None:
    import copy

    from solvers.fbsde import export

    if export.compiler() is None:
        with pytest.raises(ot.SolverOptionError, match="backend='numpy'"):
            trained.controller(backend="compiled")
        assert trained.controller().single_path == "numpy"
        return
    ctrl, ref = trained.controller(), trained.controller(backend="numpy")
    assert ctrl.single_path == "compiled" and ref.single_path == "numpy"
    x = ocp.sample_initial_states(1, 11)[0]
    for k in range(6):
        np.testing.assert_allclose(ctrl(x, k), ref(x, k), rtol=0, atol=ROUND_OFF)
    twin = copy.deepcopy(ctrl)  # simulate(batched=False) copies controllers: the copy needs its own buffers
    a, b = ctrl(x, 6), twin(x, 6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(ref(x, 6), a, rtol=0, atol=ROUND_OFF)
    twin(x + 0.1, 7)
    np.testing.assert_allclose(ctrl(x, 7), ref(x, 7), rtol=0, atol=ROUND_OFF)
    # A non-finite control from the kernel (its own test, not the controller's) is the safe control, flagged.
    twin._compiled.weights[: -2 * ocp.nu] = np.nan  # every weight but the box: NaN controls
    u = twin(x, 8)
    assert twin.last_status == (ot.Status.SAFE_FALLBACK,) and np.isfinite(u).all()
    # Without a compiler: "auto" keeps the numpy path, "compiled" says what to do.
    fresh = FBSDESolver(ocp, checkpoint=trained.save(tmp_path / "policy.npz"))
    monkeypatch.setattr(export, "compiler", lambda: None)
    assert fresh.controller().single_path == "numpy"
    with pytest.raises(ot.SolverOptionError, match="backend='numpy'"):
        fresh.controller(backend="compiled")


def test_float32_batch_path_agrees(trained: FBSDESolver, ocp: ot.OCP) -> None:
    X = ocp.sample_initial_states(16, 3)
    c64, c32 = trained.controller(backend="torch"), trained.controller(backend="torch", batch_dtype="float32")
    for k in range(4):
        u64, u32 = c64(X, k), c32(X, k)
        assert u32.dtype == np.float64
        np.testing.assert_allclose(u32, u64, rtol=0, atol=FLOAT32 * max(1.0, np.abs(u64).max()))
    with pytest.raises(ot.SolverOptionError, match="batch_dtype"):
        trained.controller(batch_dtype="float16")
