"""Bad-input corpus across the public surface: every case is a typed ``ot.OCPToolboxError`` with a useful message.

Malformed OCP definitions are in ``tests/test_problem.py`` (``BAD_DEFINITIONS``), malformed
benchmark configs in ``tests/test_bench.py``, bridge inputs in ``tests/test_torch_bridge.py``;
this file covers solver names and options, problems a backend cannot take, start states,
checkpoints, and faults reaching a controller.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch
from conftest import CLIPPED, double_integrator

import ocp_toolbox as ot
from problems import lipm, pendulum

SOLVERS = ot.available_solvers()
OPTIONS = {"osqp-mpc": {"horizon": 60}, "ipopt-ms": {"horizon": 35}, "cvxpy-mpc": {"horizon": 35}}


def needs(name: str):
    return pytest.mark.skipif(name not in SOLVERS, reason=f"{name} not available here")


@pytest.fixture(scope="module")
def ocp() -> ot.OCP:
    return lipm.walking_ocp()


def make(name: str, ocp: ot.OCP, **kw):
    if name == "fbsde" and "checkpoint" not in kw and "pretrained" not in kw:
        kw["pretrained"] = True
    return ot.make_solver(name, ocp, **kw)


def kinked_ocp() -> ot.OCP:
    """A cost with a kink (``fabs``): no backend that linearises twice may take it."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    return ot.OCP(states=x, controls=u, dynamics=-x + u, dt=0.1, phase_duration=1.0, running_cost=ca.fabs(x) + u**2)


def no_noise_on_controls() -> ot.OCP:
    return double_integrator(dt=0.1, T=1.0, diffusion=np.diag([0.1, 0.0]))  # noise on the position only


def non_control_affine() -> ot.OCP:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(states=x, controls=u, dynamics=ca.vertcat(x[1], ca.sin(u)), dt=0.1, phase_duration=1.0,
                  running_cost=ca.sumsqr(x) + u**2, diffusion=np.diag([0.0, 0.1]))  # fmt: skip


def no_control_cost() -> ot.OCP:
    return double_integrator(dt=0.1, T=1.0, R=0.0)  # running cost |x|^2 alone


