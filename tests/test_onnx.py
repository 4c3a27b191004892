"""The ONNX export of an ``fbsde`` policy step, run with onnxruntime against ``fb.controller()``.

The exported model must give the controller's controls (clipping and the safe fallback
included) to 1e-6 over whole phases, for several states at once and one state at a time,
across a phase boundary (where the graph restarts the recurrent state itself) and from a
start in the middle of a phase (``restart``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ocp_toolbox as ot
from problems import lipm
from solvers.fbsde.onnx_export import OnnxUnavailableError, export_onnx

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install -e '.[onnx]')")

TINY = {"iterations": 3, "batch_size": 8, "progress": False, "value_fit_iterations": 3, "value_fit_samples": 32}
TOL = 1e-6  # onnxruntime's graph against the controller's numpy path: float64, other kernels and fused products


class OnnxPolicy:
    """The deployment loop of the docs: the recurrent state carried from call to call by the caller."""

    def __init__(self, path: Path) -> None:
        self.sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        meta = self.sess.get_modelmeta().custom_metadata_map
        self.hidden, self.N = int(meta["hidden"]), int(meta["N"])
        self.s: np.ndarray | None = None

    def reset(self) -> None:
        self.s = None

    def __call__(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        first = self.s is None or self.s.shape[0] != x.shape[0]
        if first:
            self.s = np.zeros((x.shape[0], 2 * self.hidden))
        feed = {"x": x, "s": self.s, "k": np.array(k, dtype=np.int64), "restart": np.array(first)}
        u, self.s, fallback = self.sess.run(None, feed)
        return u, fallback


def export(fb: Any, tmp_path: Path, name: str) -> OnnxPolicy:
    path = export_onnx(fb, tmp_path / f"{name}.onnx")
    assert path == tmp_path / f"{name}.onnx" and path.is_file()
    return OnnxPolicy(path)


def check_against_controller(fb: Any, model: OnnxPolicy, n_states: int, n_phases: int) -> ot.Trajectory:
    """Replay a noisy closed loop of ``fb.controller()`` through the model: batched, then one state at a time."""
    ocp = fb.ocp
    x0 = ocp.sample_initial_states(n_states, 0)
    traj = ot.simulate(ocp, fb.controller(), x0, n_phases=n_phases, noise_scale=0.1, seed=1)
    assert traj.success.all()
    K = traj.u.shape[1]
    model.reset()
    for k in range(K):  # the whole batch per call (the controller's torch path made traj)
        u, fallback = model(traj.x[:, k], k)
        assert not fallback.any()
        np.testing.assert_allclose(u, traj.u_requested[:, k], rtol=0, atol=TOL, err_msg=f"sample {k}")
    for b in range(n_states):  # one state per call (the controller's single-state path)
        ctrl = fb.controller()
        ctrl.reset()
        model.reset()
        for k in range(K):
            expected = ctrl(traj.x[b, k], k)
            u, _ = model(traj.x[b, k][None, :], k)
            np.testing.assert_allclose(u[0], expected, rtol=0, atol=TOL, err_msg=f"state {b}, sample {k}")
    assert np.all(traj.u_requested >= ocp.u_lb) and np.all(traj.u_requested <= ocp.u_ub)
    return traj


@pytest.fixture(scope="module")
def lipm_fb() -> Any:
    return ot.make_solver("fbsde", lipm.walking_ocp(), pretrained=True)


def test_pretrained_lipm_policy_matches_the_controller_over_two_phases(lipm_fb: Any, tmp_path: Path) -> None:
    model = export(lipm_fb, tmp_path, "lipm")
    assert model.N == lipm_fb.ocp.N and model.hidden == lipm_fb.options.network.hidden
    traj = check_against_controller(lipm_fb, model, n_states=6, n_phases=2)
    box = lipm_fb.ocp.u_ub
    assert np.isclose(np.abs(traj.u_requested), box).mean() > 0.1  # the clip to the box is exercised


def test_start_in_mid_phase_restarts_from_the_state(lipm_fb: Any, tmp_path: Path) -> None:
    model = export(lipm_fb, tmp_path, "lipm")
    ocp = lipm_fb.ocp
    x = ocp.sample_initial_states(4, 0)
    ctrl = lipm_fb.controller()
    ctrl.reset()
    for k in range(10, 10 + ocp.N):  # crosses the phase start at k = N (no reset applied: the numbers only)
        expected = ctrl(x, k)
        u, _ = model(x, k)
        np.testing.assert_allclose(u, expected, rtol=0, atol=TOL, err_msg=f"sample {k}")
        x = x + 0.01 * np.sin(k + np.arange(x.size).reshape(x.shape))


def test_a_row_that_is_not_finite_gets_the_safe_control_like_the_controller(lipm_fb: Any, tmp_path: Path) -> None:
    model = export(lipm_fb, tmp_path, "lipm")
    x = lipm_fb.ocp.sample_initial_states(3, 0)
    x[1, 2] = np.nan
    ctrl = lipm_fb.controller(backend="numpy")
    ctrl.reset()
    expected = ctrl(x, 0)
    u, fallback = model(x, 0)
    assert fallback.tolist() == [False, True, False]
    assert [s is ot.Status.SAFE_FALLBACK for s in ctrl.last_status] == [False, True, False]
    np.testing.assert_allclose(u, expected, rtol=0, atol=TOL)
    np.testing.assert_array_equal(u[1], ot.safe_control(lipm_fb.ocp))


def test_freshly_trained_pendulum_policy(tmp_path: Path) -> None:
    """A tiny training on another problem: the export is not LIPM-only."""
    fb = ot.make_solver("fbsde", ot.make_problem("pendulum"), hidden=8)
    fb.train(seed=0, **TINY)
    check_against_controller(fb, export(fb, tmp_path, "pendulum"), n_states=4, n_phases=1)


def test_state_dependent_control_matrix_is_written_out(tmp_path: Path) -> None:
    """The cart-pole's ``G(x)`` depends on the angle: ``-1/2 R^-1 G(x)^T`` is written out as ONNX operations."""
    fb = ot.make_solver("fbsde", ot.make_problem("cartpole-stabilization"), hidden=8)
    fb.train(seed=0, **TINY)
    assert fb.policy.M is None  # the case under test
    check_against_controller(fb, export(fb, tmp_path, "cartpole"), n_states=4, n_phases=1)


