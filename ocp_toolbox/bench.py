"""Comparative benchmark: problems x solvers x scenarios x seeds, from a TOML config.

Every cell builds its OCP by problem name, makes the solver by name, simulates the
controller with the shared simulator and scores it with the shared evaluator; the suite
itself knows no backend and no problem by name: configs list them as data. The default
config (``ocp-toolbox bench`` without ``--config``) is the one a problem package registers
as ``default`` in the ``ocp_toolbox.configs`` entry points (``ocp-toolbox bench
--print-config`` shows it). Results are written whole or not at all: everything goes to a
hidden temporary folder beside ``out`` that replaces ``out`` in one rename at the end.

Config keys (all optional; without ``[problems]``, the default config's problems)::

    [run]        seeds, rollouts, n_phases, latency_phases, speed_baseline, divergence_bound
    [problems.NAME]   factory = a registered problem name | "module:function", options = {...}
    [solvers]    names = "all" | [..];  [solvers.options.NAME] = backend options
    [solvers.variants.LABEL]  solver = NAME, options = {...}  (a backend again, other options)
    [[scenarios]]     name, noise_scale, n_phases, rollouts, problem_options = {...},
                      start = "spread" | "nominal", problems = [..], solvers = [..]
    [[sweeps]]        name, parameter = "noise_scale", values = [..], plus scenario keys
"""

from __future__ import annotations

import csv
import gc
import io
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import plugins
from .errors import ConfigError, OCPToolboxError, UnknownProblemError
from .evaluation import evaluate
from .registry import available_solvers, make_problem, make_solver, problem_factory
from .simulation import simulate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["BenchConfig", "Cell", "available_configs", "config_text", "load_config", "run_bench", "atomic_folder"]

DEFAULT = "default"  # the registered config that runs without --config

_RUN_KEYS = {"seeds", "rollouts", "n_phases", "latency_phases", "speed_baseline", "divergence_bound"}
_SCENARIO_KEYS = {"name", "noise_scale", "n_phases", "rollouts", "problem_options", "start", "problems", "solvers"}
_SWEEP_KEYS = _SCENARIO_KEYS | {"parameter", "values"}


def available_configs() -> list[str]:
    """Names of the registered benchmark configs (entry points ``ocp_toolbox.configs``), sorted."""
    return plugins.names(plugins.CONFIGS)


def config_text(source: str | Path | None = None) -> str:
    """The TOML text of a config: ``None`` for the registered default, a registered name, a path, or TOML text.

    Raises
    ------
    ConfigError
        If the file does not exist, or no config is registered under the name.
    """
    if source is None:
        if DEFAULT not in available_configs():
            raise ConfigError(
                f"no default benchmark config is registered (entry point {DEFAULT!r} of {plugins.CONFIGS!r}); "
                "pass one with --config PATH, or install the package that provides it."
            )
        source = DEFAULT
    if isinstance(source, str) and (source in available_configs() or plugins.is_reference(source)):
        return plugins.read_text(plugins.find(plugins.CONFIGS, source, "config", ConfigError))
    if isinstance(source, Path) or (isinstance(source, str) and "\n" not in source and source.endswith(".toml")):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist.")
        return path.read_text()
    return str(source)


@dataclass
class Cell:
    """One benchmark cell: a problem, a solver (with options), a scenario and a seed."""

    problem: str
    factory: str
    problem_options: dict[str, Any]
    solver: str  # the label in reports: the backend's name, or a variant's label
    solver_options: dict[str, Any]
    scenario: str
    noise_scale: float
    n_phases: int
    rollouts: int
    start: str
    seed: int
    latency_phases: int
    divergence_bound: float
    sweep: str | None = None
    backend: str = ""  # the registry name (defaults to ``solver``)

    @property
    def key(self) -> str:
        return f"{self.problem} | {self.scenario} | {self.solver} | seed {self.seed}"


@dataclass
class BenchConfig:
    """A parsed benchmark configuration: the cells to run and the run-wide settings."""

    cells: list[Cell]
    speed_baseline: str | None
    source: str = field(repr=False, default="")


def _line_of(text: str, key: str) -> int | None:
    needle = key.split(".")[-1]
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith(needle) or stripped.startswith(f'"{needle}"') or f"[{needle}" in stripped:
            return number
    return None