# (category, id, call, error class, message pattern)
CASES: list[tuple[str, str, Callable[[ot.OCP], object], type, str]] = [
    ("solver name", "typo suggests the closest", lambda o: ot.make_solver("osqp", o), ot.UnknownSolverError,
     "Did you mean 'osqp-mpc'.*Available solvers"),
    ("solver name", "empty name", lambda o: ot.make_solver("", o), ot.UnknownSolverError, "Available solvers"),
    ("solver name", "not a problem", lambda o: ot.make_solver("lqr", {"A": 1}), ot.SolverOptionError,
     "takes an ocp_toolbox.OCP"),
    ("solver options", "lqr unknown option", lambda o: ot.make_solver("lqr", o, mdoe="x"), ot.SolverOptionError,
     "Did you mean 'mode'"),
    ("solver options", "lqr bad operating point", lambda o: ot.make_solver("lqr", o,
     operating_point=(np.zeros(4), [1])), ot.SolverOptionError, "operating_point u"),
    ("solver options", "ipopt unknown option", lambda o: ot.make_solver("ipopt-ms", o, max_itr=5),
     ot.SolverOptionError, "max_iter"),
    ("solver options", "ipopt option as a keyword", lambda o: ot.make_solver("ipopt-ms", o, tol=1e-9),
     ot.SolverOptionError, r"IPOPT options go in solver_options=\{\.\.\.\}"),
    ("solver options", "ipopt bad value", lambda o: ot.make_solver("ipopt-ms", o, solver_options={"tol": -1.0}),
     ot.SolverOptionError, "tol"),
    ("solver options", "osqp-mpc unknown qp solver", lambda o: ot.make_solver("osqp-mpc", o, qp_solver="gurobi9"),
     ot.SolverOptionError, "qp_solver 'gurobi9' is not available"),
    ("solver options", "osqp-mpc zero tolerance", lambda o: ot.make_solver("osqp-mpc", o, eps=0.0),
     ot.SolverOptionError, "eps must be a positive"),
    ("solver options", "osqp-mpc unknown option", lambda o: ot.make_solver("osqp-mpc", o, qpsolver="osqp"),
     ot.SolverOptionError, "qp_solver"),
    ("solver options", "cvxpy-mpc unknown option", lambda o: ot.make_solver("cvxpy-mpc", o, horizont=3),
     ot.SolverOptionError, "horizont"),
    ("solver options", "fbsde bad dtype", lambda o: ot.make_solver("fbsde", o, dtype="float16"),
     ot.SolverOptionError, "dtype must be one of"),
    ("solver options", "fbsde checkpoint and pretrained", lambda o: ot.make_solver("fbsde", o, checkpoint="a.npz",
     pretrained=True), ot.SolverOptionError, "either checkpoint= or pretrained="),
    ("solver options", "fbsde unknown option", lambda o: ot.make_solver("fbsde", o, hiden=16), ot.SolverOptionError,
     "Did you mean 'hidden'"),
    ("unsupported problem", "osqp-mpc on a non-smooth problem", lambda o: ot.make_solver("osqp-mpc",
     kinked_ocp()), ot.UnsupportedProblemError, "uses fabs"),
    ("unsupported problem", "cvxpy-mpc on a nonlinear problem", lambda o: ot.make_solver("cvxpy-mpc",
     pendulum.swing_up_ocp()), ot.UnsupportedProblemError, "linear"),
    ("unsupported problem", "fbsde without noise on the control channel", lambda o: ot.make_solver("fbsde",
     no_noise_on_controls()), ot.UnsupportedProblemError, "range"),
    ("unsupported problem", "fbsde on dynamics nonlinear in u", lambda o: ot.make_solver("fbsde",
     non_control_affine()), ot.UnsupportedProblemError, "control-affine"),
    ("unsupported problem", "lqr without a control cost", lambda o: ot.make_solver("lqr", no_control_cost()).solve(
     [1.0, 0.0]), ot.UnsupportedProblemError, "positive-definite"),
    ("unsupported problem", "no shipped checkpoint for this problem", lambda o: ot.make_solver("fbsde",
     lipm.walking_ocp(step_length=0.5), pretrained=True), ot.CheckpointError, "no shipped checkpoint fits"),
    ("simulate", "start of the wrong size", lambda o: ot.simulate(o, ot.ConstantController(o), np.zeros(5)),
     ot.InvalidInputError, "shape"),
    ("simulate", "NaN start", lambda o: ot.simulate(o, ot.ConstantController(o), [np.nan, 0, 0, 0]),
     ot.InvalidInputError, "NaN"),
    ("simulate", "noise of the wrong shape", lambda o: ot.simulate(o, ot.ConstantController(o), o.initial_state,
     noise=np.zeros((1, 3, 4))), ot.InvalidInputError, "noise must have shape"),
    ("simulate", "fractional phase count", lambda o: ot.simulate(o, ot.ConstantController(o), o.initial_state,
     n_phases=1.5), ot.InvalidInputError, "n_phases"),
    ("controller", "constant control of the wrong size", lambda o: ot.ConstantController(o, [0.0]),
     ot.InvalidInputError, "shape"),
    ("problem", "unknown LIPM reset", lambda o: lipm.walking_ocp(reset="jump"), ot.ProblemDefinitionError,
     "fixed_start"),
    ("problem", "unknown torch function", lambda o: o.torch_function("dynamics"), ot.ProblemDefinitionError,
     "use one of"),
]  # fmt: skip


def _requirements(call_id: str) -> list[str]:
    return [name for name in ("ipopt-ms", "osqp-mpc", "cvxpy-mpc", "fbsde") if name.split("-")[0] in call_id]


@pytest.mark.parametrize(
    ("category", "call", "error", "pattern"),
    [
        pytest.param(cat, call, err, pat, id=f"{cat}: {name}", marks=[needs(n) for n in _requirements(name)])
        for cat, name, call, err, pat in CASES
    ],
)
def test_corpus(ocp, category, call, error, pattern):
    with pytest.raises(error, match=pattern) as info:
        call(ocp)
    assert isinstance(info.value, ot.OCPToolboxError)
    assert len(str(info.value)) > 25  # says what is wrong, not just a code


BAD_STARTS = {"wrong size": np.zeros(3), "NaN": np.array([0, 0, np.nan, 1.0]), "inf": np.array([0, np.inf, 0, 0]),
              "not numeric": "start", "empty batch": np.zeros((0, 4))}  # fmt: skip


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("start", sorted(BAD_STARTS))
def test_bad_start_states_are_typed_errors(ocp, solver, start):
    with pytest.raises(ot.InvalidInputError):
        make(solver, ocp, **OPTIONS.get(solver, {})).solve(BAD_STARTS[start])


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("horizon", [0, -3, 2.5, True, "60"])
def test_bad_horizons_are_typed_errors(ocp, solver, horizon):
    with pytest.raises(ot.SolverOptionError, match="horizon"):
        make(solver, ocp, horizon=horizon)


