"""How a sweep's call times grow: per solver, the median time per call against the states or the horizon.

A sweep whose cells differ in the problem's number of states (a problem keyword such as the
chain's ``masses``) or in the solver's horizon is a scaling study: :func:`scaling_series` pairs
each solver's median call time with that size, :func:`scaling_lines` prints them with the
exponent of a least-squares fit of log time on log size (time ~ size^k), and
:func:`write_scaling_figure` draws them on log-log axes (``scaling.png``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ScalingSeries", "scaling_lines", "scaling_series", "write_scaling_figure"]

#: What a scaling sweep varies, as the row records it, and its name in the report.
_SIZES = (("nx", "states"), ("horizon", "horizon"))


@dataclass
class ScalingSeries:
    """One solver's median call times against one size in one sweep."""

    sweep: str
    solver: str
    against: str  # "states" or "horizon"
    sizes: list[int]
    seconds: list[float]

    @property
    def exponent(self) -> float | None:
        """``k`` of the least-squares fit ``log t = k log size + c`` (``None`` with fewer than two sizes)."""
        if len(set(self.sizes)) < 2:
            return None
        return float(np.polyfit(np.log(self.sizes), np.log(self.seconds), 1)[0])


def scaling_series(rows: list[dict[str, Any]]) -> list[ScalingSeries]:
    """The scaling series of a run's sweeps: those whose cells differ in ``nx`` or in ``horizon`` (seeds pooled).

    A sweep varying both gets a series per size, each over the cells that share the other.
    """
    series: list[ScalingSeries] = []
    by_sweep: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("sweep") and not r.get("error") and r.get("call_time_median"):
            by_sweep.setdefault(r["sweep"], []).append(r)
    for sweep, group in by_sweep.items():
        for key, against in _SIZES:
            sizes_of: dict[str, set[Any]] = {}
            for r in group:
                sizes_of.setdefault(r["solver"], set()).add(r.get(key))
            if all(len(sizes) < 2 for sizes in sizes_of.values()):
                continue  # no solver's cells differ in this size (solvers' own horizons may differ: not a sweep)
            other = "horizon" if key == "nx" else "nx"
            held = min((r.get(other) or 0) for r in group)  # the other size at its smallest value in the sweep
            for solver in sorted({r["solver"] for r in group}):
                points: dict[int, list[float]] = {}
                for r in group:
                    if r["solver"] == solver and (r.get(other) or 0) == held and r.get(key):
                        points.setdefault(int(r[key]), []).append(float(r["call_time_median"]))
                if points:
                    sizes = sorted(points)
                    series.append(
                        ScalingSeries(sweep, solver, against, sizes, [float(np.median(points[s])) for s in sizes])
                    )
    return series


def scaling_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The report's scaling section (Markdown): per series its sizes, median call times and fitted exponent."""
    series = scaling_series(rows)
    if not series:
        return []
    lines = [
        "## Scaling: time per control call against the states and the horizon",
        "",
        "Median call time of each solver at each size (the latency rollout's median, seeds pooled by their median), "
        "and the exponent k of a least-squares fit of log time on log size (time ~ size^k).",
        "",
        "| sweep | solver | against | size: median call [us] | k |",
        "| --- | --- | --- | --- | --- |",
    ]
    for s in series:
        points = ", ".join(f"{n}: {t * 1e6:.0f}" for n, t in zip(s.sizes, s.seconds))
        k = "-" if s.exponent is None else f"{s.exponent:.2f}"
        lines.append(f"| {s.sweep} | {s.solver} | {s.against} | {points} | {k} |")
    return [*lines, "", "![scaling](scaling.png)", ""]


def write_scaling_figure(rows: list[dict[str, Any]], folder: Path) -> list[str]:
    """``scaling.png``: log-log call time against states and against the horizon, one line per solver.

    Returns the names written (none where the run has no scaling sweep).
    """
    series = scaling_series(rows)
    if not series:
        return []
    from matplotlib.figure import Figure

    kinds = [against for _, against in _SIZES if any(s.against == against for s in series)]
    fig = Figure(figsize=(5.5 * len(kinds), 4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(kinds)))
    for ax, against in zip(axes, kinds):
        for s in (s for s in series if s.against == against):
            k = "" if s.exponent is None else f" (~{against[0]}^{s.exponent:.2f})"
            ax.loglog(s.sizes, np.asarray(s.seconds) * 1e3, marker="o", label=f"{s.solver}{k}")
        ax.set_xlabel("states" if against == "states" else "horizon (samples)")
        ax.set_ylabel("median time per control call [ms]")
        ax.set_title(f"Time per call against the {against}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    fig.savefig(folder / "scaling.png", dpi=110)
    return ["scaling.png"]
