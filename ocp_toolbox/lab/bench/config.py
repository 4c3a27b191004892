"""The benchmark config parsed into cells: :class:`Cell`, :class:`BenchConfig`, :func:`load_config`.

:func:`load_config` checks every key of the TOML (naming the key and its line on an error)
and expands problems x solvers x scenarios (and the scenarios of the sweeps) x seeds into
the cells to run; :func:`cell_ids` gives each cell its id.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ...contract.registry import available_solvers, problem_factory
from ...errors import ConfigError, UnknownProblemError
from .axes import sweep_scenarios
from .source import DEFAULT, check_keys, config_error, config_text, positive_int

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


_RUN_KEYS = {"seeds", "rollouts", "n_phases", "latency_phases", "speed_baseline", "divergence_bound"}
_SCENARIO_KEYS = {"name", "noise_scale", "n_phases", "rollouts", "problem_options", "start", "problems", "solvers"}
_SWEEP_KEYS = _SCENARIO_KEYS | {"parameter", "values", "grid", "zip"}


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


def _check_problems(text: str, problems: dict[str, Any]) -> None:
    """Check the ``[problems.NAME]`` tables: their keys, a known factory, options as a table."""
    for name, spec in problems.items():
        if not isinstance(spec, dict):
            raise config_error(text, f"problems.{name}", "must be a table with 'factory' and 'options'.")
        check_keys(text, spec, {"factory", "options"}, f"problems.{name}")
        factory = spec.get("factory", name)
        try:
            problem_factory(factory)
        except UnknownProblemError as exc:
            raise config_error(text, f"problems.{name}.factory", f"unknown problem factory {factory!r}: {exc}") from exc
        if not isinstance(spec.get("options", {}), dict):
            raise config_error(text, f"problems.{name}.options", "must be a table of keyword arguments.")


def _solver_entries(text: str, solvers: dict[str, Any]) -> dict[str, tuple[str, dict[str, Any]]]:
    """The ``[solvers]`` table as ``label -> (backend, options)``: the named backends, then the variants.

    A variant of a backend that is not installed here is left out, like the backend.
    """
    check_keys(text, solvers, {"names", "options", "variants"}, "solvers")
    names = solvers.get("names", "all")
    here = available_solvers()
    if names == "all":
        names = here
    elif not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise config_error(text, "solvers.names", f'must be "all" or a list of solver names; got {names!r}.')
    else:
        missing = [n for n in names if n not in here]
        if missing:
            raise config_error(text, "solvers.names", f"solver(s) {missing} not available here; available: {here}.")
    options = solvers.get("options", {})
    if not isinstance(options, dict) or not all(isinstance(v, dict) for v in options.values()):
        raise config_error(text, "solvers.options", "must hold one table of options per solver name.")
    entries = {name: (name, dict(options.get(name, {}))) for name in names}
    for label, spec in solvers.get("variants", {}).items():
        if not isinstance(spec, dict):
            raise config_error(text, f"solvers.variants.{label}", "must be a table with 'solver' and 'options'.")
        check_keys(text, spec, {"solver", "options"}, f"solvers.variants.{label}")
        backend = spec.get("solver")
        if backend not in here:
            continue
        if not isinstance(spec.get("options", {}), dict):
            raise config_error(text, f"solvers.variants.{label}.options", "must be a table of backend options.")
        entries[label] = (backend, dict(spec.get("options", {})))
    return entries


def load_config(source: str | Path | None = None) -> BenchConfig:
    """Parse a TOML benchmark config (see :func:`.config_text`: ``None`` is the registered default).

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
    check_keys(text, raw, {"run", "problems", "solvers", "scenarios", "sweeps"}, "config")
    run = raw.get("run", {})
    check_keys(text, run, _RUN_KEYS, "run")
    seeds = run.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise config_error(text, "run.seeds", f"must be a non-empty list of non-negative integers; got {seeds!r}.")
    default_rollouts = positive_int(text, run.get("rollouts", 8), "run.rollouts")
    default_phases = positive_int(text, run.get("n_phases", 10), "run.n_phases")
    latency = positive_int(text, run.get("latency_phases", 2), "run.latency_phases")
    bound = run.get("divergence_bound", 100.0)
    if not isinstance(bound, (int, float)) or not bound > 0:
        raise config_error(text, "run.divergence_bound", f"must be a positive number; got {bound!r}.")
    baseline = run.get("speed_baseline")

    problems = raw["problems"] if "problems" in raw else _default_problems(source)
    if not isinstance(problems, dict) or not problems:
        raise config_error(text, "problems", "must be a table of [problems.NAME] entries.")
    _check_problems(text, problems)
    entries = _solver_entries(text, raw.get("solvers", {}))

    scenarios: list[tuple[dict[str, Any], str | None, dict[str, Any]]] = []
    for i, sc in enumerate(raw.get("scenarios", [])):
        check_keys(text, sc, _SCENARIO_KEYS, f"scenarios[{i}]")
        scenarios.append((sc, None, {}))
    sweeps = raw.get("sweeps", [])
    if not isinstance(sweeps, list):
        raise config_error(text, "sweeps", "must be an array of tables: [[sweeps]].")
    for i, sw in enumerate(sweeps):
        check_keys(text, sw, _SWEEP_KEYS, f"sweeps[{i}]")
        scenarios += sweep_scenarios(text, i, sw, problems, entries)
    if not scenarios:
        scenarios = [({"name": "noiseless", "noise_scale": 0.0}, None, {})]

    cells: list[Cell] = []
    for sc, sweep, axes in scenarios:
        noise = sc.get("noise_scale", 0.0)
        if not isinstance(noise, (int, float)) or isinstance(noise, bool) or noise < 0 or not math.isfinite(noise):
            raise config_error(text, "noise_scale", f"must be a non-negative number; got {noise!r}.")
        start = sc.get("start", "spread")
        if start not in ("spread", "nominal"):
            raise config_error(text, "start", f"must be 'spread' or 'nominal'; got {start!r}.")
        solver_axes = {k.partition(".")[2]: v for k, v in axes.items() if k.startswith("solver.")}
        for pname in sc.get("problems", list(problems)):
            if pname not in problems:
                raise config_error(text, "problems", f"scenario {sc.get('name')!r} names unknown problem {pname!r}.")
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
                            n_phases=positive_int(text, sc.get("n_phases", default_phases), "n_phases"),
                            rollouts=positive_int(text, sc.get("rollouts", default_rollouts), "rollouts"),
                            start=start,
                            seed=int(seed),
                            latency_phases=latency,
                            divergence_bound=float(bound),
                            sweep=sweep,
                            axes=dict(axes),
                        )
                    )
    return BenchConfig(cells, baseline if baseline in entries else None, text)


def cell_ids(cells: list[Cell]) -> list[str]:
    """One id per cell (:attr:`Cell.cell_id`; a cell listed twice gets ``-2``, ``-3``, ... on its repeats)."""
    ids: list[str] = []
    seen: dict[str, int] = {}
    for cell in cells:
        base = cell.cell_id
        seen[base] = seen.get(base, 0) + 1
        ids.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return ids
