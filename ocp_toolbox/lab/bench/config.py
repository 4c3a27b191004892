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
    [[sweeps]]        name, plus scenario keys (fixed values), and axes (lists of values):
                      parameter = AXIS, values = [..]       one axis
                      grid = { AXIS = [..], ... }           the Cartesian product of the axes
                      zip = { AXIS = [..], ... }            lists of one length, taken together (a table, or
                                                            several [[sweeps.zip]] tables), crossed with the grid
                      AXIS: noise_scale, rollouts, n_phases, start, seed, problem.KEYWORD (of the problem
                      factory), solver.OPTION (of every solver of the sweep)

Every cell records every value that defines it (its problem and solver options whole, its
scenario settings, its seed, and ``axes``: the values the sweep gave it), and the results
come out as one tidy table too, one row per cell with every axis value and every metric
(``cells.csv``, and ``cells.parquet`` where pandas and pyarrow are installed). Cells run
serially in this process, or on Dask (``workers=`` a local cluster, ``scheduler=`` a running
one; see :mod:`ocp_toolbox.lab.distributed`) with the same metrics, timings aside.
"""

from __future__ import annotations

import csv
import difflib
import gc
import hashlib
import inspect
import io
import itertools
import json
import math
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..contract import plugins
from ..contract.registry import available_solvers, make_problem, make_solver, problem_factory, solver_class
from ..errors import ConfigError, OCPToolboxError, UnknownProblemError
from ..harness.evaluation import evaluate
from ..harness.simulation import simulate
from .files import atomic_folder

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "BenchConfig",
    "Cell",
    "SWEEP_AXES",
    "available_configs",
    "config_text",
    "load_config",
    "run_bench",
    "tidy_table",
]

DEFAULT = "default"  # the registered config that runs without --config

_RUN_KEYS = {"seeds", "rollouts", "n_phases", "latency_phases", "speed_baseline", "divergence_bound"}
_SCENARIO_KEYS = {"name", "noise_scale", "n_phases", "rollouts", "problem_options", "start", "problems", "solvers"}
_SWEEP_KEYS = _SCENARIO_KEYS | {"parameter", "values", "grid", "zip"}
#: The axes a sweep can vary besides ``problem.KEYWORD`` and ``solver.OPTION``.
SWEEP_AXES = ("noise_scale", "rollouts", "n_phases", "start", "seed")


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
    axes: dict[str, Any] = field(default_factory=dict)  # the values a sweep gave this cell, by axis

    @property
    def key(self) -> str:
        return f"{self.problem} | {self.scenario} | {self.solver} | seed {self.seed}"

    @property
    def cell_id(self) -> str:
        """A short id from every value that defines the cell (the same cell has the same id in every run)."""
        text = json.dumps(asdict(self), sort_keys=True, default=repr)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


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


def _line_with(text: str, needle: str) -> int | None:
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    return None


def _axis_error(text: str, key: str, axis: str, message: str) -> ConfigError:
    """A config error about an axis, with the line where it is written (quoted, dotted or plain)."""
    line = next(
        (n for n in (_line_with(text, f'"{axis}"'), _line_with(text, f"{axis} ="), _line_with(text, f"'{axis}'")) if n),
        _line_of(text, key),
    )
    where = f" (line {line})" if line else ""
    return ConfigError(f"config key {key!r}{where}: {message}")


def _flatten_axes(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"problem": {"cop_limit": [..]}}`` (TOML's dotted keys) as ``{"problem.cop_limit": [..]}``."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten_axes(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def _factory_keywords(factory: str) -> set[str] | None:
    """The keywords a problem factory takes (``None``: any, it has ``**kwargs``)."""
    try:
        parameters = inspect.signature(problem_factory(factory)).parameters.values()
    except (TypeError, ValueError):  # pragma: no cover - a callable without a signature
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return None
    return {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _solver_keywords(backend: str) -> tuple[frozenset[str], dict[str, str]]:
    """The options a backend takes, and those it refuses (why), from its declarations (:meth:`Solver.keywords`)."""
    return solver_class(backend).keywords()


def _check_axis(
    text: str, key: str, axis: str, pnames: list[str], problems: dict[str, Any], backends: dict[str, str]
) -> None:
    """Refuse an axis no cell of the sweep could take, saying which names there are."""
    kind, _, name = axis.partition(".")
    if axis in SWEEP_AXES:
        return
    if kind == "problem" and name:
        for pname in pnames:
            keywords = _factory_keywords(problems[pname].get("factory", pname))
            if keywords is not None and name not in keywords:
                close = difflib.get_close_matches(name, sorted(keywords), n=1)
                hint = f" Did you mean 'problem.{close[0]}'?" if close else ""
                raise _axis_error(
                    text, key, axis,
                    f"problem {pname!r} (factory {problems[pname].get('factory', pname)!r}) has no keyword {name!r}."
                    f"{hint} Its keywords: {', '.join(sorted(keywords))}; restrict the sweep with problems = [..] "
                    "to the problems that take it.",
                )  # fmt: skip
        return
    if kind == "solver" and name:
        for label, backend in backends.items():
            accepted, refused = _solver_keywords(backend)
            if name in accepted:
                continue
            if name in refused:
                why = f"{backend} refuses it: {refused[name]}"
            else:
                close = difflib.get_close_matches(name, sorted(accepted), n=1)
                why = f"{backend} has no option {name!r}." + (f" Did you mean 'solver.{close[0]}'?" if close else "")
            raise _axis_error(
                text, key, axis,
                f"solver {label!r}: {why} Restrict the sweep with solvers = [..] to the solvers that take it.",
            )  # fmt: skip
        return
    known = list(SWEEP_AXES)
    for pname in pnames:
        keywords = _factory_keywords(problems[pname].get("factory", pname))
        known += [f"problem.{k}" for k in sorted(keywords or ())]
    for backend in backends.values():
        known += [f"solver.{k}" for k in sorted(_solver_keywords(backend)[0])]
    close = difflib.get_close_matches(axis, known, n=1) or [k for k in known if k.endswith(f".{axis}")][:1]
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise _axis_error(
        text, key, axis,
        f"unknown axis {axis!r}.{hint} An axis is one of {', '.join(SWEEP_AXES)}, 'problem.KEYWORD' (a keyword of "
        "the problem factory) or 'solver.OPTION' (an option of the sweep's solvers).",
    )  # fmt: skip


def _check_axis_values(text: str, key: str, axis: str, values: Any) -> list[Any]:
    """The values of one axis: a non-empty list, each fit for the axis."""
    if not isinstance(values, list) or not values:
        raise _axis_error(text, key, axis, f"must be a non-empty list of values; got {values!r}.")
    for value in values:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if axis == "noise_scale" and not (number and math.isfinite(value) and value >= 0):
            raise _axis_error(text, key, axis, f"noise scales must be non-negative numbers; got {value!r}.")
        if axis in ("rollouts", "n_phases") and not (isinstance(value, int) and not isinstance(value, bool)
                                                     and value >= 1):  # fmt: skip
            raise _axis_error(text, key, axis, f"{axis} must be positive integers; got {value!r}.")
        if axis == "seed" and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise _axis_error(text, key, axis, f"seeds must be non-negative integers; got {value!r}.")
        if axis == "start" and value not in ("spread", "nominal"):
            raise _axis_error(text, key, axis, f"start must be 'spread' or 'nominal'; got {value!r}.")
    return values


def _axis_text(axis: str, value: Any) -> str:
    shown = format(value, "g") if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)
    return f"{axis}={shown}"


def _sweep_scenarios(
    text: str, i: int, sw: dict[str, Any], problems: dict[str, Any], entries: dict[str, tuple[str, dict[str, Any]]]
) -> list[tuple[dict[str, Any], str | None, dict[str, Any]]]:
    """The scenarios of one ``[[sweeps]]`` table: one per point of its grid x zipped lists, with its axis values."""
    where = f"sweeps[{i}]"
    name = sw.get("name", "sweep")
    # Each group is a list of points (dicts axis -> value); the sweep is their Cartesian product.
    groups: list[list[dict[str, Any]]] = []
    seen: dict[str, str] = {}

    def claim(axis: str, key: str) -> None:
        if axis in seen:
            raise _axis_error(text, key, axis, f"axis {axis!r} is given twice (also as {seen[axis]!r}); give it once.")
        seen[axis] = key

    if "parameter" in sw or "values" in sw:
        parameter, values = sw.get("parameter"), sw.get("values")
        if not isinstance(parameter, str):
            raise _error(text, f"{where}.parameter", f"must name the axis that 'values' sweeps; got {parameter!r}.")
        claim(parameter, f"{where}.parameter")
        groups.append([{parameter: v} for v in _check_axis_values(text, f"{where}.values", parameter, values)])
    grid = sw.get("grid", {})
    if not isinstance(grid, dict):
        raise _error(text, f"{where}.grid", "must be a table of axis = [values].")
    for axis, values in _flatten_axes(grid).items():
        key = f"{where}.grid.{axis}"
        claim(axis, key)
        groups.append([{axis: v} for v in _check_axis_values(text, key, axis, values)])
    zips = sw.get("zip", [])
    zips = [zips] if isinstance(zips, dict) else zips
    if not isinstance(zips, list) or not all(isinstance(z, dict) for z in zips):
        raise _error(text, f"{where}.zip", "must be a table of axis = [values] (or an array of such tables).")
    for table in zips:
        flat = _flatten_axes(table)
        if not flat:
            continue
        lengths = {}
        for axis, values in flat.items():
            key = f"{where}.zip.{axis}"
            claim(axis, key)
            lengths[axis] = len(_check_axis_values(text, key, axis, values))
        if len(set(lengths.values())) > 1:
            axis = next(iter(flat))
            raise _axis_error(
                text, f"{where}.zip", axis,
                "zipped lists must have one length (their values are taken together, point by point); got "
                + ", ".join(f"{a}: {n}" for a, n in lengths.items())
                + ". Make them equally long, or put an axis in grid = {..} to cross it with the others.",
            )  # fmt: skip
        groups.append([dict(zip(flat, point)) for point in zip(*flat.values())])
    if not groups:
        raise _error(
            text, where, "a sweep needs axes: parameter = AXIS with values = [..], grid = {AXIS = [..]}, "
            "or zip = {AXIS = [..], ...}.",
        )  # fmt: skip

    pnames = sw.get("problems", list(problems))
    if not isinstance(pnames, list) or any(p not in problems for p in pnames):
        raise _error(text, f"{where}.problems", f"must list problems of [problems.NAME]: {', '.join(problems)}.")
    backends = {s: entries[s][0] for s in sw.get("solvers", list(entries)) if s in entries}
    for axis, key in seen.items():
        _check_axis(text, key, axis, pnames, problems, backends)
        if axis in sw:
            raise _axis_error(text, key, axis, f"{axis!r} is both a fixed key of the sweep and an axis; give it once.")
        if axis.startswith("problem.") and axis.partition(".")[2] in sw.get("problem_options", {}):
            raise _axis_error(
                text, key, axis, f"{axis!r} is both in the sweep's problem_options and an axis; give it once."
            )

    base = {k: v for k, v in sw.items() if k not in ("parameter", "values", "grid", "zip", "name")}
    out = []
    for combo in itertools.product(*groups):
        axes: dict[str, Any] = {}
        for point in combo:
            axes.update(point)
        label = ", ".join(_axis_text(a, v) for a, v in axes.items() if a != "seed")
        sc = {**base, "name": f"{name} {label}" if label else str(name)}
        sc.update({a: v for a, v in axes.items() if a in SWEEP_AXES and a != "seed"})
        problem_axes = {a.partition(".")[2]: v for a, v in axes.items() if a.startswith("problem.")}
        if problem_axes:
            sc["problem_options"] = {**sw.get("problem_options", {}), **problem_axes}
        out.append((sc, str(name), axes))
    return out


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

    scenarios: list[tuple[dict[str, Any], str | None, dict[str, Any]]] = []
    for i, sc in enumerate(raw.get("scenarios", [])):
        _check_keys(text, sc, _SCENARIO_KEYS, f"scenarios[{i}]")
        scenarios.append((sc, None, {}))
    sweeps = raw.get("sweeps", [])
    if not isinstance(sweeps, list):
        raise _error(text, "sweeps", "must be an array of tables: [[sweeps]].")
    for i, sw in enumerate(sweeps):
        _check_keys(text, sw, _SWEEP_KEYS, f"sweeps[{i}]")
        scenarios += _sweep_scenarios(text, i, sw, problems, entries)
    if not scenarios:
        scenarios = [({"name": "noiseless", "noise_scale": 0.0}, None, {})]

    cells: list[Cell] = []
    for sc, sweep, axes in scenarios:
        noise = sc.get("noise_scale", 0.0)
        if not isinstance(noise, (int, float)) or isinstance(noise, bool) or noise < 0 or not math.isfinite(noise):
            raise _error(text, "noise_scale", f"must be a non-negative number; got {noise!r}.")
        start = sc.get("start", "spread")
        if start not in ("spread", "nominal"):
            raise _error(text, "start", f"must be 'spread' or 'nominal'; got {start!r}.")
        solver_axes = {k.partition(".")[2]: v for k, v in axes.items() if k.startswith("solver.")}
        for pname in sc.get("problems", list(problems)):
            if pname not in problems:
                raise _error(text, "problems", f"scenario {sc.get('name')!r} names unknown problem {pname!r}.")
            spec = problems[pname]
            for sname in sc.get("solvers", list(entries)):
                if sname not in entries:
                    continue
                backend, solver_options = entries[sname]
                for seed in [axes["seed"]] if "seed" in axes else seeds:
                    cells.append(
                        Cell(
                            problem=pname,
                            factory=spec.get("factory", pname),
                            problem_options={**spec.get("options", {}), **sc.get("problem_options", {})},
                            solver=sname,
                            backend=backend,
                            solver_options={**solver_options, **solver_axes},
                            scenario=str(sc.get("name", f"noise {noise:g}")),
                            noise_scale=float(noise),
                            n_phases=_positive_int(text, sc.get("n_phases", default_phases), "n_phases"),
                            rollouts=_positive_int(text, sc.get("rollouts", default_rollouts), "rollouts"),
                            start=start,
                            seed=int(seed),
                            latency_phases=latency,
                            divergence_bound=float(bound),
                            sweep=sweep,
                            axes=dict(axes),
                        )
                    )
    return BenchConfig(cells, baseline if baseline in entries else None, text)


# ---------------------------------------------------------------------------------------- cells
_TIMING_KEYS = ("call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean")


def _cell_row(cell: Cell) -> dict[str, Any]:
    """The values that define a cell, as the first entries of its row (options as sorted JSON)."""
    row: dict[str, Any] = {k: v for k, v in asdict(cell).items() if k not in ("problem_options", "solver_options")}
    row["problem_options"] = json.dumps(cell.problem_options, sort_keys=True)
    row["solver_options"] = json.dumps(cell.solver_options, sort_keys=True)
    return row


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run one cell; never raises: a failure is returned as a row with its error."""
    row = _cell_row(cell)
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