@pytest.mark.parametrize("solver", SOLVERS)
def test_non_finite_state_reaching_a_controller_gives_a_flagged_finite_control(ocp, solver):
    ctrl = make(solver, ocp, **OPTIONS.get(solver, {})).controller()
    ctrl.reset()
    good = ctrl(ocp.initial_state, 0)
    assert np.isfinite(good).all()
    for bad in (np.array([np.nan, -0.4, 1.5, 1.5]), np.array([np.inf, -0.4, 1.5, 1.5])):
        u = ctrl(bad, 1)
        assert np.isfinite(u).all() and (ocp.u_lb <= u).all() and (u <= ocp.u_ub).all()
        assert ctrl.last_status[0] is not ot.Status.SOLVED
    batch = np.tile(ocp.initial_state, (3, 1))
    batch[1, 2] = np.nan
    ctrl.reset()
    u = ctrl(batch, 0)
    assert np.isfinite(u).all() and ctrl.last_status[1] is not ot.Status.SOLVED
    assert ctrl.last_status[0].success and ctrl.last_status[2].success


# ------------------------------------------------------------------ checkpoints
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    if "fbsde" not in SOLVERS:
        pytest.skip("fbsde not available")
    path = tmp_path_factory.mktemp("ckpt") / "policy.npz"
    solver = ot.make_solver("fbsde", lipm.walking_ocp(), pretrained=True)
    solver.save(path)
    return path


def _corrupt(path: Path, out: Path, how: str) -> Path:
    data = path.read_bytes()
    if how == "truncated":
        out.write_bytes(data[: len(data) // 2])
    elif how == "random bytes":
        out.write_bytes(np.random.default_rng(0).bytes(len(data)))
    elif how == "flipped byte":
        arr = bytearray(data)
        arr[len(arr) * 3 // 4] ^= 0xFF
        out.write_bytes(bytes(arr))
    elif how == "empty":
        out.write_bytes(b"")
    elif how == "not a checkpoint":
        np.savez(out, weights=np.zeros(3))
        return out.with_suffix(".npz") if out.suffix != ".npz" else out
    elif how == "torch pickle":
        torch.save({"weights": torch.zeros(3)}, out)
    return out


@pytest.mark.parametrize("how", ["truncated", "random bytes", "flipped byte", "empty", "not a checkpoint",
                                 "torch pickle"])  # fmt: skip
def test_damaged_checkpoint_is_a_typed_error(checkpoint, tmp_path, how):
    bad = _corrupt(checkpoint, tmp_path / "bad.npz", how)
    with pytest.raises(ot.CheckpointError):
        ot.make_solver("fbsde", lipm.walking_ocp(), checkpoint=bad)


def test_checkpoint_for_another_problem_or_version(checkpoint, tmp_path):
    with pytest.raises(ot.CheckpointError, match="another problem"):
        ot.make_solver("fbsde", lipm.walking_ocp(cop_limit=0.15), checkpoint=checkpoint)
    with pytest.raises(ot.CheckpointError):
        ot.make_solver("fbsde", lipm.walking_ocp(), checkpoint=tmp_path / "missing.npz")
    import json

    with np.load(checkpoint) as data:
        payload = {k: data[k] for k in data.files}
    header = json.loads(bytes(payload["meta"]).decode())
    header["version"] += 1  # a file from a future format
    payload["meta"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    future = tmp_path / "future.npz"
    np.savez(future, **payload)
    with pytest.raises(ot.CheckpointError, match="version"):
        ot.make_solver("fbsde", lipm.walking_ocp(), checkpoint=future)


# ------------------------------------------------------------------ solver faults through ot.Status
@needs("osqp-mpc")
def test_qp_not_converged_is_reported_and_the_loop_goes_on_or_stops(ocp):
    starved = ot.make_solver("osqp-mpc", lipm.walking_ocp(v_min=1.0), horizon=60, max_iter=1, eps=1e-9,
                             soft_qp_solver="osqp")  # fmt: skip
    sol = starved.solve(starved.ocp.initial_state)
    assert not sol.status.success and np.isfinite(sol.u).all()
    assert (np.abs(sol.u) <= 0.075 + CLIPPED).all()
    goes_on = ot.simulate(starved.ocp, starved.controller(), starved.ocp.initial_state, n_phases=1)
    assert goes_on.success[0] and "safe fallback" in goes_on.statuses()
    stops = ot.simulate(starved.ocp, starved.controller(), starved.ocp.initial_state, n_phases=1,
                        stop_on_failure=True)  # fmt: skip
    assert not stops.success[0] and stops.failed_at[0] == 0 and "safe fallback" in stops.failure[0]


@needs("ipopt-ms")
def test_ipopt_iteration_limit_is_reported_never_nan(ocp):
    starved = ot.make_solver("ipopt-ms", ocp, solver_options={"max_iter": 1})
    sol = starved.solve(ocp.initial_state + np.array([0, 0, 0.3, -0.3]))
    assert sol.status is ot.Status.ITERATION_LIMIT and not sol.success
    traj = ot.simulate(ocp, starved.controller(), ocp.initial_state, n_phases=1)
    assert np.isfinite(traj.u).all() and (np.abs(traj.u_requested) <= 0.075 + CLIPPED).all()
