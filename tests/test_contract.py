"""The backend contract, checked for every registered backend on a linear, a constrained and nonlinear problems.

What every backend promises (see ``ocp_toolbox/contract/solver.py``):

- it takes the problem, or refuses it at construction with ``UnsupportedProblemError`` saying why;
- ``solve(x0)`` returns a ``Solution`` with ``x (H+1, nx)``, ``u (H, nu)``, a ``Status``, the
  shared stats keys (``STATS_KEYS``), and a finite plan and cost whenever the status is a success;
- a failed solve returns the safe plan (``safe_control`` held, priced by ``plan_cost``) with a
  non-success status and ``stats["note"]``;
- ``controller()`` answers ``(nx,)`` with ``(nu,)`` and ``(B, nx)`` with ``(B, nu)``, one status
  per row, never a NaN;
- ``prepare()`` returns the seconds it spent (a float);
- ``set_parameter_values`` works or refuses with a typed error;
- options are typed and documented: an unknown one is a ``SolverOptionError``,
  ``type(solver).Options.describe()`` documents every field;
- set-ups are logged at INFO, fallbacks once at WARNING (safe) or INFO (soft), then at DEBUG.

The refusal test runs on every (backend, problem) pair; the others on the pairs a backend
accepts (decided by its ``check_problem``, so a backend that accepts a problem and then fails
on it fails here rather than being skipped).
"""

from __future__ import annotations

import logging
import math
import re
import warnings
from typing import Any

import numpy as np
import pytest
from conftest import ROUND_OFF

import ocp_toolbox as ot
from ocp_toolbox.contract.options import SolverOptions
from ocp_toolbox.contract.solution import STATS_KEYS

SOLVERS = ot.available_solvers()
PROBLEMS = ("lipm", "point-mass-wall", "pendulum", "cartpole-stabilization")
# Short horizons keep the NLP back-ends' set-up (one NLP per phase offset) quick; the contract is the same.
HORIZON = 10
PLAN_OWN = 1e-9  # a success's states and cost against plan_cost of its controls (shooting backends meet the dynamics)
SAME_TABLE = 1e-6  # the same problem solved again after the same table was set: to the backends' tolerance


_BUILT: dict[tuple[str, str], Any] = {}


def build(name: str, problem: str) -> ot.Solver:
    """The backend on a problem it accepts (cached)."""
    key = (name, problem)
    if key not in _BUILT:
        ocp = ot.make_problem(problem)
        _BUILT[key] = _fbsde(ocp, problem) if name == "fbsde" else ot.make_solver(name, ocp, horizon=HORIZON)
    return _BUILT[key]


def _fbsde(ocp: ot.OCP, problem: str) -> ot.Solver:
    """fbsde: the shipped policy on the LIPM; elsewhere a tiny training (two iterations), if it takes the problem."""
    if problem == "lipm":
        return ot.make_solver("fbsde", ocp, horizon=HORIZON, pretrained=True)
    fb = ot.make_solver("fbsde", ocp, horizon=HORIZON)
    with warnings.catch_warnings():  # two iterations may well be poor; the contract's shapes are what is tested
        warnings.simplefilter("ignore", ot.TrainingWarning)
        fb.train(iterations=2, batch_size=16, value_fit_iterations=0, seed=0, progress=False)
    return fb


def expected_safe_plan(
    solver: ot.Solver, x0: np.ndarray, start_sample: int = 0
) -> tuple[np.ndarray, np.ndarray, float]:
    """The safe plan computed here: the safe control held over the horizon, simulated and priced on the model."""
    ocp = solver.ocp
    u = np.tile(np.clip(np.zeros(ocp.nu), ocp.u_lb, ocp.u_ub), (solver.horizon, 1))
    x, cost = ocp.plan_cost(x0, u, start_sample, solver.parameter_values)
    return x, u, cost


def _accepts(name: str, problem: str) -> bool:
    try:
        ot.solver_class(name).check_problem(ot.make_problem(problem))
    except ot.UnsupportedProblemError:
        return False
    return True


