"""Registry, protocols, status table and the command line."""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.lab.cli import main
from problems import lipm


def test_available_solvers_lists_lqr():
    names = ot.available_solvers()
    assert "lqr" in names and names == sorted(names)


def test_unknown_solver_lists_names_and_suggests():
    ocp = lipm.walking_ocp()
    with pytest.raises(ot.UnknownSolverError) as info:
        ot.make_solver("lqrr", ocp)
    message = str(info.value)
    assert "Did you mean 'lqr'" in message and "Available solvers: " in message
    assert isinstance(info.value, ot.OCPToolboxError)


def test_entry_point_group_declares_the_builtin_backends():
    names = {ep.name for ep in entry_points(group="ocp_toolbox.solvers")}
    assert "lqr" in names
    # The entry points are the only source: every available backend is declared there.
    assert set(ot.available_solvers()) <= names


def test_cli_lists_problems(capsys):
    assert main(["problems"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == ot.available_problems()
    factory = ot.problem_factory("lipm")
    assert f"{factory.__module__}:{factory.__qualname__}" in next(line for line in lines if line.startswith("lipm "))


def test_training_scenarios_are_registered_and_match_the_shipped_index():
    """The scenarios moved beside their problem: each rebuilds the problem its shipped checkpoint was trained on."""
    import json

    from ocp_toolbox.contract import plugins
    from solvers.fbsde import CHECKPOINT_DIR, SCENARIOS
    from solvers.fbsde.cli import _call_text, build_parser, scenarios

    table = scenarios()
    assert table == plugins.scenarios(solver="fbsde") and table
    index = {e["scenario"]: e for e in json.loads((CHECKPOINT_DIR / "index.json").read_text())["checkpoints"]}
    assert set(index) <= set(table)
    for name, entry in index.items():
        scenario = table[name]
        ocp = ot.make_problem(scenario.problem, **scenario.problem_options)
        assert ocp.fingerprint() == entry["fingerprint"], name
        assert _call_text(scenario.problem, dict(scenario.problem_options)) == entry["problem"]
        assert scenario.default == entry["default"]
        assert SCENARIOS[name] == (scenario.problem, dict(scenario.problem_options), dict(scenario.solver_options))
        # The recorded command still parses, and names this scenario.
        argv = entry["command"].split()[3:]  # after "python -m solvers.fbsde"
        assert build_parser().parse_args(argv).scenario == name


def test_unknown_problem_in_the_training_command_is_a_typed_error(capsys):
    from solvers.fbsde import train_cli

    assert train_cli(["--problem", "lipmm", "--iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'lipm'?" in err and "UnknownProblemError" not in err


def test_a_third_party_backend_plugs_in():
    class Hold(ot.Solver):
        name = "hold-zero"
        description = "test backend: zero controls"

        def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> ot.Solution:
            u = np.zeros((self.horizon, self.ocp.nu))
            x, cost = self.ocp.plan_cost(x0, u, start_sample)
            return ot.Solution(x, u, cost, ot.Status.SOLVED, 0.0)

    ot.register_solver(Hold)
    try:
        assert "hold-zero" in ot.available_solvers()
        ocp = lipm.walking_ocp()
        solver = ot.make_solver("hold-zero", ocp, horizon=5)
        ctrl = solver.controller()
        np.testing.assert_array_equal(ctrl(ocp.sample_initial_states(3, 0), 0), np.zeros((3, 2)))
        assert ctrl.last_status == (ot.Status.SOLVED,) * 3
    finally:
        from ocp_toolbox.contract import registry

        registry._registered.pop("hold-zero")


def test_receding_controller_never_returns_nan():
    class Broken(ot.Solver):
        name = "broken"

        def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> ot.Solution:
            u = np.full((self.horizon, self.ocp.nu), np.nan)
            return ot.Solution(np.zeros((self.horizon + 1, self.ocp.nx)), u, np.nan, ot.Status.NUMERICAL_ERROR, 0.0)

    ocp = lipm.walking_ocp()
    ctrl = Broken(ocp).controller()
    u = ctrl(ocp.initial_state, 0)
    np.testing.assert_array_equal(u, ot.safe_control(ocp))
    assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
    u = ctrl(np.array([np.nan, 0, 0, 0]), 1)
    assert np.isfinite(u).all() and ctrl.last_status == (ot.Status.INVALID_INPUT,)


def test_solver_refuses_non_ocp():
    with pytest.raises(ot.SolverOptionError, match="walking_ocp"):
        ot.make_solver("lqr", "not a problem")


def test_status_table():
    assert ot.Status.SOLVED.success and ot.Status.SOFT_FALLBACK.success
    assert not ot.Status.INFEASIBLE.success and not ot.Status.SAFE_FALLBACK.success
    for status in ot.Status:
        assert ot.Status.from_code(status.code) is status
    assert str(ot.Status.SOFT_FALLBACK) == "soft-constraint fallback"


def test_cli_lists_solvers(capsys):
    assert main(["solvers"]) == 0
    out = capsys.readouterr().out
    assert "lqr" in out and "available" in out


def test_python_dash_m_runs():
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-m", "ocp_toolbox", "solvers"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and "lqr" in result.stdout
