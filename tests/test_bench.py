"""The benchmark suite: config parsing, cells, outputs written whole, serial = parallel."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import math
import re
import sys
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
BENCH_CONFIGS = Path(__file__).resolve().parent / "configs"  # the bench configs these tests run, as TOML files

SMALL = (BENCH_CONFIGS / "small.toml").read_text()  # 2 problems, 2 variants of lqr, a scenario and a sweep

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
RECEDING = {"ipopt-ms", "osqp-mpc", "osqp-mpc (osqp)", "lqr", "lqr (hover)"}  # every solver of the config: H = 50


def test_nonlinear_config_is_registered_with_its_problems_and_solvers():
    """``nonlinear``: a registered package data file; each problem against ipopt-ms, osqp-mpc (DAQP, OSQP) and lqr."""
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
        assert {c.solver for c in cells} == {"ipopt-ms", "osqp-mpc", "osqp-mpc (osqp)", lqr}
        assert {c.noise_scale for c in cells} == {0.0, 1.0}  # a noiseless and a noisy scenario
    assert not any(c.backend == "fbsde" for c in cfg.cells)  # no checkpoint for these problems (see the config)
    assert {c.solver for c in cfg.cells} == RECEDING
    assert all(c.solver_options["horizon"] == 50 for c in cfg.cells)
    assert {c.solver_options.get("qp_solver") for c in cfg.cells if c.solver == "osqp-mpc (osqp)"} == {"osqp"}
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


# ------------------------------------------------------------------------------------------- rollouts / latency split
TINY = (BENCH_CONFIGS / "tiny.toml").read_text()  # lipm under lqr and osqp-mpc, noiseless and noisy


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _bench(tmp_path, name, *extra):
    from ocp_toolbox.lab.cli import main

    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / name
    assert main(["bench", "--config", str(config), "--out", str(out), "--quiet", *extra]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_rollouts_then_latency_give_the_whole_cells_metrics():
    """run_rollouts leaves the call times None; the bench's latency rollouts fill them; the rest is run_cell's."""
    from ocp_toolbox.lab.bench import run_rollouts
    from ocp_toolbox.lab.bench.runner import _run_cells

    cells = load_config(TINY).cells
    part = run_rollouts(cells[0])
    assert part["error"] is None and all(part[k] is None for k in TIMING - {"wall_time"})
    rows, breakdown = _run_cells(cells, progress=False)
    whole = [run_cell(c) for c in cells]
    assert _strip([{k: v for k, v in r.items() if k != "cell_id"} for r in rows]) == _strip(whole)
    assert [list(r) for r in rows] == [["cell_id", *w] for w in whole]  # the same keys in the same places
    n = ot.make_problem("lipm").N
    assert all(len(r["call_times"]) == n and r["call_time_median"] > 0 for r in rows)  # latency_phases = 1
    assert breakdown["processes"] == 1 and breakdown["solver_builds"] == 2  # one solver per backend, reused
    assert set(breakdown["cells"]) == {r["cell_id"] for r in rows}


def test_the_default_uses_every_core_and_gives_the_serial_metrics(tmp_path, monkeypatch, capsys):
    pytest.importorskip("distributed", reason="the default's local cluster needs the distributed extra")
    from ocp_toolbox.lab import distributed as dist

    monkeypatch.setattr(dist, "cores", lambda: 2)  # two workers even on a one-core machine
    _, serial = _bench(tmp_path, "serial", "--serial")
    out, default = _bench(tmp_path, "default")
    assert _strip(default["cells"]) == _strip(serial["cells"])
    execution = default["meta"]["execution"]
    assert execution["mode"] == "local cluster" and execution["workers"] == 2 and execution["workers_auto"]
    breakdown = default["meta"]["time_breakdown"]
    assert breakdown["processes"] == 3
    assert breakdown["solver_builds"] == 2  # the latency rollouts' solvers, here, one per backend
    assert serial["meta"]["execution"]["mode"] == "serial"
    report = (out / "report.md").read_text()
    assert "local Dask cluster of 2 worker processes" in report and "measured serially in this process" in report
    printed = capsys.readouterr()
    assert "dask: local cluster of 2 worker process(es)" in printed.err


def test_the_report_and_the_command_end_with_where_the_time_went(tmp_path, capsys):
    out, data = _bench(tmp_path, "out", "--serial")
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1].startswith(f"wrote {out}/")
    text = "\n".join(printed)
    assert "Where the time went:" in text and "1 process:" in text
    assert re.search(r"^lqr\s+2\s+[\d.]+\s+[\d.]+\s+[\d.]+$", text, re.M)  # a line per solver
    assert re.search(r"^noisy\s+2\s+", text, re.M) and re.search(r"^all\s+4\s+", text, re.M)  # and per scenario
    report = (out / "report.md").read_text()
    section = report[report.index("## Where the time went") :]
    assert "| solver | cells | rollouts [s] | latency [s] | total [s] |" in section
    assert "| scenario | cells | rollouts [s] | latency [s] | total [s] |" in section
    assert "for the latency rollouts, serially in this process" in section
    breakdown = data["meta"]["time_breakdown"]
    assert {"parallel_s", "serial_s", "processes", "cells"} <= set(breakdown)
    total = sum(c["rollouts_s"] + c["latency_s"] for c in breakdown["cells"].values())
    assert total == pytest.approx(sum(r["wall_time"] for r in data["cells"]))


def test_without_the_distributed_extra_the_default_runs_serially_and_says_what_to_install(
    tmp_path, monkeypatch, capsys
):
    from ocp_toolbox.lab import distributed as dist

    monkeypatch.setattr(dist, "cores", lambda: 4)
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if the extra were not installed
    _, data = _bench(tmp_path, "out")
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "every core" in line]
    assert lines == [
        'ocp-toolbox bench: running the cells serially in this process; pip install -e ".[distributed]" makes the '
        "bench use every core (4 here)"
    ]
    assert data["meta"]["execution"]["mode"] == "serial" and all(r["error"] is None for r in data["cells"])


def test_one_core_runs_serially_without_a_word(tmp_path, monkeypatch, capsys):
    from ocp_toolbox.lab import distributed as dist

    monkeypatch.setattr(dist, "cores", lambda: 1)
    _, data = _bench(tmp_path, "out")
    assert data["meta"]["execution"]["mode"] == "serial" and "every core" not in capsys.readouterr().err


def test_schedule_order_follows_the_last_run_and_changes_no_result(tmp_path):
    """A rerun starts the cells that took longest last time first; the metrics are those of the first run."""
    from ocp_toolbox.lab.bench import runner

    first, a = _bench(tmp_path, "out", "--serial")
    order = [r["cell_id"] for r in a["cells"]]
    data = json.loads((first / "metrics.json").read_text())
    for i, key in enumerate(order):  # pretend the last cell took longest, the first shortest
        data["meta"]["time_breakdown"]["cells"][key]["rollouts_s"] = float(i)
    (first / "metrics.json").write_text(json.dumps(data))
    started = []
    real = runner.run_rollouts

    def spy(cell):
        started.append(cell.cell_id)
        return real(cell)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "run_rollouts", spy)
        _, b = _bench(tmp_path, "out", "--serial")
    assert started == order[::-1]
    assert [r["cell_id"] for r in b["cells"]] == order  # rows in the config's order
    assert _strip(b["cells"]) == _strip(a["cells"])


def test_serial_with_workers_is_refused(tmp_path, capsys):
    from ocp_toolbox.lab.cli import main

    assert main(["bench", "--serial", "--workers", "2", "--out", str(tmp_path / "x")]) == 2
    assert "not both" in capsys.readouterr().err


def test_a_latency_rollout_that_raises_fails_its_cell_and_the_run_goes_on(monkeypatch):
    from ocp_toolbox.lab.bench import latency, runner

    real = latency.latency_solver

    def broken(cell):
        if cell.solver == "osqp-mpc":
            raise ot.SolverOptionError("no latency today (simulated by the test)")
        return real(cell)

    monkeypatch.setattr(latency, "latency_solver", broken)
    rows, _ = runner._run_cells(load_config(TINY).cells, progress=False)
    bad = [r for r in rows if r["solver"] == "osqp-mpc"]
    assert len(bad) == 2 and all(r["error"].startswith("SolverOptionError: no latency today") for r in bad)
    assert all("cost_mean" not in r and r["wall_time"] > 0 for r in bad)  # a failed cell's row, as before
    assert all(r["error"] is None and r["call_times"] for r in rows if r["solver"] == "lqr")


def test_a_sweep_point_that_is_also_a_scenario_runs_once_and_is_reported_under_both():
    """Cells that differ only by their scenario's or sweep's name share one run: the same numbers under each name."""
    from ocp_toolbox.lab.bench.runner import _run_cells

    text = TINY + '\n[[sweeps]]\nname = "robustness"\nparameter = "noise_scale"\nvalues = [0.0, 0.05]\n'
    cells = load_config(text).cells
    rows, breakdown = _run_cells(cells, progress=False)
    by = {(r["scenario"], r["solver"]): r for r in rows}
    assert breakdown["shared_cells"] == 2  # the sweep's 0.0 for each solver; 0.05 is new work
    names = ("cell_id", "scenario", "sweep", "axes", *TIMING)
    for solver in ("lqr", "osqp-mpc"):
        ref, twin = by[("noiseless", solver)], by[("robustness noise_scale=0", solver)]
        assert twin["sweep"] == "robustness" and twin["axes"] == {"noise_scale": 0.0}
        assert {k: v for k, v in twin.items() if k not in names} == {k: v for k, v in ref.items() if k not in names}
        assert breakdown["cells"][twin["cell_id"]]["same_work_as"] == ref["cell_id"]
    # The shared numbers are those the cell gets run on its own.
    alone = run_cell(next(c for c in cells if c.scenario == "robustness noise_scale=0" and c.solver == "osqp-mpc"))
    twin = by[("robustness noise_scale=0", "osqp-mpc")]
    assert {k: v for k, v in alone.items() if k not in TIMING} == {
        k: v for k, v in twin.items() if k not in TIMING and k != "cell_id"
    }


# TINY on the wall (its rows take ipopt-ms's full judgement path), one phase, with a backend of each kind.
HAS_CVXPY = importlib.util.find_spec("cvxpy") is not None
BACKENDS = ["cvxpy-mpc", "ipopt-ms", "lqr", "osqp-mpc"] if HAS_CVXPY else ["ipopt-ms", "lqr", "osqp-mpc"]
WALL = (
    TINY.replace("n_phases = 2", "n_phases = 1")
    .replace('[problems.lipm]\nfactory = "lipm"', '[problems.wall]\nfactory = "point-mass-wall"')
    .replace('names = ["lqr", "osqp-mpc"]', f"names = {json.dumps(BACKENDS)}")
    .replace("[solvers.options.osqp-mpc]", "[solvers.options.cvxpy-mpc]\nhorizon = 20\n\n[solvers.options.osqp-mpc]")
)


def test_every_cell_builds_its_own_solver_and_gets_a_new_solvers_numbers(monkeypatch):
    """Cells of one solver key run one after another, each on a solver of its own: the numbers of each alone."""
    from ocp_toolbox.lab.bench import runner

    cells = load_config(WALL).cells
    alone = [runner.run_rollouts(cell) for cell in reversed(cells)][::-1]  # another order: nothing carried over
    built = []
    real = runner.make_solver
    monkeypatch.setattr(runner, "make_solver", lambda *a, **k: built.append(a[0]) or real(*a, **k))
    together = [runner.run_rollouts(cell) for cell in cells]
    assert all(r["error"] is None for r in together)
    assert _strip(together) == _strip(alone)
    assert sorted(built) == sorted(cell.solver for cell in cells)  # one build per cell


def test_the_latency_warm_up_runs_the_whole_latency_rollout_for_every_solver(monkeypatch):
    """Every latency solver is prepared, then runs the cell's whole latency rollout once untimed."""
    from ocp_toolbox.lab.bench import latency

    warm_ups = {}
    monkeypatch.setattr(latency, "latency_metrics", lambda ocp, solver, cell: warm_ups.update({cell.solver: cell}))
    for cell in load_config(WALL).cells:
        latency.latency_solver(dataclasses.replace(cell, n_phases=3, latency_phases=3))
    assert {name: cell.latency_phases for name, cell in warm_ups.items()} == dict.fromkeys(BACKENDS, 3)