CASES = [(name, problem) for name in SOLVERS for problem in PROBLEMS]
IDS = [f"{name}-{problem}" for name, problem in CASES]
ACCEPTED = [case for case in CASES if _accepts(*case)]
ACCEPTED_IDS = [f"{name}-{problem}" for name, problem in ACCEPTED]


# ---------------------------------------------------------------------- construction
@pytest.mark.parametrize(("name", "problem"), CASES, ids=IDS)
def test_accepts_the_problem_or_refuses_it_saying_why(name: str, problem: str) -> None:
    ocp = ot.make_problem(problem)
    options = {"pretrained": True} if (name, problem) == ("fbsde", "lipm") else {}
    try:
        solver = ot.make_solver(name, ocp, **options)
    except ot.UnsupportedProblemError as exc:
        message = str(exc)
        assert name in message and len(message) > 40, message  # names the backend and says why
        return
    assert isinstance(solver, ot.Solver) and solver.ocp is ocp and solver.horizon == ocp.default_horizon


# ---------------------------------------------------------------------- open loop
@pytest.mark.parametrize(("name", "problem"), ACCEPTED, ids=ACCEPTED_IDS)
def test_solve_returns_a_solution_of_the_promised_shape(name: str, problem: str) -> None:
    solver = build(name, problem)
    ocp = solver.ocp
    for x0, start in ((ocp.initial_state, 0), (ocp.sample_initial_states(1, rng=3)[0], 4)):
        sol = solver.solve(x0, start_sample=start)
        assert isinstance(sol, ot.Solution) and isinstance(sol.status, ot.Status)
        assert sol.x.shape == (solver.horizon + 1, ocp.nx) and sol.u.shape == (solver.horizon, ocp.nu)
        np.testing.assert_array_equal(sol.x[0], x0)
        if sol.status.success:
            assert np.isfinite(sol.x).all() and np.isfinite(sol.u).all() and math.isfinite(sol.cost)
            X, cost = ocp.plan_cost(x0, sol.u, start, solver.parameter_values)  # the cost is the plan's own
            np.testing.assert_allclose(sol.x, X, rtol=PLAN_OWN, atol=PLAN_OWN)
            assert sol.cost == pytest.approx(cost, rel=PLAN_OWN, abs=ROUND_OFF)
    batch = solver.solve(ocp.sample_initial_states(2, rng=1))
    assert batch.u.shape == (2, solver.horizon, ocp.nu) and len(batch.status) == 2


@pytest.mark.parametrize(("name", "problem"), ACCEPTED, ids=ACCEPTED_IDS)
def test_stats_hold_the_shared_keys(name: str, problem: str) -> None:
    solver = build(name, problem)
    sol = solver.solve(solver.ocp.initial_state)
    assert set(STATS_KEYS) <= set(sol.stats), sorted(sol.stats)
    assert type(sol.stats["iterations"]) is int and sol.stats["iterations"] >= 0
    assert isinstance(sol.stats["solver_status"], str)
    assert isinstance(sol.stats["solver_time"], float) and 0.0 <= sol.stats["solver_time"] <= sol.solve_time
    assert isinstance(sol.stats["violation"], float) and sol.stats["violation"] >= 0.0
    if not solver.ocp.nh:
        assert sol.stats["violation"] == 0.0


# How to make each backend fail (a starved iteration budget where it has one), on which problem.
STARVED: dict[str, tuple[str, dict[str, Any]]] = {
    "ipopt-ms": ("point-mass-wall", {"solver_options": {"max_iter": 1}, "soft_fallback": False}),
    "fatrop-ms": ("point-mass-wall", {"solver_options": {"max_iter": 1}, "soft_fallback": False}),
    "osqp-mpc": ("lipm", {"max_iter": 1, "eps": 1e-12}),
    "cvxpy-mpc": ("lipm", {"qp_solver": "OSQP", "max_iter": 1, "retry_qp_solver": None}),
    "lqr": ("cartpole-swing-up", {}),  # no budget: the upright LQR policy diverges from hanging down
    "fbsde": ("point-mass-wall", {}),  # untrained: no policy yet
}


