"""A problem's identity (``OCP.fingerprint``): the same on every CPU, different for a different problem."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.model.identity import canonical_numbers
from problems import lipm, pendulum

ROOT = Path(__file__).resolve().parents[1]


def _ulps(value: Any, rng: np.random.Generator, most: int = 4) -> np.ndarray:
    """``value`` with every finite entry moved by 1..``most`` ulps, in a random direction."""
    arr = np.array(value, dtype=float)
    flat = arr.reshape(-1)
    for i, v in enumerate(flat):
        if np.isfinite(v):
            toward = np.inf if rng.random() < 0.5 else -np.inf
            for _ in range(int(rng.integers(1, most + 1))):
                v = np.nextafter(v, toward)
            flat[i] = v
    return flat.reshape(arr.shape)


def _rebuild(ocp: ot.OCP, **changes: Any) -> ot.OCP:
    """The same OCP from its own parts, with ``changes`` applied (arrays, ``dt`` or expressions)."""
    parts: dict[str, Any] = {
        "states": ocp.x,
        "controls": ocp.u,
        "dynamics": ocp.dynamics_expr,
        "dt": ocp.dt,
        "phase_duration": ocp.phase_duration,
        "running_cost": ocp.running_cost_expr,
        "terminal_cost": ocp.terminal_cost_expr,
        "parameters": ocp.p,
        "parameter_values": ocp.parameter_values,
        "control_bounds": (ocp.u_lb, ocp.u_ub),
        "path_constraints": ocp.path_expr if ocp.nh else None,
        "path_bounds": (ocp.h_lb, ocp.h_ub) if ocp.nh else None,
        "diffusion": ocp.diffusion,
        "reset": ocp.reset_expr,
        "discretization": ocp.discretization,
        "initial_state": ocp.initial_state,
        "initial_spread": ocp.initial_spread,
    }
    parts.update(changes)
    return ot.OCP(**parts)


LIPM_KEYWORDS = {
    "g": 9.81,
    "com_height": 1.0,
    "step_length": (0.8, 0.8),
    "foot_size": (0.15, 0.15),
    "noise_scale": 1.0,
    "v_min": 1.0,
}


def test_same_problem_same_identity() -> None:
    a, b = lipm.walking_ocp(), lipm.walking_ocp()
    assert a.fingerprint() == b.fingerprint()
    assert _rebuild(a).fingerprint() == a.fingerprint()
    # Labels and the start distribution are not the problem.
    relabelled = _rebuild(a, initial_spread=np.zeros(4))
    assert relabelled.fingerprint() == a.fingerprint()


@pytest.mark.parametrize("seed", range(4))
def test_ulps_in_every_lipm_number_keep_the_identity(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ref = lipm.walking_ocp(**LIPM_KEYWORDS)
    # Through the factory: every physical keyword a few ulps off (dt and step time too).
    moved = {k: _ulps(v, rng) for k, v in LIPM_KEYWORDS.items()}
    moved["dt"], moved["step_time"] = _ulps(0.02, rng), _ulps(0.7, rng)
    assert lipm.walking_ocp(**{k: np.asarray(v).tolist() for k, v in moved.items()}).fingerprint() == ref.fingerprint()
    # Directly: every array of the OCP and the cost weights inside the expressions.
    scale = 1.0 + 2.0 * np.finfo(float).eps
    direct = _rebuild(
        ref,
        parameter_values=_ulps(ref.parameter_values, rng),
        control_bounds=(_ulps(ref.u_lb, rng), _ulps(ref.u_ub, rng)),
        path_bounds=(_ulps(ref.h_lb, rng), ref.h_ub),
        diffusion=_ulps(ref.diffusion, rng),
        dt=float(_ulps(ref.dt, rng)),
        running_cost=ref.running_cost_expr * scale,
        terminal_cost=ref.terminal_cost_expr * scale,
    )
    assert direct.fingerprint() == ref.fingerprint()


def _relative(value: Any, rel: float = 1e-6) -> Any:
    return (np.asarray(value, dtype=float) * (1.0 + rel)).tolist()


@pytest.mark.parametrize(
    "change",
    [
        {"step_length": _relative((0.8, 0.8))},
        {"step_length": (0.8 * (1 + 1e-6), 0.8)},
        {"cop_limit": _relative(0.075)},
        {"v_min": _relative(1.0)},
        {"dt": _relative(0.02), "step_time": _relative(0.7)},
        {"noise_scale": _relative(1.0)},
        {"g": _relative(9.81)},
        {"com_height": _relative(1.0)},
        {"foot_size": _relative((0.15, 0.15))},
        {"discretization": "exact"},
        {"reset": "fixed_step"},
    ],
    ids=lambda c: ",".join(c),
)
def test_a_changed_physical_number_changes_the_identity(change: dict[str, Any]) -> None:
    ref = lipm.walking_ocp(**LIPM_KEYWORDS)
    assert lipm.walking_ocp(**{**LIPM_KEYWORDS, **change}).fingerprint() != ref.fingerprint()


def test_a_changed_cost_weight_or_expression_changes_the_identity() -> None:
    ref = lipm.walking_ocp()
    u = ref.u
    weights = [
        _rebuild(ref, running_cost=ref.running_cost_expr * (1 + 1e-6)),
        _rebuild(ref, terminal_cost=ref.terminal_cost_expr * (1 + 1e-6)),
        _rebuild(ref, running_cost=ref.running_cost_expr + 1e-6 * 100 * u[0] ** 2),  # R_11 by 1e-6 relative
        _rebuild(ref, dynamics=ref.dynamics_expr * (1 + 1e-6)),
    ]
    prints = {w.fingerprint() for w in weights}
    assert ref.fingerprint() not in prints and len(prints) == len(weights)


def test_canonical_numbers_ignores_round_off_not_values() -> None:
    assert canonical_numbers([1.0, 1e-17, -0.0]) == canonical_numbers([1.0 + 2e-16, -2e-17, 0.0])
    assert canonical_numbers([1.0, 0.3]) != canonical_numbers([1.0, 0.3 * (1 + 1e-7)])
    assert canonical_numbers([1.0, np.inf, np.nan]) != canonical_numbers([1.0, -np.inf, np.nan])
    assert canonical_numbers(np.zeros((2, 3))) != canonical_numbers(np.zeros((3, 2)))


_PROBLEMS = {
    "lipm": "lipm.walking_ocp()",
    "lipm-vmin": "lipm.walking_ocp(v_min=1.0, cop_limit=0.15)",
    "lipm-exact": "lipm.walking_ocp(discretization='exact')",
    "lipm-rk4-step": "lipm.walking_ocp(discretization='rk4', reset='fixed_step')",
    "pendulum": "pendulum.swing_up_ocp()",
}


def _dispatched_cpu_features() -> list[str]:
    """numpy's optional (dispatched) CPU features that this CPU has: the ones NPY_DISABLE_CPU_FEATURES can turn off."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy < 2
        from numpy.core import _multiarray_umath as umath
    return [f for f in umath.__cpu_dispatch__ if umath.__cpu_features__.get(f)]