def cell_ids(cells: list[Cell]) -> list[str]:
    """One id per cell (:attr:`Cell.cell_id`; a cell listed twice gets ``-2``, ``-3``, ... on its repeats)."""
    ids: list[str] = []
    seen: dict[str, int] = {}
    for cell in cells:
        base = cell.cell_id
        seen[base] = seen.get(base, 0) + 1
        ids.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return ids


def _run_cells(
    cells: list[Cell], progress: bool | str | None, workers: int | None = None, scheduler: str | None = None
) -> list[dict[str, Any]]:
    """The rows of ``cells``, in order, each once: serially, or on Dask (:func:`.distributed.run_tasks`)."""
    from .distributed import run_tasks

    items = dict(zip(cell_ids(cells), cells))

    def lost(key: str, exc: BaseException) -> dict[str, Any]:  # the task itself failed (its workers kept dying)
        row = _cell_row(items[key])
        row["error"] = f"{type(exc).__name__}: {exc} (the cell's task failed on the cluster)"
        row["wall_time"] = None
        return row

    results = run_tasks(
        run_cell, items, workers=workers, scheduler=scheduler, progress=progress, desc="bench", unit="cell",
        on_error=lost, label=lambda key, cell: cell.key,
    )  # fmt: skip
    return [{"cell_id": key, **row} for key, row in results.items()]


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


