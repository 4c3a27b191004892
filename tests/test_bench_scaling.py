"""The scale benchmark: its registered config, and the scaling section that reads the sizes off the cells.

The exponents are checked on rows whose times follow a known power law (no timing measured here);
one cell of the registered config runs cut short, so the sizes it records are the problem's and the
solver's own.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ocp_toolbox.lab.bench import available_configs, load_config, run_cell
from ocp_toolbox.lab.bench.scaling import scaling_lines, scaling_series, write_scaling_figure


def _row(solver: str, sweep: str, nx: int, horizon: int, seconds: float) -> dict:
    return {"sweep": sweep, "solver": solver, "nx": nx, "horizon": horizon, "call_time_median": seconds, "error": None}


def test_exponents_of_known_power_laws() -> None:
    rows = [_row("a", "states", n, 20, 1e-6 * n**2) for n in (9, 15, 21, 39)]
    rows += [_row("b", "states", n, 20, 3e-6 * n**1.5) for n in (9, 15, 21, 39)]
    rows += [_row("a", "horizon", 21, h, 2e-5 * h) for h in (10, 20, 40, 80)]
    rows += [_row("a", "horizon", 21, 40, 1.0) | {"error": "failed"}]  # a failed cell takes no part
    series = {(s.sweep, s.solver): s for s in scaling_series(rows)}
    assert series[("states", "a")].exponent == pytest.approx(2.0)
    assert series[("states", "b")].exponent == pytest.approx(1.5)
    assert series[("horizon", "a")].against == "horizon" and series[("horizon", "a")].exponent == pytest.approx(1.0)
    text = "\n".join(scaling_lines(rows))
    assert "| states | a | states | 9: 81, 15: 225, 21: 441, 39: 1521 | 2.00 |" in text
    assert scaling_lines([_row("a", "noise", 4, 20, 1e-3)]) == []  # nothing varies: no section
    # Solvers with horizons of their own in a noise sweep: no solver's horizon varies, so no scaling either.
    assert scaling_lines([_row("a", "noise", 4, 20, 1e-3), _row("b", "noise", 4, 35, 1e-3)]) == []


def test_the_figure_is_written_only_for_a_scaling_sweep(tmp_path) -> None:
    rows = [_row("a", "states", n, 20, 1e-6 * n**2) for n in (9, 15)]
    assert write_scaling_figure(rows, tmp_path) == ["scaling.png"] and (tmp_path / "scaling.png").stat().st_size
    assert write_scaling_figure([_row("a", "s", 9, 20, 1e-3)], tmp_path / "none") == []


def test_the_scale_config_sweeps_the_chains_states_and_the_horizon() -> None:
    assert "scale" in available_configs()
    cfg = load_config("scale")
    states = [c for c in cfg.cells if c.sweep == "states"]
    horizon = [c for c in cfg.cells if c.sweep == "horizon"]
    assert {c.problem_options["masses"] for c in states} == {3, 4, 5, 6, 7, 8}
    assert {c.solver_options["horizon"] for c in horizon} == {10, 20, 40, 80}
    backends = {c.backend or c.solver for c in cfg.cells}
    assert backends == {"ipopt-ms", "fatrop-ms", "osqp-mpc"} and len(cfg.cells) == 40
    cell = next(c for c in states if c.problem_options["masses"] == 3 and c.solver == "fatrop-ms")
    row = run_cell(dataclasses.replace(cell, rollouts=1))
    assert row["error"] is None and (row["nx"], row["nu"], row["horizon"]) == (9, 3, 20)
    assert row["success_rate"] == 1.0 and np.isfinite(row["cost_mean"])