def test_identity_does_not_depend_on_numpy_cpu_kernels() -> None:
    """The fingerprints computed with numpy's wide-vector kernels disabled equal those computed with them."""
    features = _dispatched_cpu_features()
    if not features:
        pytest.skip("numpy has no optional kernels enabled here (none on this CPU, or NPY_DISABLE_CPU_FEATURES is set)")
    code = (
        "import json\nfrom problems import lipm, pendulum\n"
        f"print(json.dumps({{k: eval(v).fingerprint() for k, v in {_PROBLEMS!r}.items()}}))"
    )
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(features), "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, cwd=ROOT)
    assert json.loads(out.stdout) == {k: eval(v).fingerprint() for k, v in _PROBLEMS.items()}


def test_every_shipped_checkpoint_loads_for_its_problem() -> None:
    """Each index.json entry fits the problem its call builds; a mismatch fails here, never skips."""
    from solvers.fbsde import shipped_checkpoints

    entries = shipped_checkpoints()
    assert entries, "the FBSDE backend ships no checkpoint index"
    namespace = {"lipm": lipm, "pendulum": pendulum}
    for entry in entries:
        ocp = eval(entry["problem"], namespace)
        assert entry["fingerprint"] == ocp.fingerprint(), entry["scenario"]
        fb = ot.make_solver("fbsde", ocp, pretrained=entry["scenario"])
        assert fb.trained
        if entry["default"]:
            chosen = ot.make_solver("fbsde", ocp, pretrained=True)
            assert Path(chosen.checkpoint_path).name == entry["file"]
