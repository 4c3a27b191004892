"""The Markdown report of a benchmark run (``report.md``) and its figures.

One table per scenario (cost, cost over the best solver's on the rollouts every solver
succeeds on, success and why not, how many starts are recoverable at all and the success over
those, violations, call times, speed against the baseline), the robustness table of the noise
sweeps, one table per other sweep (seeds pooled), and the figures ``robustness.png`` and
``call_times.png``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .axes import SWEEP_AXES
from .scaling import scaling_lines, write_scaling_figure
from .tables import tidy_table


def _fmt(value: Any, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec) if isinstance(value, (int, float)) else str(value)


def _noise_sweep(row: dict[str, Any]) -> bool:
    """A cell of a sweep over the noise scale alone (and seeds): the robustness table and figure show those."""
    axes = set(row.get("axes", {"noise_scale": None}))
    return bool(row.get("sweep")) and "noise_scale" in axes and axes <= {"noise_scale", "seed"}


def report_text(
    rows: list[dict[str, Any]],
    baseline: str | None,
    seconds: float,
    execution: dict[str, Any] | None = None,
    breakdown: dict[str, Any] | None = None,
) -> str:
    """The text of ``report.md``.

    Parameters
    ----------
    rows : list of dict
        The rows of a run (as in ``metrics.json``).
    baseline : str or None
        The solver whose call time the others' speed is measured against (``None``: no speed ratio).
    seconds : float
        The run's wall time.
    execution : dict, optional
        Where the cells ran (:func:`ocp_toolbox.lab.distributed.describe_execution`; default: serially here).
    breakdown : dict, optional
        Where the time went (``meta.time_breakdown`` of ``metrics.json``): the report ends with
        it (:func:`time_breakdown`).

    Returns
    -------
    str
        The Markdown report.
    """
    from ..distributed import describe_execution

    execution = execution or describe_execution()
    where = _where(execution)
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
        RECOVERABLE_TEXT,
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
            *_recoverable_lines(group),
            "| solver | cost | / best | success | recoverable | success (recov.) | not succeeding | max state viol. "
            "| max box viol. | fallback | median [us] | p99 [us] | speed vs baseline |",
            "|" + " --- |" * 13,
        ]
        for r in sorted(group, key=lambda r: (r["solver"], r["seed"])):
            name = r["solver"] + (f" (seed {r['seed']})" if len({g["seed"] for g in group}) > 1 else "")
            if r.get("error"):
                lines.append(f"| {name} | failed: {r['error'][:160]} | | | {_recoverable_cell(r)} | | | | | | | | |")
                continue
            med, p99 = r.get("call_time_median"), r.get("call_time_p99")
            speed = base["call_time_median"] / med if base and med else None
            lines.append(
                f"| {name} | {_fmt(r.get('cost_mean'))} | {_fmt(ratios.get(id(r)), '.3f')} "
                f"| {_fmt(r['success_rate'], '.0%')} | {_recoverable_cell(r)} "
                f"| {_fmt(r.get('success_rate_recoverable'), '.0%')} | {_why_not(r)} "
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
        shares = [_recoverable_share([r for r in sweeps if r["noise_scale"] == v]) for v in levels]
        lines.append("| *recoverable starts* | " + " | ".join(_fmt(v, ".0%") for v in shares) + " |")
        lines += ["", "![robustness](robustness.png)", ""]
    lines += _sweep_sections([r for r in rows if r.get("sweep") and not _noise_sweep(r)])
    lines += scaling_lines(rows)
    if any(not r.get("sweep") and r.get("call_times") for r in rows):  # what write_figures draws it from
        lines += ["![call times](call_times.png)", ""]
    if breakdown is not None:
        lines += time_breakdown(rows, breakdown) + [""]
    return "\n".join(lines)


def _where(execution: dict[str, Any]) -> str:
    """Where the cells ran, completing "48 cells in 90 s, run ..."."""
    pinned = "one task per worker process at a time, threads pinned to one"
    return {
        "serial": "serially in one process",
        "local cluster": f"with their rollouts on a local Dask cluster of {execution.get('workers')} worker "
        f"processes ({pinned})",
        "scheduler": f"with their rollouts on the Dask cluster at {execution.get('scheduler')} ({pinned})",
    }.get(execution.get("mode"), str(execution.get("mode")))


def _seconds_table(rows: list[dict[str, Any]], cells: dict[str, dict[str, Any]], by: str, markdown: bool) -> list[str]:
    """Seconds per ``by`` (``solver`` or ``scenario``): rollouts, latency and both, summed over its cells."""
    groups: dict[str, list[float]] = {}
    for row in rows:
        part = cells.get(row.get("cell_id"), {})
        sums = groups.setdefault(str(row.get(by)), [0, 0.0, 0.0])
        sums[0] += 1
        sums[1] += part.get("rollouts_s") or 0.0
        sums[2] += part.get("latency_s") or 0.0
    order = sorted(groups, key=lambda name: -(groups[name][1] + groups[name][2]))
    total = [sum(groups[g][i] for g in groups) for i in range(3)]
    table = [[by, "cells", "rollouts [s]", "latency [s]", "total [s]"]]
    for name in order + ["all"]:
        n, a, b = groups[name] if name != "all" else total
        table.append([name, str(int(n)), f"{a:.1f}", f"{b:.1f}", f"{a + b:.1f}"])
    if markdown:
        lines = ["| " + " | ".join(table[0]) + " |", "|" + " --- |" * len(table[0])]
        return lines + ["| " + " | ".join(line) + " |" for line in table[1:]]
    widths = [max(len(line[i]) for line in table) for i in range(len(table[0]))]
    return [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths)))
        for line in table
    ]


def time_breakdown(rows: list[dict[str, Any]], breakdown: dict[str, Any], markdown: bool = True) -> list[str]:
    """Where a run's time went: wall seconds of its two parts, and cell seconds per solver and per scenario.

    Parameters
    ----------
    rows : list of dict
        The rows of a run (as in ``metrics.json``, with their ``cell_id``).
    breakdown : dict
        ``meta.time_breakdown`` of the run's ``metrics.json``.
    markdown : bool
        Markdown (the report's section) or plain text with aligned columns (the command's last lines).

    Returns
    -------
    list of str
        The lines.
    """
    parallel, serial = breakdown.get("parallel_s") or 0.0, breakdown.get("serial_s") or 0.0
    workers, processes = breakdown.get("workers"), breakdown.get("processes")
    if processes is None:
        where = "on the Dask cluster's workers"
        used = "the cluster's worker processes and this one"
    elif workers:
        where = f"on a local Dask cluster of {workers} worker processes"
        used = f"{processes} processes ({workers} workers, then this one alone)"
    else:
        where = "serially in this process"
        used = "1 process"
    side_by_side = (
        " (on whichever worker ran them: cells ran side by side, so their sum exceeds that part's wall time)"
        if workers or processes is None
        else ""
    )
    built = (
        f"{breakdown.get('solver_builds', 0)} solvers built, prepared and warmed up in "
        f"{breakdown.get('solver_build_s', 0.0):.1f} s of it"
    )
    start = breakdown.get("cluster_start_s")
    started = f", {start:.1f} s of it starting the cluster" if start is not None else ""
    text = (
        f"{parallel + serial:.1f} s for the cells with {used}: {parallel:.1f} s for the rollouts {where}{started}; "
        f"then {serial:.1f} s for the latency rollouts, serially in this process ({built}). The tables sum each "
        f"cell's seconds: its rollouts{side_by_side} and its latency rollout (here, with the solver's set-up where "
        "the cell built it)."
    )
    checks = breakdown.get("viability_s")
    if checks is not None:  # not in the tables: it is per distinct set of starts, not per cell
        text += f" Which starts are recoverable took {checks:.1f} s more, serially in this process."
    shared = breakdown.get("shared_cells") or 0
    if shared:
        text += (
            f" {shared} cells do the same work as another cell (the same problem, solver, options, noise, starts and "
            "seed, under another scenario's or sweep's name): it ran once, and its numbers are reported under each "
            "(0 s under the later ones)."
        )
    cells = breakdown.get("cells") or {}
    head = ["## Where the time went", "", text, ""] if markdown else ["Where the time went: " + text, ""]
    return (
        head
        + _seconds_table(rows, cells, "solver", markdown)
        + [""]
        + _seconds_table(rows, cells, "scenario", markdown)
    )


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
            "| " + " | ".join(varying) + " | cells | failed | success | recoverable | success (recov.) | cost "
            "| max state viol. | max box viol. | fallback | median [us] | p99 [us] |",
            "|" + " --- |" * (len(varying) + 11),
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
                f" | {_fmt(pooled('success_rate', np.mean), '.0%')} | {_fmt(_recoverable_share(group), '.0%')}"
                f" | {_fmt(pooled('success_rate_recoverable', np.mean), '.0%')} | {_fmt(pooled('cost_mean', np.mean))}"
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


#: What the report's "recoverable" columns mean (its first paragraph).
RECOVERABLE_TEXT = (
    "Recoverable: a start that some control sequence in the box keeps within every judged constraint and the "
    "divergence bound over the whole closed loop, the rollout's noise known in advance (the least worst violation "
    "of an exact open-loop solve over the loop, with its resets, is within the evaluator's tolerance; "
    "ocp_toolbox.harness.viability). No causal controller does better than that clairvoyant plan, so a start that "
    "is not recoverable is one no controller recovers: the problem fails there, not the solver (with noise, a "
    "recoverable start is one that plan keeps; a controller that does not know the noise may still lose it). Where "
    "the problem is linear the solve is a linear programme and both verdicts are certain; otherwise a local NLP "
    "optimum certifies only recoverable starts, and the others count as unknown. 'recoverable': recoverable starts "
    "of the cell's starts (the same for every solver of a scenario); 'success (recov.)': the success rate over those."
)


def success_summary(rows: list[dict[str, Any]]) -> list[str]:
    """Plain-text lines for the terminal: per scenario, each solver's success, recoverable starts and success over them.

    The sweeps' cells are left out (the report has their tables).
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        if not row.get("sweep"):
            groups.setdefault((row["problem"], row["scenario"]), []).append(row)
    if not groups:
        return []
    width = max(len(r["solver"]) for g in groups.values() for r in g)
    lines = ["Success per scenario (recoverable: starts some control in the box keeps within the constraints):"]
    for (problem, scenario), group in groups.items():
        lines.append(f"  {problem}: {scenario}")
        lines += [f"    {text}" for text in _recoverable_lines(group) if text]
        for r in sorted(group, key=lambda r: (r["solver"], r["seed"])):
            seed = f" (seed {r['seed']})" if len({g["seed"] for g in group}) > 1 else ""
            if r.get("error"):
                lines.append(f"    {r['solver'] + seed:<{width}}  failed: {r['error'][:100]}")
                continue
            lines.append(
                f"    {r['solver'] + seed:<{width}}  success {_fmt(r['success_rate'], '.0%'):>4}  recoverable "
                f"{_recoverable_cell(r):>5}  success over recoverable {_fmt(r.get('success_rate_recoverable'), '.0%')}"
            )
    return lines