def test_metadata_records_sizes_and_problem(lipm_fb: Any, tmp_path: Path) -> None:
    model = export(lipm_fb, tmp_path, "lipm")
    meta = model.sess.get_modelmeta().custom_metadata_map
    ocp = lipm_fb.ocp
    assert (int(meta["nx"]), int(meta["nu"])) == (ocp.nx, ocp.nu)
    assert meta["fingerprint"] == str(ocp.fingerprint())
    assert [i.name for i in model.sess.get_inputs()] == ["x", "s", "k", "restart"]
    assert [o.name for o in model.sess.get_outputs()] == ["u", "s_next", "safe_fallback"]


def test_untrained_policy_is_refused(tmp_path: Path) -> None:
    fb = ot.make_solver("fbsde", lipm.walking_ocp(), hidden=8)
    with pytest.raises(ot.SolverOptionError, match="no trained policy"):
        export_onnx(fb, tmp_path / "x.onnx")


def test_missing_onnx_says_how_to_install(lipm_fb: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    with pytest.raises(OnnxUnavailableError, match=r'pip install -e "\.\[onnx\]"') as info:
        export_onnx(lipm_fb, tmp_path / "x.onnx")
    assert isinstance(info.value, ot.OCPToolboxError) and isinstance(info.value, ImportError)
    assert not (tmp_path / "x.onnx").exists()