def _noise_sweep(row: dict[str, Any]) -> bool:
    """A cell of a sweep over the noise scale alone (and seeds): the robustness table and figure show those."""
    axes = set(row.get("axes", {"noise_scale": None}))
    return bool(row.get("sweep")) and "noise_scale" in axes and axes <= {"noise_scale", "seed"}


def _report(
    rows: list[dict[str, Any]], baseline: str | None, seconds: float, execution: dict[str, Any] | None = None
) -> str:
    from .distributed import describe_execution

    execution = execution or describe_execution()
    where = {
        "serial": "serially in one process",
        "local cluster": f"on a local Dask cluster of {execution.get('workers')} worker processes",
        "scheduler": f"on the Dask cluster at {execution.get('scheduler')}",
    }.get(execution.get("mode"), str(execution.get("mode")))
    lines = [
        "# Benchmark report",
        "",
        f"{len(rows)} cells in {seconds:.1f} s, run {where}. A rollout succeeds when it stays finite, within the "
        "divergence bound, and within every constraint (path constraints on the states, and the control box on what "
        "the controller requested) to the evaluator's tolerance; 'not succeeding' says which part failed first. "
        "Cost: mean closed-loop cost over the solver's successful rollouts. '/ best': mean cost over the best "
        "solver's, both on the rollouts that succeed for every solver with any success (same starts and noise). "
        "Time per control call: one rollout alone from the nominal "
        f"start, so every call computes one control (median and p99), {execution['timing']}. "
        f"Speed ratio: {baseline or 'no baseline'} time / solver time. Every cell, with every axis value and "
        "metric, is a row of cells.csv (and of cells.parquet where pandas and pyarrow are installed).",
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
    sweeps = [r for r in rows if _noise_sweep(r)]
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
    lines += _sweep_sections([r for r in rows if r.get("sweep") and not _noise_sweep(r)])
    lines += ["![call times](call_times.png)", ""]
    return "\n".join(lines)


_REPORT_ROWS = 300  # table lines per sweep in report.md; cells.csv has them all


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return _fmt(value, "g")
    return "-" if value is None else str(value)


def _sweep_sections(rows: list[dict[str, Any]]) -> list[str]:
    """One table per sweep, its columns the axes that vary in it, one line per point (seeds pooled)."""
    lines: list[str] = []
    by_sweep: dict[str, list[dict[str, Any]]] = {}
    for record in tidy_table(rows):
        by_sweep.setdefault(record["sweep"], []).append(record)
    for name, records in by_sweep.items():
        candidates = ["problem", "solver", *[a for a in SWEEP_AXES if a != "seed"]]
        candidates += [c for c in records[0] if c.startswith(("problem.", "solver."))]
        varying = [c for c in candidates if len({json.dumps(r.get(c), default=repr) for r in records}) > 1]
        fixed = [c for c in candidates if c not in varying and records[0].get(c) is not None]
        seeds = sorted({r["seed"] for r in records})
        lines += [
            f"## Sweep {name}: {' x '.join(varying) or 'one point'}",
            "",
            f"{len(records)} cells; seeds {', '.join(map(str, seeds))} pooled on each line (mean success, mean "
            "cost, worst violations, median of the median call times, worst p99). Fixed: "
            + ", ".join(f"{c} {_shown(records[0][c])}" for c in fixed)
            + ".",
            "",
            "| " + " | ".join(varying) + " | cells | failed | success | cost | max state viol. | max box viol. "
            "| fallback | median [us] | p99 [us] |",
            "|" + " --- |" * (len(varying) + 9),
        ]
        points: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        for r in records:
            points.setdefault(tuple(json.dumps(r.get(c), default=repr) for c in varying), []).append(r)
        for n, group in enumerate(points.values()):
            if n == _REPORT_ROWS:
                lines.append(f"| ... {len(points) - n} more lines: see cells.csv |")
                break
            ok = [r for r in group if not r.get("error")]

            def pooled(key: str, fn: Callable[[list[float]], float], rs: list[dict[str, Any]] = ok) -> float | None:
                values = [r[key] for r in rs if r.get(key) is not None]
                return float(fn(values)) if values else None

            med, p99 = pooled("call_time_median", np.median), pooled("call_time_p99", max)
            errors = sorted({r["error"][:80] for r in group if r.get("error")})
            lines.append(
                "| " + " | ".join(_shown(group[0].get(c)) for c in varying)
                + f" | {len(group)} | {len(group) - len(ok)}{': ' + '; '.join(errors) if errors else ''}"
                f" | {_fmt(pooled('success_rate', np.mean), '.0%')} | {_fmt(pooled('cost_mean', np.mean))}"
                f" | {_fmt(pooled('max_state_violation', max), '.3g')}"
                f" | {_fmt(pooled('max_control_violation', max), '.3g')}"
                f" | {_fmt(pooled('fallback_rate', np.mean), '.1%')} | {_fmt(med and med * 1e6, '.1f')}"
                f" | {_fmt(p99 and p99 * 1e6, '.1f')} |"
            )  # fmt: skip
        lines.append("")
    return lines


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
    """How many rollouts did not succeed, by the first part they failed (see :mod:`ocp_toolbox.harness.evaluation`)."""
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

    from ..harness.plotting import call_time_distribution

    written = []
    sweeps = [r for r in rows if _noise_sweep(r) and not r.get("error")]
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
        _name_failed(fig, [r for r in rows if _noise_sweep(r)])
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


_TIDY_FIRST = (
    "cell_id", "sweep", "problem", "factory", "solver", "backend", "scenario", "seed", "noise_scale", "n_phases",
    "rollouts", "start", "latency_phases", "divergence_bound",
)  # fmt: skip
_TIDY_METRICS = (
    "success_rate", "finite_rate", "bounded_rate", "constraints_met_rate", "cost_mean", "cost_std",
    "max_state_violation", "state_violation_count", "state_violation_phase_rate", "max_control_violation",
    "control_violation_count", "fallback_rate", "violation_tolerance", *_TIMING_KEYS, "wall_time", "error",
)  # fmt: skip


def _options(value: Any) -> dict[str, Any]:
    return json.loads(value) if isinstance(value, str) else dict(value or {})


def tidy_table(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of a run as a tidy table: one record per cell, the same columns in every record.

    Columns: what defines the cell (``cell_id``, ``sweep``, ``problem``, ``factory``, ``solver``,
    ``backend``, ``scenario``, ``seed``, ``noise_scale``, ``n_phases``, ``rollouts``, ``start``,
    ``latency_phases``, ``divergence_bound``), ``swept`` (the axes its sweep gave it,
    comma-separated), ``problem.KEYWORD`` for every problem keyword any cell gives and
    ``solver.OPTION`` for every solver option any cell gives (empty where a cell leaves it at
    its default), then the scalar metrics (success and its parts, cost, violations, fallback
    rate, call times, wall time, error). Per-rollout lists stay in ``metrics.json``.
    """
    rows = list(rows)
    problem = [_options(r.get("problem_options")) for r in rows]
    solver = [_options(r.get("solver_options")) for r in rows]
    problem_keys = sorted({k for o in problem for k in o})
    solver_keys = sorted({k for o in solver for k in o})
    records = []
    for row, p, s in zip(rows, problem, solver):
        record = {c: row.get(c) for c in _TIDY_FIRST}
        record["swept"] = ",".join(row.get("axes") or {})
        record.update({f"problem.{k}": p.get(k) for k in problem_keys})
        record.update({f"solver.{k}": s.get(k) for k in solver_keys})
        record.update({c: row.get(c) for c in _TIDY_METRICS})
        records.append(record)
    return records


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (list, dict, tuple)):
        return json.dumps(value)
    return value


def _columns_for_parquet(records: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """One type per column (Parquet's rule): numbers as numbers, anything mixed as text (JSON)."""
    columns: dict[str, list[Any]] = {}
    for name in records[0] if records else ():
        values = [r.get(name) for r in records]
        present = [v for v in values if v is not None]
        if all(isinstance(v, bool) for v in present) or all(isinstance(v, str) for v in present):
            columns[name] = values
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            ints = all(isinstance(v, int) for v in present)
            columns[name] = [v if ints or v is None else float(v) for v in values]
        else:
            columns[name] = [v if v is None or isinstance(v, str) else json.dumps(v, default=repr) for v in values]
    return columns


def write_table(records: list[dict[str, Any]], folder: Path) -> list[str]:
    """Write the tidy table as ``cells.csv`` and, where pandas and pyarrow are installed, ``cells.parquet``."""
    names = list(records[0]) if records else list(_TIDY_FIRST) + ["swept", *_TIDY_METRICS]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow({k: _csv_value(v) for k, v in record.items()})
    (folder / "cells.csv").write_text(buf.getvalue())
    written = ["cells.csv"]
    try:
        import pandas as pd
        import pyarrow  # noqa: F401
    except ImportError:  # the distributed extra is not installed: the CSV alone
        return written
    columns = _columns_for_parquet(records) or {name: [] for name in names}
    frame = pd.DataFrame(columns)
    for name, values in columns.items():
        if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values if v is not None):
            frame[name] = frame[name].astype("Int64")  # integers with gaps stay integers
    frame.to_parquet(folder / "cells.parquet", index=False)
    written.append("cells.parquet")
    return written


def _write_outputs(
    rows: list[dict[str, Any]],
    config: BenchConfig,
    seconds: float,
    folder: Path,
    execution: dict[str, Any] | None = None,
) -> None:
    from .distributed import describe_execution

    execution = execution or describe_execution()
    meta = {
        "seconds": seconds,
        "speed_baseline": config.speed_baseline,
        "python": sys.version.split()[0],
        "execution": execution,
        "config": config.source,
    }
    (folder / "metrics.json").write_text(json.dumps({"meta": meta, "cells": rows}, indent=1, default=float))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(_CSV_FIELDS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in _CSV_FIELDS})
    (folder / "metrics.csv").write_text(buf.getvalue())
    write_table(tidy_table(rows), folder)
    _figures(rows, folder)
    (folder / "report.md").write_text(_report(rows, config.speed_baseline, seconds, execution))


def run_bench(
    config: str | Path | BenchConfig | None = None,
    out: str | Path = "bench-out",
    jobs: int = 1,
    progress: bool | str | None = None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """Run a benchmark and write ``metrics.json``, ``metrics.csv``, ``cells.csv``/``.parquet``, ``report.md``, figures.

    Parameters
    ----------
    config : path, registered name, TOML text, BenchConfig or None
        ``None`` runs the registered default config (see :func:`config_text`).
    out : path
        Output folder; replaced whole at the end (an interrupted run leaves the old one).
    jobs : int
        Old name of ``workers``: more than 1 runs on a local Dask cluster of that many processes.
    progress : bool, "auto" or None
        A bar over cells: ``None``/``"auto"`` only on a terminal, ``True`` always, ``False`` never.
    workers : int, optional
        Run the cells on a local Dask cluster of this many worker processes (dashboard address printed).
    scheduler : str, optional
        Run the cells on the running Dask cluster of this scheduler (``tcp://host:port``).

    Without ``workers`` and ``scheduler`` the cells run serially in this process. Every way
    gives the same metrics (timings aside); the report and ``metrics.json`` (``meta.execution``)
    say where the cells ran and how the call times were measured.

    Returns
    -------
    list of dict
        One row per cell (as in ``metrics.json``), in the config's order.

    Raises
    ------
    ConfigError
        For a malformed config, or ``jobs`` that is not a positive integer.
    DistributedError
        For ``workers`` with ``scheduler``, a bad value of either, a missing ``distributed``
        extra or a scheduler that cannot be reached.
    """
    from .distributed import check_execution, describe_execution

    cfg = config if isinstance(config, BenchConfig) else load_config(config)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer; got {jobs!r}.")
    if jobs > 1:
        if workers is not None and workers != jobs:
            raise ConfigError(
                f"jobs is the old name of workers; give one of them (got jobs={jobs}, workers={workers})."
            )
        workers = jobs
    check_execution(workers, scheduler)
    t0 = time.perf_counter()
    rows = _run_cells(cfg.cells, progress, workers, scheduler)
    seconds = time.perf_counter() - t0
    execution = describe_execution(workers, scheduler)
    atomic_folder(Path(out), lambda folder: _write_outputs(rows, cfg, seconds, folder, execution))
    return rows


def failed_cells(rows: Iterable[dict[str, Any]]) -> list[str]:
    """Keys of the cells that failed, with their errors."""
    return [f"{r['problem']} | {r['scenario']} | {r['solver']}: {r['error']}" for r in rows if r.get("error")]