@pytest.mark.parametrize("name", SOLVERS)
def test_a_failed_solve_returns_the_safe_plan(name: str) -> None:
    assert name in STARVED, f"add a way to make {name} fail to STARVED"
    problem, options = STARVED[name]
    ocp = ot.make_problem(problem)
    x0 = ocp.initial_state
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cvxpy warns that a starved OSQP's answer "may be inaccurate": expected
        solver = ot.make_solver(name, ocp, **options)
        sol = solver.solve(x0)
        u = solver.controller()(x0, 0)
    assert not sol.status.success, (name, sol.status, sol.stats)
    X, U, cost = expected_safe_plan(solver, x0)
    np.testing.assert_array_equal(sol.u, U)
    np.testing.assert_allclose(sol.x, X, rtol=ROUND_OFF, atol=ROUND_OFF)
    assert sol.cost == pytest.approx(cost, rel=ROUND_OFF) and math.isfinite(sol.cost)
    assert "safe control" in sol.stats["note"]
    assert set(STATS_KEYS) <= set(sol.stats)
    assert np.isfinite(u).all()  # the closed loop goes on (a fallback where its solve fails), never a NaN
    if name == "fbsde":  # an untrained policy's controls are answered, but not as a solution
        ctrl = solver.controller()
        ctrl(x0, 0)
        assert ctrl.last_status == (ot.Status.NOT_SOLVED,)


# ---------------------------------------------------------------------- closed loop
@pytest.mark.parametrize(("name", "problem"), ACCEPTED, ids=ACCEPTED_IDS)
def test_controller_answers_every_row_and_never_nan(name: str, problem: str) -> None:
    solver = build(name, problem)
    ocp = solver.ocp
    ctrl = solver.controller()
    assert isinstance(ctrl, ot.Controller)
    ctrl.reset()
    u = ctrl(ocp.initial_state, 0)
    assert u.shape == (ocp.nu,) and np.isfinite(u).all()
    assert len(ctrl.last_status) == 1 and isinstance(ctrl.last_status[0], ot.Status)
    X = ocp.sample_initial_states(3, rng=2)
    X[1, 0] = np.nan
    ctrl.reset()
    U = ctrl(X, 5)
    assert U.shape == (3, ocp.nu) and np.isfinite(U).all()
    assert len(ctrl.last_status) == 3 and all(isinstance(s, ot.Status) for s in ctrl.last_status)
    assert not ctrl.last_status[1].success  # the NaN row is flagged
    traj = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=1)
    assert np.isfinite(traj.u).all()


@pytest.mark.parametrize("name", SOLVERS)
def test_prepare_returns_the_seconds_spent(name: str) -> None:
    solver = build(name, "lipm")
    spent = solver.prepare()
    assert isinstance(spent, float) and spent >= 0.0
    # Everything is set up: a closed loop through every phase offset compiles nothing more.
    builds = solver.build_count
    ot.simulate(solver.ocp, solver.controller(), solver.ocp.sample_initial_states(2, rng=5), n_phases=1)
    assert solver.build_count == builds


@pytest.mark.parametrize(("name", "problem"), ACCEPTED, ids=ACCEPTED_IDS)
def test_parameter_values_are_followed_or_refused_with_a_typed_error(name: str, problem: str) -> None:
    solver = build(name, problem)
    x0 = solver.ocp.initial_state
    before = solver.solve(x0)
    try:
        solver.set_parameter_values(solver.ocp.parameter_values)  # the same table again
    except ot.UnsupportedProblemError as exc:
        assert solver.parameter_version == 0 and len(str(exc)) > 40
        return
    assert solver.parameter_version >= 1 and not solver.parameters_changed
    after = solver.solve(x0)
    assert after.status is before.status
    np.testing.assert_allclose(after.u, before.u, atol=SAME_TABLE)