def _recoverable_cell(row: dict[str, Any]) -> str:
    """``"4/6"`` recoverable starts of a row's starts, with the unknown ones; ``"-"`` where the check did not run."""
    flags = row.get("recoverable")
    if not flags:
        return "-"
    unknown = sum(f is None for f in flags)
    return f"{row.get('recoverable_starts')}/{len(flags)}" + (f" ({unknown} unknown)" if unknown else "")


def _recoverable_share(rows: list[dict[str, Any]]) -> float | None:
    """The share of recoverable starts over the starts of ``rows`` whose check ran."""
    flags = [f for r in rows for f in (r.get("recoverable") or [])]
    return sum(f is True for f in flags) / len(flags) if flags else None


def _starts_named(indices: list[str]) -> str:
    return f"start{'s' if len(indices) > 1 else ''} {', '.join(indices)}"


def _recoverable_lines(group: list[dict[str, Any]]) -> list[str]:
    """A sentence per seed of a scenario: how many of its starts are recoverable, which no controller recovers."""
    lines = []
    by_seed = {r["seed"]: r for r in sorted(group, key=lambda r: r["solver"]) if r.get("recoverable")}
    for seed, r in sorted(by_seed.items()):
        flags = r["recoverable"]
        lost = [str(i) for i, f in enumerate(flags) if f is False]
        unknown = [str(i) for i, f in enumerate(flags) if f is None]
        which = f" (seed {seed})" if len(by_seed) > 1 else ""
        text = f"Recoverable starts{which}: {flags.count(True)} of {len(flags)}"
        if lost:
            text += f"; no controller keeps {_starts_named(lost)} within the constraints"
        if unknown:
            text += f"; unknown for {_starts_named(unknown)}"
        lines += [text + ".", ""]
    errors = sorted({r["recoverable_error"] for r in group if r.get("recoverable_error")})
    lines += [f"Recoverable starts: the check failed ({e[:160]})." for e in errors] + ([""] if errors else [])
    return lines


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


def write_figures(rows: list[dict[str, Any]], folder: Path) -> list[str]:
    """Write a run's figures into ``folder``: ``robustness.png`` (noise sweeps), ``call_times.png``, ``scaling.png``.

    Parameters
    ----------
    rows : list of dict
        A run's rows, those of ``metrics.json``: the figures read their sweep, noise scale,
        success rate and call times.
    folder : Path
        Where the PNG files go.

    Returns
    -------
    list of str
        The names of the figures written (a figure with nothing to show is left out).
    """
    from matplotlib.figure import Figure

    from ...harness.plotting import call_time_distribution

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
    return written + write_scaling_figure(rows, folder)