def _error(text: str, key: str, message: str) -> ConfigError:
    line = _line_of(text, key)
    where = f" (line {line})" if line else ""
    return ConfigError(f"config key {key!r}{where}: {message}")


def _check_keys(text: str, table: dict[str, Any], allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            import difflib

            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise _error(text, f"{where}.{key}", f"unknown key.{hint} Allowed: {', '.join(sorted(allowed))}.")


def _positive_int(text: str, value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise _error(text, key, f"must be a positive integer; got {value!r}.")
    return value


def _default_problems(source: str | Path | None) -> dict[str, Any]:
    """The problems of a config without ``[problems]``: those of the registered default config."""
    hint = "add a [problems.NAME] table with factory = a registered problem name or 'package.module:function'"
    if source is None or source == DEFAULT:
        raise ConfigError(f"the default config has no [problems.NAME] table; {hint}.")
    try:
        default = tomllib.loads(config_text(None)).get("problems")
    except (ConfigError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(
            f"config has no [problems.NAME] table and the default config gives none ({exc}); {hint}."
        ) from exc
    if not isinstance(default, dict) or not default:
        raise ConfigError(f"config has no [problems.NAME] table and the default config gives none; {hint}.")
    return default


def load_config(source: str | Path | None = None) -> BenchConfig:
    """Parse a TOML benchmark config (see :func:`config_text`: ``None`` is the registered default).

    Raises
    ------
    ConfigError
        On a TOML syntax error or an unknown / ill-typed key, naming the key and its line.
    """
    text = config_text(source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config is not valid TOML: {exc}") from exc
    _check_keys(text, raw, {"run", "problems", "solvers", "scenarios", "sweeps"}, "config")
    run = raw.get("run", {})
    _check_keys(text, run, _RUN_KEYS, "run")
    seeds = run.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise _error(text, "run.seeds", f"must be a non-empty list of non-negative integers; got {seeds!r}.")
    default_rollouts = _positive_int(text, run.get("rollouts", 8), "run.rollouts")
    default_phases = _positive_int(text, run.get("n_phases", 10), "run.n_phases")
    latency = _positive_int(text, run.get("latency_phases", 2), "run.latency_phases")
    bound = run.get("divergence_bound", 100.0)
    if not isinstance(bound, (int, float)) or not bound > 0:
        raise _error(text, "run.divergence_bound", f"must be a positive number; got {bound!r}.")
    baseline = run.get("speed_baseline")

    problems = raw["problems"] if "problems" in raw else _default_problems(source)
    if not isinstance(problems, dict) or not problems:
        raise _error(text, "problems", "must be a table of [problems.NAME] entries.")
    for name, spec in problems.items():
        if not isinstance(spec, dict):
            raise _error(text, f"problems.{name}", "must be a table with 'factory' and 'options'.")
        _check_keys(text, spec, {"factory", "options"}, f"problems.{name}")
        factory = spec.get("factory", name)
        try:
            problem_factory(factory)
        except UnknownProblemError as exc:
            raise _error(text, f"problems.{name}.factory", f"unknown problem factory {factory!r}: {exc}") from exc
        if not isinstance(spec.get("options", {}), dict):
            raise _error(text, f"problems.{name}.options", "must be a table of keyword arguments.")

    solvers = raw.get("solvers", {})
    _check_keys(text, solvers, {"names", "options", "variants"}, "solvers")
    names = solvers.get("names", "all")
    here = available_solvers()
    if names == "all":
        names = here
    elif not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _error(text, "solvers.names", f'must be "all" or a list of solver names; got {names!r}.')
    else:
        missing = [n for n in names if n not in here]
        if missing:
            raise _error(text, "solvers.names", f"solver(s) {missing} not available here; available: {here}.")
    options = solvers.get("options", {})
    if not isinstance(options, dict) or not all(isinstance(v, dict) for v in options.values()):
        raise _error(text, "solvers.options", "must hold one table of options per solver name.")
    entries = {name: (name, dict(options.get(name, {}))) for name in names}
    for label, spec in solvers.get("variants", {}).items():
        if not isinstance(spec, dict):
            raise _error(text, f"solvers.variants.{label}", "must be a table with 'solver' and 'options'.")
        _check_keys(text, spec, {"solver", "options"}, f"solvers.variants.{label}")
        backend = spec.get("solver")
        if backend not in here:
            continue  # a variant of a backend that is not installed here is left out, like the backend
        if not isinstance(spec.get("options", {}), dict):
            raise _error(text, f"solvers.variants.{label}.options", "must be a table of backend options.")
        entries[label] = (backend, dict(spec.get("options", {})))

    scenarios: list[tuple[dict[str, Any], str | None]] = []
    for i, sc in enumerate(raw.get("scenarios", [])):
        _check_keys(text, sc, _SCENARIO_KEYS, f"scenarios[{i}]")
        scenarios.append((sc, None))
    for i, sw in enumerate(raw.get("sweeps", [])):
        _check_keys(text, sw, _SWEEP_KEYS, f"sweeps[{i}]")
        parameter, values = sw.get("parameter"), sw.get("values")
        if parameter != "noise_scale":
            raise _error(text, f"sweeps[{i}].parameter", f"only 'noise_scale' can be swept; got {parameter!r}.")
        if not isinstance(values, list) or not values:
            raise _error(text, f"sweeps[{i}].values", "must be a non-empty list of numbers.")
        base = {k: v for k, v in sw.items() if k not in ("parameter", "values", "name")}
        for value in values:
            scenarios.append(
                (
                    {**base, "name": f"{sw.get('name', 'sweep')} {parameter}={value:g}", parameter: value},
                    sw.get("name", "sweep"),
                )
            )
    if not scenarios:
        scenarios = [({"name": "noiseless", "noise_scale": 0.0}, None)]

    cells: list[Cell] = []
    for sc, sweep in scenarios:
        noise = sc.get("noise_scale", 0.0)
        if not isinstance(noise, (int, float)) or isinstance(noise, bool) or noise < 0 or not math.isfinite(noise):
            raise _error(text, "noise_scale", f"must be a non-negative number; got {noise!r}.")
        start = sc.get("start", "spread")
        if start not in ("spread", "nominal"):
            raise _error(text, "start", f"must be 'spread' or 'nominal'; got {start!r}.")
        for pname in sc.get("problems", list(problems)):
            if pname not in problems:
                raise _error(text, "problems", f"scenario {sc.get('name')!r} names unknown problem {pname!r}.")
            spec = problems[pname]
            for sname in sc.get("solvers", list(entries)):
                if sname not in entries:
                    continue
                backend, solver_options = entries[sname]
                for seed in seeds:
                    cells.append(
                        Cell(
                            problem=pname,
                            factory=spec.get("factory", pname),
                            problem_options={**spec.get("options", {}), **sc.get("problem_options", {})},
                            solver=sname,
                            backend=backend,
                            solver_options=dict(solver_options),
                            scenario=str(sc.get("name", f"noise {noise:g}")),
                            noise_scale=float(noise),
                            n_phases=_positive_int(text, sc.get("n_phases", default_phases), "n_phases"),
                            rollouts=_positive_int(text, sc.get("rollouts", default_rollouts), "rollouts"),
                            start=start,
                            seed=int(seed),
                            latency_phases=latency,
                            divergence_bound=float(bound),
                            sweep=sweep,
                        )
                    )
    return BenchConfig(cells, baseline if baseline in entries else None, text)


# ---------------------------------------------------------------------------------------- cells
_TIMING_KEYS = ("call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean")


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run one cell; never raises: a failure is returned as a row with its error."""
    row: dict[str, Any] = {k: v for k, v in asdict(cell).items() if k not in ("problem_options", "solver_options")}
    row["problem_options"] = json.dumps(cell.problem_options, sort_keys=True)
    row["solver_options"] = json.dumps(cell.solver_options, sort_keys=True)
    t0 = time.perf_counter()
    try:
        ocp = make_problem(cell.factory, **cell.problem_options)
        solver = make_solver(cell.backend or cell.solver, ocp, **cell.solver_options)
        if cell.start == "nominal":
            x0 = np.tile(ocp.initial_state, (cell.rollouts, 1))
        else:
            x0 = ocp.sample_initial_states(cell.rollouts, cell.seed)
        ctrl = solver.controller()
        traj = simulate(
            ocp, ctrl, x0, cell.n_phases, cell.noise_scale, cell.seed, divergence_bound=cell.divergence_bound
        )
        metrics = evaluate(ocp, traj)
        # Latency: one rollout alone from the nominal start, so each call computes one control (batched
        # calls would amortise), on the solver the main run has set up; the collector is frozen so that
        # its full passes (tens of ms with torch loaded) do not land in whichever backend is timed.
        gc.collect()
        gc.freeze()
        try:
            lat = simulate(
                ocp,
                solver.controller(),
                ocp.initial_state,
                min(cell.n_phases, cell.latency_phases),
                cell.noise_scale,
                cell.seed,
                divergence_bound=cell.divergence_bound,
            )
        finally:
            gc.unfreeze()
        times = lat.call_time[lat.call_time > 0]
        for key, q in zip(_TIMING_KEYS[:3], (50, 95, 99)):
            metrics[key] = float(np.percentile(times, q)) if times.size else None
        metrics["call_time_max"] = float(times.max()) if times.size else None
        metrics["call_time_mean"] = float(times.mean()) if times.size else None
        metrics["call_times"] = times.tolist()
        row.update({k: v for k, v in metrics.items() if k not in ("cost", "state_names")})
        row["rollout_cost"] = metrics["cost"]
        row["error"] = None
    except Exception as exc:  # a failed cell is reported, the run goes on
        kind = "" if isinstance(exc, OCPToolboxError) else f" ({traceback.format_exc(limit=3).splitlines()[-1]})"
        row["error"] = f"{type(exc).__name__}: {exc}{kind}"
    row["wall_time"] = time.perf_counter() - t0
    return row


def _run_cells(cells: list[Cell], jobs: int, progress: bool | str | None) -> list[dict[str, Any]]:
    from .progress import progress_bar  # progress: True always a bar, False none, None/"auto" only on a terminal

    bar = progress_bar(total=len(cells), desc="bench", unit="cell", progress=progress)
    rows: list[dict[str, Any] | None] = [None] * len(cells)
    try:
        if jobs <= 1:
            for i, cell in enumerate(cells):
                bar.set_postfix_str(cell.key[:60])
                rows[i] = run_cell(cell)
                bar.update()
        else:
            import multiprocessing

            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = {pool.submit(run_cell, cell): i for i, cell in enumerate(cells)}
                from concurrent.futures import as_completed

                for fut in as_completed(futures):
                    rows[futures[fut]] = fut.result()
                    bar.update()
    finally:
        bar.close()
    return [r for r in rows if r is not None]


# ---------------------------------------------------------------------------------------- outputs
_CSV_FIELDS = (
    "problem", "scenario", "solver", "seed", "noise_scale", "n_phases", "rollouts", "start", "sweep",
    "problem_options", "solver_options", "success_rate", "cost_mean", "cost_std", "max_state_violation",
    "state_violation_count", "state_violation_phase_rate", "max_control_violation", "control_violation_count",
    "fallback_rate", *_TIMING_KEYS, "wall_time", "error",
)  # fmt: skip


def _fmt(value: Any, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec) if isinstance(value, (int, float)) else str(value)


def _report(rows: list[dict[str, Any]], baseline: str | None, seconds: float) -> str:
    lines = [
        "# Benchmark report",
        "",
        f"{len(rows)} cells in {seconds:.1f} s. A rollout succeeds when it stays finite, within the divergence "
        "bound, and within every constraint (path constraints on the states, and the control box on what the "
        "controller requested) to the evaluator's tolerance; 'not succeeding' says which part failed first. "
        "Cost: mean closed-loop cost over the solver's successful rollouts. '/ best': mean cost over the best "
        "solver's, both on the rollouts that succeed for every solver with any success (same starts and noise). "
        "Time per control call: one rollout alone from the nominal "
        f"start, so every call computes one control (median and p99). "
        f"Speed ratio: {baseline or 'no baseline'} time / solver time.",
        "",
    ]
    scenarios: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        if row.get("sweep"):
            continue
        scenarios.setdefault((row["problem"], row["scenario"]), []).append(row)
    for (problem, scenario), group in scenarios.items():
        ratios = cost_ratios(group)
        base = next((r for r in group if r["solver"] == baseline and r.get("call_time_median")), None)
        first = group[0]
        lines += [
            f"## {problem}: {scenario}",
            "",
            f"noise scale {first['noise_scale']:g}, {first['rollouts']} rollouts x {first['n_phases']} phases, "
            f"problem options {first['problem_options']}",
            "",
            "| solver | cost | / best | success | not succeeding | max state viol. | max box viol. | fallback "
            "| median [us] | p99 [us] | speed vs baseline |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in sorted(group, key=lambda r: (r["solver"], r["seed"])):
            name = r["solver"] + (f" (seed {r['seed']})" if len({g["seed"] for g in group}) > 1 else "")
            if r.get("error"):
                lines.append(f"| {name} | failed: {r['error'][:160]} | | | | | | | | | |")
                continue
            med, p99 = r.get("call_time_median"), r.get("call_time_p99")
            speed = base["call_time_median"] / med if base and med else None
            lines.append(
                f"| {name} | {_fmt(r.get('cost_mean'))} | {_fmt(ratios.get(id(r)), '.3f')} "
                f"| {_fmt(r['success_rate'], '.0%')} | {_why_not(r)} "
                f"| {_fmt(r['max_state_violation'], '.3g')} | {_fmt(r['max_control_violation'], '.3g')} "
                f"| {_fmt(r['fallback_rate'], '.1%')} | {_fmt(med and med * 1e6, '.1f')} "
                f"| {_fmt(p99 and p99 * 1e6, '.1f')} | {_fmt(speed, '.1f')} |"
            )
        lines.append("")
    sweeps = [r for r in rows if r.get("sweep")]
    if sweeps:
        lines += ["## Robustness: success rate against simulated noise scale", ""]
        levels = sorted({r["noise_scale"] for r in sweeps})
        lines += ["| solver | " + " | ".join(f"{v:g}" for v in levels) + " |", "| --- |" + " --- |" * len(levels)]
        for solver in sorted({r["solver"] for r in sweeps}):
            cells = []
            for v in levels:
                rs = [r for r in sweeps if r["solver"] == solver and r["noise_scale"] == v]
                ok = [r["success_rate"] for r in rs if not r.get("error")]
                cells.append(_fmt(float(np.mean(ok)), ".0%") if ok else "failed")
            lines.append(f"| {solver} | " + " | ".join(cells) + " |")
        lines += ["", "![robustness](robustness.png)", ""]
    lines += ["![call times](call_times.png)", ""]
    return "\n".join(lines)


def cost_ratios(group: list[dict[str, Any]]) -> dict[int, float]:
    """Cost of each row over the best row's, on the rollouts that succeed for every row compared.

    Rows of one scenario share their start states and noise per seed, so their rollouts pair
    up. Per seed, the rows with at least one successful rollout are compared on the rollouts
    that succeed for all of them (a rollout that breaks a constraint or diverges does not
    count, so a controller blind to a constraint is not "best" by being cheaper); the best is
    the least mean cost there. Keys are ``id(row)``; rows without a ratio are left out.
    """
    ratios: dict[int, float] = {}
    for seed in sorted({r["seed"] for r in group}):
        rows = [r for r in group if r["seed"] == seed and not r.get("error") and any(r.get("rollout_success", []))]
        if not rows:
            continue
        common = np.logical_and.reduce([np.array(r["rollout_success"], dtype=bool) for r in rows])
        if not common.any():
            continue
        means = [float(np.mean(np.array(r["rollout_cost"], dtype=float)[common])) for r in rows]
        best = min(means)
        for r, m in zip(rows, means):
            ratios[id(r)] = m / best if best > 0 else float("nan")
    return ratios


def _why_not(row: dict[str, Any]) -> str:
    """How many rollouts did not succeed, by the first part they failed (see :mod:`ocp_toolbox.evaluation`)."""
    finite, bounded, met = (row.get(k, []) for k in ("rollout_finite", "rollout_bounded", "rollout_constraints_met"))
    counts = {
        "non-finite": sum(not f for f in finite),
        "diverged": sum(f and not b for f, b in zip(finite, bounded)),
        "constraint": sum(f and b and not m for f, b, m in zip(finite, bounded, met)),
    }
    parts = [f"{n} {what}" for what, n in counts.items() if n]
    return ", ".join(parts) or "-"


def _name_failed(fig: Any, rows: list[dict[str, Any]]) -> None:
    """Name on the figure the solvers whose cells among ``rows`` failed (never leave them out silently)."""
    failed = sorted({r["solver"] for r in rows if r.get("error")})
    if failed:
        fig.text(0.01, 0.01, "failed cells (see report.md): " + ", ".join(failed), fontsize=8, color="tab:red")


def _figures(rows: list[dict[str, Any]], folder: Path) -> list[str]:
    from matplotlib.figure import Figure

    from .plotting import call_time_distribution

    written = []
    sweeps = [r for r in rows if r.get("sweep") and not r.get("error")]
    if sweeps:
        fig = Figure(figsize=(6, 4), layout="constrained")
        ax = fig.subplots()
        for solver in sorted({r["solver"] for r in sweeps}):
            levels = sorted({r["noise_scale"] for r in sweeps if r["solver"] == solver})
            rate = [
                np.mean([r["success_rate"] for r in sweeps if r["solver"] == solver and r["noise_scale"] == v])
                for v in levels
            ]
            ax.plot(levels, rate, marker="o", label=solver)
        ax.set_xlabel("simulated noise scale")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title("Robustness: success rate against noise")
        ax.legend(loc="best")
        _name_failed(fig, [r for r in rows if r.get("sweep")])
        fig.savefig(folder / "robustness.png", dpi=110)
        written.append("robustness.png")
    timed = [r for r in rows if not r.get("sweep") and r.get("call_times")]
    if timed:
        first_scenario = timed[0]["scenario"]
        times = {r["solver"]: np.array(r["call_times"]) for r in timed if r["scenario"] == first_scenario}
        fig = call_time_distribution(times, budget=None, title=f"Time per control call ({first_scenario})")
        _name_failed(fig, [r for r in rows if r["scenario"] == first_scenario])
        fig.savefig(folder / "call_times.png", dpi=110)
        written.append("call_times.png")
    return written


def _write_outputs(rows: list[dict[str, Any]], config: BenchConfig, seconds: float, folder: Path) -> None:
    meta = {
        "seconds": seconds,
        "speed_baseline": config.speed_baseline,
        "python": sys.version.split()[0],
        "config": config.source,
    }
    (folder / "metrics.json").write_text(json.dumps({"meta": meta, "cells": rows}, indent=1, default=float))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(_CSV_FIELDS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in _CSV_FIELDS})
    (folder / "metrics.csv").write_text(buf.getvalue())
    _figures(rows, folder)
    (folder / "report.md").write_text(_report(rows, config.speed_baseline, seconds))


def atomic_folder(out: Path, fill: Callable[[Path], None]) -> None:
    """Create ``out`` whole or not at all: ``fill`` writes into a hidden temporary folder that then replaces ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp's 0700 would otherwise stick to the published folder
        fill(tmp)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, old / "previous")
        os.rename(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def run_bench(
    config: str | Path | BenchConfig | None = None,
    out: str | Path = "bench-out",
    jobs: int = 1,
    progress: bool | str | None = None,
) -> list[dict[str, Any]]:
    """Run a benchmark and write ``metrics.json``, ``metrics.csv``, ``report.md`` and figures to ``out``.

    Parameters
    ----------
    config : path, registered name, TOML text, BenchConfig or None
        ``None`` runs the registered default config (see :func:`config_text`).
    out : path
        Output folder; replaced whole at the end (an interrupted run leaves the old one).
    jobs : int
        Worker processes; the metrics are those of a serial run (timings aside).
    progress : bool, "auto" or None
        A bar over cells: ``None``/``"auto"`` only on a terminal, ``True`` always, ``False`` never.

    Returns
    -------
    list of dict
        One row per cell (as in ``metrics.json``).
    """
    cfg = config if isinstance(config, BenchConfig) else load_config(config)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer; got {jobs!r}.")
    t0 = time.perf_counter()
    rows = _run_cells(cfg.cells, jobs, progress)
    seconds = time.perf_counter() - t0
    atomic_folder(Path(out), lambda folder: _write_outputs(rows, cfg, seconds, folder))
    return rows


def failed_cells(rows: Iterable[dict[str, Any]]) -> list[str]:
    """Keys of the cells that failed, with their errors."""
    return [f"{r['problem']} | {r['scenario']} | {r['solver']}: {r['error']}" for r in rows if r.get("error")]
