"""Sweep axes: the scenarios of a ``[[sweeps]]`` table, its axes checked against what the cells take.

An axis is one of :data:`SWEEP_AXES`, ``problem.KEYWORD`` (a keyword of the problem
factory) or ``solver.OPTION`` (an option of every solver of the sweep); ``parameter`` /
``values`` give one axis, ``grid`` the Cartesian product of several, ``zip`` lists of one
length taken together. :func:`sweep_scenarios` turns one table into its scenarios.
"""

from __future__ import annotations

import difflib
import inspect
import itertools
import math
from typing import Any

from ...contract.registry import problem_factory, solver_class
from .source import axis_error, config_error

#: The axes a sweep can vary besides ``problem.KEYWORD`` and ``solver.OPTION``.
SWEEP_AXES = ("noise_scale", "rollouts", "n_phases", "start", "seed")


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
                raise axis_error(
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
            raise axis_error(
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
    raise axis_error(
        text, key, axis,
        f"unknown axis {axis!r}.{hint} An axis is one of {', '.join(SWEEP_AXES)}, 'problem.KEYWORD' (a keyword of "
        "the problem factory) or 'solver.OPTION' (an option of the sweep's solvers).",
    )  # fmt: skip


def _check_axis_values(text: str, key: str, axis: str, values: Any) -> list[Any]:
    """The values of one axis: a non-empty list, each fit for the axis."""
    if not isinstance(values, list) or not values:
        raise axis_error(text, key, axis, f"must be a non-empty list of values; got {values!r}.")
    for value in values:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if axis == "noise_scale" and not (number and math.isfinite(value) and value >= 0):
            raise axis_error(text, key, axis, f"noise scales must be non-negative numbers; got {value!r}.")
        if axis in ("rollouts", "n_phases") and not (isinstance(value, int) and not isinstance(value, bool)
                                                     and value >= 1):  # fmt: skip
            raise axis_error(text, key, axis, f"{axis} must be positive integers; got {value!r}.")
        if axis == "seed" and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise axis_error(text, key, axis, f"seeds must be non-negative integers; got {value!r}.")
        if axis == "start" and value not in ("spread", "nominal"):
            raise axis_error(text, key, axis, f"start must be 'spread' or 'nominal'; got {value!r}.")
    return values


def _axis_text(axis: str, value: Any) -> str:
    shown = format(value, "g") if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)
    return f"{axis}={shown}"


def sweep_scenarios(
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
            raise axis_error(text, key, axis, f"axis {axis!r} is given twice (also as {seen[axis]!r}); give it once.")
        seen[axis] = key

    if "parameter" in sw or "values" in sw:
        parameter, values = sw.get("parameter"), sw.get("values")
        if not isinstance(parameter, str):
            raise config_error(
                text, f"{where}.parameter", f"must name the axis that 'values' sweeps; got {parameter!r}."
            )
        claim(parameter, f"{where}.parameter")
        groups.append([{parameter: v} for v in _check_axis_values(text, f"{where}.values", parameter, values)])
    grid = sw.get("grid", {})
    if not isinstance(grid, dict):
        raise config_error(text, f"{where}.grid", "must be a table of axis = [values].")
    for axis, values in _flatten_axes(grid).items():
        key = f"{where}.grid.{axis}"
        claim(axis, key)
        groups.append([{axis: v} for v in _check_axis_values(text, key, axis, values)])
    zips = sw.get("zip", [])
    zips = [zips] if isinstance(zips, dict) else zips
    if not isinstance(zips, list) or not all(isinstance(z, dict) for z in zips):
        raise config_error(text, f"{where}.zip", "must be a table of axis = [values] (or an array of such tables).")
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
            raise axis_error(
                text, f"{where}.zip", axis,
                "zipped lists must have one length (their values are taken together, point by point); got "
                + ", ".join(f"{a}: {n}" for a, n in lengths.items())
                + ". Make them equally long, or put an axis in grid = {..} to cross it with the others.",
            )  # fmt: skip
        groups.append([dict(zip(flat, point)) for point in zip(*flat.values())])
    if not groups:
        raise config_error(
            text, where, "a sweep needs axes: parameter = AXIS with values = [..], grid = {AXIS = [..]}, "
            "or zip = {AXIS = [..], ...}.",
        )  # fmt: skip

    pnames = sw.get("problems", list(problems))
    if not isinstance(pnames, list) or any(p not in problems for p in pnames):
        raise config_error(text, f"{where}.problems", f"must list problems of [problems.NAME]: {', '.join(problems)}.")
    backends = {s: entries[s][0] for s in sw.get("solvers", list(entries)) if s in entries}
    for axis, key in seen.items():
        _check_axis(text, key, axis, pnames, problems, backends)
        if axis in sw:
            raise axis_error(text, key, axis, f"{axis!r} is both a fixed key of the sweep and an axis; give it once.")
        if axis.startswith("problem.") and axis.partition(".")[2] in sw.get("problem_options", {}):
            raise axis_error(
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
