"""Running the cells: one cell (:func:`run_cell`), all of a config serially or on Dask (:func:`run_bench`).

Cells go through :func:`ocp_toolbox.lab.distributed.run_tasks` (workers import
:func:`run_cell` by its module path); :func:`run_bench` then writes every output into a
temporary folder that replaces ``out`` in one rename.
"""

from __future__ import annotations

import gc
import json
import sys
import time
import traceback
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ...contract.registry import make_problem, make_solver
from ...errors import ConfigError, OCPToolboxError
from ...harness.evaluation import evaluate
from ...harness.simulation import simulate
from ..files import atomic_folder
from .config import BenchConfig, Cell, cell_ids, load_config
from .report import report_text, write_figures
from .tables import TIMING_KEYS, tidy_table, write_metrics_csv, write_table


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
        for key, q in zip(TIMING_KEYS[:3], (50, 95, 99)):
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


def _run_cells(
    cells: list[Cell], progress: bool | str | None, workers: int | None = None, scheduler: str | None = None
) -> list[dict[str, Any]]:
    """The rows of ``cells``, in order, each once: serially, or on Dask (:func:`.distributed.run_tasks`)."""
    from ..distributed import run_tasks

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


def _write_outputs(
    rows: list[dict[str, Any]],
    config: BenchConfig,
    seconds: float,
    folder: Path,
    execution: dict[str, Any] | None = None,
) -> None:
    from ..distributed import describe_execution

    execution = execution or describe_execution()
    meta = {
        "seconds": seconds,
        "speed_baseline": config.speed_baseline,
        "python": sys.version.split()[0],
        "execution": execution,
        "config": config.source,
    }
    (folder / "metrics.json").write_text(json.dumps({"meta": meta, "cells": rows}, indent=1, default=float))
    write_metrics_csv(rows, folder)
    write_table(tidy_table(rows), folder)
    write_figures(rows, folder)
    (folder / "report.md").write_text(report_text(rows, config.speed_baseline, seconds, execution))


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
        ``None`` runs the registered default config (see :func:`.config_text`).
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
    from ..distributed import check_execution, describe_execution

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