# ---------------------------------------------------------------------- options
@pytest.mark.parametrize("name", SOLVERS)
def test_unknown_option_is_a_typed_error(name: str) -> None:
    ocp = ot.make_problem("lipm")
    with pytest.raises(ot.SolverOptionError, match="no_such_option"):
        ot.make_solver(name, ocp, no_such_option=1)


@pytest.mark.parametrize("name", SOLVERS)
def test_options_are_typed_and_every_one_is_documented(name: str) -> None:
    cls = ot.solver_class(name)
    assert issubclass(cls.Options, SolverOptions)
    rows = cls.Options.describe()
    names = [r.name for r in rows]
    assert names[:3] == ["horizon", "warm_start", "solver_options"]  # the shared base fields first
    undocumented = [r.name for r in rows if len(r.doc) < 15]
    assert not undocumented, f"{name}: options without documentation: {undocumented}"
    # Base fields a backend does not use say why (and a non-default value is refused with that reason).
    for field, reason in cls.Options.unsupported.items():
        assert reason and field in names
    solver = build(name, "lipm")
    assert isinstance(solver.options, cls.Options)
    assert solver.horizon == (solver.options.horizon or solver.ocp.default_horizon)


# ---------------------------------------------------------------------- logging
def test_the_toolbox_logger_is_quiet_by_default() -> None:
    assert any(isinstance(h, logging.NullHandler) for h in logging.getLogger("ocp_toolbox").handlers)


BUILDERS = [n for n in ("ipopt-ms", "osqp-mpc", "cvxpy-mpc") if n in SOLVERS]


@pytest.mark.parametrize("name", BUILDERS)
def test_building_a_layout_is_logged_with_its_time(name: str, caplog: pytest.LogCaptureFixture) -> None:
    ocp = ot.make_problem("point-mass-wall")
    with caplog.at_level(logging.INFO, logger="ocp_toolbox"):
        solver = ot.make_solver(name, ocp, horizon=HORIZON)
        solver.solve(ocp.initial_state, start_sample=3)
    built = [r for r in caplog.records if r.name.startswith("ocp_toolbox.solvers.") and r.levelno == logging.INFO]
    assert built, f"{name} logged no set-up"
    assert all(re.search(r" in \d+\.\d+ s\b", r.getMessage()) for r in built), [r.getMessage() for r in built]


def test_a_safe_fallback_is_logged_once_at_warning_then_at_debug(caplog: pytest.LogCaptureFixture) -> None:
    ocp = ot.make_problem("lipm")
    name, options = "osqp-mpc", {"max_iter": 1, "eps": 1e-12}
    ctrl = ot.make_solver(name, ocp, **options).controller()
    with caplog.at_level(logging.DEBUG, logger="ocp_toolbox"):
        for k in range(3):
            ctrl(ocp.initial_state, k)
            assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
    falls = [r for r in caplog.records if "safe fallback" in r.getMessage()]
    assert [r.levelno for r in falls] == [logging.WARNING, logging.DEBUG, logging.DEBUG]
    assert "iteration limit" in falls[0].getMessage() and name in falls[0].getMessage()


@pytest.mark.skipif("ipopt-ms" not in SOLVERS, reason="ipopt-ms is not available")
def test_the_receding_horizon_controller_logs_its_fallbacks(caplog: pytest.LogCaptureFixture) -> None:
    ocp = ot.make_problem("lipm")
    solver = ot.make_solver("ipopt-ms", ocp, horizon=HORIZON, solver_options={"max_iter": 1})
    ctrl = solver.controller()
    with caplog.at_level(logging.INFO, logger="ocp_toolbox"):
        ctrl(ocp.initial_state + np.array([0.0, 0.0, 0.3, -0.3]), 0)
        ctrl(ocp.initial_state + np.array([0.0, 0.0, 0.3, -0.3]), 1)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "safe fallback" in warnings[0].getMessage()
    assert warnings[0].name == "ocp_toolbox.solvers.ipopt_ms"
