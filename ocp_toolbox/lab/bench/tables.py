"""The results of a run as tables: ``metrics.csv``, and the tidy table ``cells.csv`` / ``cells.parquet``.

The tidy table has one record per cell with every value that defines it and every scalar
metric (:func:`tidy_table`); :func:`write_table` writes it as CSV, and as Parquet where pandas
and pyarrow are installed.
"""

from __future__ import annotations

import csv
import io
import json
import traceback
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ...errors import OCPToolboxError
from .config import Cell

#: The call-time metrics of a cell's row (seconds): median, p95, p99, max and mean of its control calls.
TIMING_KEYS = ("call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean")
_CSV_FIELDS = (
    "problem", "scenario", "solver", "seed", "noise_scale", "n_phases", "rollouts", "start", "sweep",
    "problem_options", "solver_options", "success_rate", "recoverable_starts", "success_rate_recoverable",
    "cost_mean", "cost_std", "max_state_violation", "state_violation_count", "state_violation_phase_rate",
    "max_control_violation", "control_violation_count", "fallback_rate", *TIMING_KEYS, "wall_time", "error",
)  # fmt: skip
_TIDY_FIRST = (
    "cell_id", "sweep", "problem", "factory", "solver", "backend", "scenario", "seed", "noise_scale", "n_phases",
    "rollouts", "start", "latency_phases", "divergence_bound",
)  # fmt: skip
_TIDY_METRICS = (
    "nx", "nu", "horizon", "success_rate", "recoverable", "recoverable_starts", "unrecoverable_starts",
    "success_rate_recoverable", "finite_rate", "bounded_rate", "constraints_met_rate", "cost_mean", "cost_std",
    "max_state_violation", "state_violation_count", "state_violation_phase_rate", "max_control_violation",
    "control_violation_count", "fallback_rate", "violation_tolerance", *TIMING_KEYS, "wall_time", "error",
)  # fmt: skip


def cell_row(cell: Cell) -> dict[str, Any]:
    """The values that define ``cell``, as the first entries of its row (its options as sorted JSON)."""
    row: dict[str, Any] = {k: v for k, v in asdict(cell).items() if k not in ("problem_options", "solver_options")}
    row["problem_options"] = json.dumps(cell.problem_options, sort_keys=True)
    row["solver_options"] = json.dumps(cell.solver_options, sort_keys=True)
    return row


def failed_row(cell: Cell, exc: Exception) -> dict[str, Any]:
    """The row of a cell that raised ``exc``: what defines it and the error (its wall time is the caller's).

    Call it in the ``except`` block: an error that is not the toolbox's own gets the last line of
    its traceback too, which says where it came from.
    """
    row = cell_row(cell)
    kind = "" if isinstance(exc, OCPToolboxError) else f" ({traceback.format_exc(limit=3).splitlines()[-1]})"
    row["error"] = f"{type(exc).__name__}: {exc}{kind}"
    return row


def _options(value: Any) -> dict[str, Any]:
    return json.loads(value) if isinstance(value, str) else dict(value or {})


def tidy_table(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of a run as a tidy table: one record per cell, the same columns in every record.

    Columns: what defines the cell (``cell_id``, ``sweep``, ``problem``, ``factory``, ``solver``,
    ``backend``, ``scenario``, ``seed``, ``noise_scale``, ``n_phases``, ``rollouts``, ``start``,
    ``latency_phases``, ``divergence_bound``), ``swept`` (the axes its sweep gave it,
    comma-separated), ``problem.KEYWORD`` for every problem keyword any cell gives and
    ``solver.OPTION`` for every solver option any cell gives (empty where a cell leaves it at
    its default), then the metrics: success; ``recoverable``, one entry per start, ``True`` where
    some control in the box keeps it within its constraints over the loop, ``False`` where none
    does, ``None`` where that is unknown (:mod:`ocp_toolbox.harness.viability`; a JSON list in
    the CSV), their counts ``recoverable_starts`` and ``unrecoverable_starts``, and
    ``success_rate_recoverable``, the success rate over the recoverable starts; the parts of
    success, cost, violations, fallback rate, call times, wall time, error. The other per-rollout
    lists stay in ``metrics.json``.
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


def write_metrics_csv(rows: list[dict[str, Any]], folder: Path) -> list[str]:
    """Write ``metrics.csv``: one line per row of a run, its defining values and its scalar metrics.

    Parameters
    ----------
    rows : list of dict
        The rows of a run (as in ``metrics.json``).
    folder : Path
        The folder to write into.

    Returns
    -------
    list of str
        The names of the files written.
    """
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(_CSV_FIELDS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in _CSV_FIELDS})
    (folder / "metrics.csv").write_text(buf.getvalue())
    return ["metrics.csv"]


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
