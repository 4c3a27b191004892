"""The benchmark suite: config parsing, cells, outputs written whole, serial = parallel."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

import ocp_toolbox as ot
from ocp_toolbox.contract import plugins
from ocp_toolbox.lab.bench import available_configs, config_text, load_config, run_bench, run_cell
from ocp_toolbox.lab.files import atomic_folder

CSV_ROUND_TRIP = 1e-12  # metrics.csv writes repr(float), which reads back exactly: round-off at most

SMALL = """
[run]
seeds = [0, 1]
rollouts = 3
n_phases = 2
latency_phases = 1

[problems.lipm]
factory = "lipm"

[problems.wide]
factory = "lipm"
options = { cop_limit = 0.15 }

[solvers]
names = ["lqr"]

[solvers.options.lqr]
mode = "shrinking"

[solvers.variants."lqr receding"]
solver = "lqr"
options = { mode = "receding", horizon = 60 }

[[scenarios]]
name = "noisy"
noise_scale = 0.1

[[sweeps]]
name = "robustness"
parameter = "noise_scale"
values = [0.0, 0.2]
problems = ["lipm"]
"""

TIMING = {"wall_time", "call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean",
          "call_times"}  # fmt: skip


def test_small_config_end_to_end_json_matches_csv(tmp_path):
    out = tmp_path / "run"
    rows = run_bench(SMALL, out=out, progress=False)
    # (2 problems x 1 scenario + 1 problem x 2 sweep values) x 2 seeds x 2 solver variants
    assert len(rows) == (2 * 2 + 2 * 2) * 2
    assert {r["solver"] for r in rows} == {"lqr", "lqr receding"}
    assert all(r["error"] is None for r in rows)
    files = {p.name for p in out.iterdir()}
    assert {"metrics.json", "metrics.csv", "cells.csv", "report.md", "robustness.png", "call_times.png"} <= files
    data = json.loads((out / "metrics.json").read_text())
    with open(out / "metrics.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(data["cells"])
    for cell, line in zip(data["cells"], table):
        for key in ("problem", "scenario", "solver"):
            assert line[key] == cell[key]
        for key in ("cost_mean", "success_rate", "max_state_violation", "max_control_violation", "noise_scale"):
            if cell[key] is None:  # no successful rollout: no cost
                assert line[key] == ""
            else:
                assert float(line[key]) == pytest.approx(cell[key], rel=CSV_ROUND_TRIP)
    report = (out / "report.md").read_text()
    assert "## lipm: noisy" in report and "## wide: noisy" in report and "Robustness" in report


def test_failed_cell_is_reported_and_others_complete(tmp_path):
    config = SMALL.replace('mode = "shrinking"', 'mode = "sideways"').replace('names = ["lqr"]', 'names = ["lqr"]')
    rows = run_bench(config, out=tmp_path / "bad", progress=False)
    assert all("SolverOptionError" in r["error"] for r in rows if r["solver"] == "lqr")
    good = SMALL + '\n[[scenarios]]\nname = "nonlinear"\nproblems = ["lipm"]\nproblem_options = { g = -1.0 }\n'
    rows = run_bench(good, out=tmp_path / "mixed", progress=False)
    failed = [r for r in rows if r["error"]]
    assert failed and all(r["scenario"] == "nonlinear" and "oscillator" in r["error"] for r in failed)
    assert len(rows) - len(failed) == 16 and all(r["success_rate"] is not None for r in rows if not r["error"])
    assert "failed: ProblemDefinitionError" in (tmp_path / "mixed" / "report.md").read_text()


def test_serial_and_parallel_give_identical_metrics(tmp_path):
    pytest.importorskip("distributed", reason="jobs > 1 runs on a local Dask cluster (the distributed extra)")
    serial = run_bench(SMALL, out=tmp_path / "s", jobs=1, progress=False)
    parallel = run_bench(SMALL, out=tmp_path / "p", jobs=2, progress=False)
    strip = [{k: v for k, v in r.items() if k not in TIMING} for r in serial]
    assert strip == [{k: v for k, v in r.items() if k not in TIMING} for r in parallel]
    assert [r["cell_id"] for r in serial] == [r["cell_id"] for r in parallel]
    assert len({r["cell_id"] for r in serial}) == len(serial)


def test_jobs_is_the_old_name_of_workers():
    from ocp_toolbox.lab.cli import build_parser

    assert build_parser().parse_args(["bench", "--jobs", "3"]).workers == 3
    assert build_parser().parse_args(["bench", "--workers", "3"]).workers == 3
    assert build_parser().parse_args(["bench"]).workers is None  # serially, as before
    with pytest.raises(SystemExit):  # argparse: one of --workers / --scheduler
        build_parser().parse_args(["bench", "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"])


def test_interrupted_run_leaves_no_partial_files(tmp_path):
    out = tmp_path / "out"
    run_bench(SMALL, out=out, progress=False)
    before = sorted(p.name for p in out.iterdir())

    def interrupted(folder: Path) -> None:
        (folder / "metrics.json").write_text("{half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_folder(out, interrupted)
    assert sorted(p.name for p in out.iterdir()) == before  # the previous run is intact
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left
    with pytest.raises(KeyboardInterrupt):
        atomic_folder(tmp_path / "fresh", interrupted)
    assert not (tmp_path / "fresh").exists()


def test_rerun_replaces_a_run_cleanly(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    run_bench(SMALL, out=out, progress=False)
    assert not (out / "stale.txt").exists() and (out / "report.md").exists()


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("[run]\nseeds = [0]\nrolouts = 3\n", r"'run.rolouts' \(line 3\).*Did you mean 'rollouts'"),
        ("[run]\nseeds = 'zero'\n", r"'run.seeds' \(line 2\)"),
        ("[run]\nn_phases = -1\n", r"'run.n_phases' \(line 2\).*positive integer"),
        ("[solvers]\nnames = ['no-such-solver']\n", r"'solvers.names' \(line 2\).*not available"),
        ("[problems.x]\nfactory = 'nowhere'\n", "unknown problem factory"),
        ("[[scenarios]]\nname = 'a'\nnoise = 0.1\n", r"'scenarios\[0\].noise' \(line 3\).*noise_scale"),
        ("[[scenarios]]\nname = 'a'\nnoise_scale = -1\n", r"'noise_scale' \(line 3\)"),
        ("[[sweeps]]\nparameter = 'cop_limit'\nvalues = [1]\n", r"'sweeps\[0\].parameter' \(line 2\)"),
        ("[run\nseeds = [0]\n", "not valid TOML.*line 1"),
        ("[bogus]\n", r"'config.bogus' \(line 1\)"),
    ],
)
def test_malformed_config_names_key_and_line(text, pattern):
    with pytest.raises(ot.ConfigError, match=pattern):
        load_config(text)


def test_default_config_parses_and_missing_file():
    cfg = load_config(None)
    assert cfg.cells and {c.backend for c in cfg.cells} == set(ot.available_solvers())
    assert load_config(config_text(None)).cells == cfg.cells
    with pytest.raises(ot.ConfigError, match="does not exist"):
        load_config(Path("/nonexistent/bench.toml"))


def test_default_config_is_the_registered_package_data_file():
    """No config is embedded in the core: ``default`` is an entry point naming a TOML file shipped as package data."""
    assert "default" in available_configs()
    reference = plugins.registered(plugins.CONFIGS)["default"]
    package, _, filename = reference.partition(":")
    from importlib import resources

    text = resources.files(package).joinpath(filename).read_text()
    assert config_text(None) == text == config_text("default") == config_text(reference)
    # Its baseline and problems are data of the file, which the parsed config carries.
    raw = tomllib.loads(text)
    cfg = load_config(None)
    baseline = raw["run"]["speed_baseline"]
    assert cfg.speed_baseline == (baseline if baseline in ot.available_solvers() else None)
    assert {c.problem for c in cfg.cells} == set(raw["problems"])
    assert {c.factory for c in cfg.cells} == {spec["factory"] for spec in raw["problems"].values()}


def test_print_config_prints_the_registered_default(capsys):
    from ocp_toolbox.lab.cli import main

    assert main(["bench", "--print-config"]) == 0
    assert capsys.readouterr().out == config_text(None)


def test_a_config_without_problems_runs_the_default_configs_problems():
    default = tomllib.loads(config_text(None))["problems"]
    cfg = load_config("[run]\nrollouts = 1\n\n[solvers]\nnames = ['lqr']\n")
    assert {c.problem for c in cfg.cells} == set(default)


def test_problems_are_found_by_registered_name_or_module_function():
    factory = ot.problem_factory("pendulum")
    reference = f"{factory.__module__}:{factory.__qualname__}"
    text = (
        f"[problems.by_name]\nfactory = 'pendulum'\n\n[problems.by_reference]\nfactory = '{reference}'\n\n"
        "[solvers]\nnames = ['lqr']\n"
    )
    cfg = load_config(text)
    assert {c.problem: c.factory for c in cfg.cells} == {"by_name": "pendulum", "by_reference": reference}
    with pytest.raises(ot.ConfigError, match=r"'problems.x.factory'.*unknown problem factory.*Did you mean 'pendulum'"):
        load_config("[problems.x]\nfactory = 'pendulm'\n")


NONLINEAR_PROBLEMS = {"cartpole-stabilization", "pendulum", "planar-quadrotor"}
RECEDING = {"ipopt-ms", "osqp-mpc", "osqp-mpc (daqp)", "lqr", "lqr (hover)"}  # every solver of the config: H = 50


def test_nonlinear_config_is_registered_with_its_problems_and_solvers():
    """``nonlinear``: a registered package data file; each problem against ipopt-ms, osqp-mpc (OSQP, DAQP) and lqr."""
    assert "nonlinear" in available_configs()
    package, _, filename = plugins.registered(plugins.CONFIGS)["nonlinear"].partition(":")
    from importlib import resources

    assert config_text("nonlinear") == resources.files(package).joinpath(filename).read_text()
    cfg = load_config("nonlinear")
    assert {c.problem for c in cfg.cells} == {c.factory for c in cfg.cells} == NONLINEAR_PROBLEMS
    assert cfg.speed_baseline == "ipopt-ms"
    main = [c for c in cfg.cells if c.sweep is None]
    for problem in NONLINEAR_PROBLEMS:
        cells = [c for c in main if c.problem == problem]
        lqr = "lqr (hover)" if problem == "planar-quadrotor" else "lqr"  # the quadrotor's lqr is linearised at hover
        assert {c.solver for c in cells} == {"ipopt-ms", "osqp-mpc", "osqp-mpc (daqp)", lqr}
        assert {c.noise_scale for c in cells} == {0.0, 1.0}  # a noiseless and a noisy scenario
    assert not any(c.backend == "fbsde" for c in cfg.cells)  # no checkpoint for these problems (see the config)
    assert {c.solver for c in cfg.cells} == RECEDING
    assert all(c.solver_options["horizon"] == 50 for c in cfg.cells)
    assert {c.solver_options.get("qp_solver") for c in cfg.cells if c.solver == "osqp-mpc (daqp)"} == {"daqp"}
    assert any(c.sweep for c in cfg.cells)  # the robustness table and figure


def test_a_nonlinear_config_cell_cut_short_runs_with_finite_metrics():
    """osqp-mpc (SQP, then the real-time iteration) on the cart-pole: one rollout of one phase through run_cell."""
    cfg = load_config("nonlinear")
    cell = next(c for c in cfg.cells if c.problem == "cartpole-stabilization" and c.solver == "osqp-mpc"
                and c.sweep is None and c.noise_scale == 0.0)  # fmt: skip
    row = run_cell(dataclasses.replace(cell, rollouts=1, n_phases=1, latency_phases=1))
    assert row["error"] is None
    assert row["success_rate"] == 1.0 and row["fallback_rate"] == 0.0
    for key in ("cost_mean", "max_state_violation", "max_control_violation", "call_time_median", "call_time_p99"):
        assert math.isfinite(row[key]), key
    assert len(row["call_times"]) == 40 and all(t > 0 for t in row["call_times"])  # one phase: 2 s at 0.05 s
