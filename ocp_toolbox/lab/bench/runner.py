"""Running the cells: one cell (:func:`run_cell`), all of a config (:func:`run_bench`).

A cell's work has two parts. Its rollouts (the batched closed loops of ``rollouts`` starts
over ``n_phases`` phases, and their evaluation: all its metrics but the call times) are
untimed: :func:`run_rollouts` runs them, cells in parallel where a run has worker processes
(:func:`ocp_toolbox.lab.distributed.run_tasks`; workers import :func:`run_rollouts` by its
module path). Its latency rollout (one start, ``latency_phases`` phases, every call timed)
gives the call-time metrics; :func:`run_bench` runs those after every cell's rollouts have
finished, serially in this process, one cell at a time, with threads pinned to one and the
garbage collector frozen, so that the times are those of one single-threaded core with
nothing else running. :func:`run_bench` then writes every output into a temporary folder
that replaces ``out`` in one rename.
"""

from __future__ import annotations

import gc
import json
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from ...contract.registry import make_problem, make_solver
from ...errors import ConfigError, DistributedError, OCPToolboxError
from ...harness.evaluation import evaluate
from ...harness.simulation import simulate
from ...progress import progress_bar
from ..distributed import FULL_COLLECT_EVERY
from ..files import atomic_folder
from .config import BenchConfig, Cell, cell_ids, load_config
from .report import report_text, write_figures
from .tables import TIMING_KEYS, tidy_table, write_metrics_csv, write_table

#: How the bench's call times are measured (``meta.execution.timing``, and the report's words).
LATENCY_TIMING = (
    "measured serially in this process after every cell's rollouts had finished, one cell at a time, with "
    "OpenMP, BLAS and torch threads pinned to one and the garbage collector frozen (excluded: the solver's set-up, "
    "its preparation and an untimed run of the same rollout, its first phase only for a solver whose solves do not "
    "start from its last one)"
)

#: ``workers=AUTO`` (the command's default): a local Dask cluster of a worker process per core.
AUTO = "auto"


def _cell_row(cell: Cell) -> dict[str, Any]:
    """The values that define a cell, as the first entries of its row (options as sorted JSON)."""
    row: dict[str, Any] = {k: v for k, v in asdict(cell).items() if k not in ("problem_options", "solver_options")}
    row["problem_options"] = json.dumps(cell.problem_options, sort_keys=True)
    row["solver_options"] = json.dumps(cell.solver_options, sort_keys=True)
    return row


def _failed_row(cell: Cell, exc: Exception) -> dict[str, Any]:
    """The row of a cell that raised: what defines it and the error (its wall time follows)."""
    row = _cell_row(cell)
    kind = "" if isinstance(exc, OCPToolboxError) else f" ({traceback.format_exc(limit=3).splitlines()[-1]})"
    row["error"] = f"{type(exc).__name__}: {exc}{kind}"
    return row


#: The solvers this process built for rollouts that can forget their history
#: (:meth:`~ocp_toolbox.Solver.forget_history`), by :func:`_solver_key`, newest last: a later cell of the key runs
#: on the same one (the same numbers as on a new one) instead of building and preparing it again. At most
#: :data:`REUSED_SOLVERS` are kept.
_REUSABLE: dict[str, tuple[Any, Any]] = {}
REUSED_SOLVERS = 8


def _rollout_solver(cell: Cell) -> tuple[Any, Any]:
    """The problem and solver of ``cell``'s rollouts: the one kept for its key where there is one, else a new one.

    Every cell still builds its problem (a factory may do more than return it); the kept solver
    serves it only where the two problems have the same fingerprint.
    """
    key = _solver_key(cell)
    ocp = make_problem(cell.factory, **cell.problem_options)
    kept = _REUSABLE.pop(key, None)
    # A kept solver forgets its history here, once, before it serves this cell; a new one has none to forget.
    keep = kept is not None and kept[0].fingerprint() == ocp.fingerprint() and _forgets(kept[1])
    if not keep:
        kept = ocp, make_solver(cell.backend or cell.solver, ocp, **cell.solver_options)
        keep = _forgets(kept[1])
    if keep:
        _REUSABLE[key] = kept  # newest last
        while len(_REUSABLE) > REUSED_SOLVERS:
            _REUSABLE.pop(next(iter(_REUSABLE)))
    return kept


def _forgets(solver: Any) -> bool:
    """Whether ``solver`` can be kept for a later closed loop (a solver of another package may lack the method)."""
    forget = getattr(solver, "forget_history", None)
    return bool(forget()) if forget is not None else bool(getattr(solver, "history_free", False))


def _rollouts(cell: Cell) -> tuple[dict[str, Any], Any, Any]:
    """The untimed part of a cell: its row without call times (placeholders), and the problem and solver it ran."""
    row = _cell_row(cell)
    t0 = time.perf_counter()
    ocp = solver = None
    try:
        ocp, solver = _rollout_solver(cell)
        if cell.start == "nominal":
            x0 = np.tile(ocp.initial_state, (cell.rollouts, 1))
        else:
            x0 = ocp.sample_initial_states(cell.rollouts, cell.seed)
        traj = simulate(
            ocp, solver.controller(), x0, cell.n_phases, cell.noise_scale, cell.seed,
            divergence_bound=cell.divergence_bound,
        )  # fmt: skip
        metrics = evaluate(ocp, traj)
        # The call times of batched calls would amortise over the batch: the latency rollout's replace them
        # (None until then; the keys keep their places in the row).
        metrics.update(dict.fromkeys(TIMING_KEYS), call_times=None)
        row.update({k: v for k, v in metrics.items() if k not in ("cost", "state_names")})
        row["rollout_cost"] = metrics["cost"]
        row["error"] = None
    except Exception as exc:  # a failed cell is reported, the run goes on
        row = _failed_row(cell, exc)
        _REUSABLE.pop(_solver_key(cell), None)  # a solver that raised is not reused
        ocp = solver = None
    row["wall_time"] = time.perf_counter() - t0
    return row, ocp, solver


def run_rollouts(cell: Cell) -> dict[str, Any]:
    """The untimed part of one cell: its rollouts and their metrics, the call times left ``None``; never raises.

    The task :func:`run_bench` spreads over worker processes. A failure is returned as a row
    with its error; ``wall_time`` is the seconds this part took.
    """
    return _rollouts(cell)[0]


def latency_metrics(ocp: Any, solver: Any, cell: Cell) -> dict[str, Any]:
    """The call-time metrics of ``cell`` from one latency rollout of ``solver`` (every call timed).

    One rollout alone from the nominal start, so each call computes one control (batched calls
    would amortise), of ``min(n_phases, latency_phases)`` phases with the cell's noise and seed,
    on a new controller of ``solver``. The caller sets the scene (collector frozen, threads pinned).

    Returns
    -------
    dict
        ``call_time_median``, ``_p95``, ``_p99``, ``_max``, ``_mean`` (seconds; ``None`` without a
        call) and ``call_times`` (every call's seconds).
    """
    lat = simulate(
        ocp, solver.controller(), ocp.initial_state, min(cell.n_phases, cell.latency_phases), cell.noise_scale,
        cell.seed, divergence_bound=cell.divergence_bound,
    )  # fmt: skip
    times = lat.call_time[lat.call_time > 0]
    metrics: dict[str, Any] = {}
    for key, q in zip(TIMING_KEYS[:3], (50, 95, 99)):
        metrics[key] = float(np.percentile(times, q)) if times.size else None
    metrics["call_time_max"] = float(times.max()) if times.size else None
    metrics["call_time_mean"] = float(times.mean()) if times.size else None
    metrics["call_times"] = times.tolist()
    return metrics


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run one whole cell in this process (rollouts, then the latency rollout on their solver); never raises.

    :func:`run_bench` splits the two parts (see the module docstring); this is both in a row,
    for one cell on its own. A failure is returned as a row with its error.
    """
    row, ocp, solver = _rollouts(cell)
    if row["error"] is not None:
        return row
    t0 = time.perf_counter()
    try:
        gc.collect()
        gc.freeze()  # the collector's full passes (tens of ms with torch loaded) would land in a timed call
        try:
            row.update(latency_metrics(ocp, solver, cell))
        finally:
            gc.unfreeze()
    except Exception as exc:
        row = _failed_row(cell, exc) | {"wall_time": row["wall_time"]}
    row["wall_time"] += time.perf_counter() - t0
    return row


def _solver_key(cell: Cell) -> str:
    """Cells of one key can share a solver: the same problem factory and options, the same backend and options."""
    return json.dumps(
        [cell.factory, cell.problem_options, cell.backend or cell.solver, cell.solver_options], sort_keys=True,
        default=repr,
    )  # fmt: skip


#: What names a cell without changing its work: a scenario's or sweep's name, the axes a sweep gave it.
_NAMES = ("scenario", "sweep", "axes")


def _work_key(cell: Cell) -> str:
    """Cells of one key do the same work (every value that defines it but the names) and get the same numbers."""
    return json.dumps({k: v for k, v in asdict(cell).items() if k not in _NAMES}, sort_keys=True, default=repr)


def _latency_solver(cell: Cell) -> tuple[Any, Any]:
    """A problem and solver for ``cell``'s latency rollouts, set up so that no timed call pays for set-up.

    The solver is prepared (:meth:`~ocp_toolbox.Solver.prepare`: every phase offset's NLP, QP
    workspace or cvxpy problem), then runs the cell's latency rollout once untimed: its first
    calls, and anything built at first use, are paid for there. A solver whose solves start from
    its own last one (:attr:`~ocp_toolbox.Solver.starts_from_last_solve`: OSQP, DAQP) runs it whole,
    so that it starts the timed rollout from the same closed loop's history at every sample, as
    ``benchmarks/bench_mpc.py``'s repeated loops do (after the first phase alone, DAQP's later
    phases would start from the transient's working sets: about 1.3x the time). Any other runs
    its first phase only (a phase visits every phase offset).
    """
    ocp = make_problem(cell.factory, **cell.problem_options)
    solver = make_solver(cell.backend or cell.solver, ocp, **cell.solver_options)
    prepare = getattr(solver, "prepare", None)
    if prepare is not None:
        prepare()
    warm = cell.latency_phases if getattr(solver, "starts_from_last_solve", True) else 1
    latency_metrics(ocp, solver, replace(cell, latency_phases=warm))
    return ocp, solver


def _latency_order(rows: dict[str, dict[str, Any]], items: dict[str, Cell]) -> list[str]:
    """The cells to time (those without an error), grouped by solver key, in the config's order within a key."""
    order = {key: i for i, key in enumerate(items)}
    todo = [key for key in items if rows[key].get("error") is None]
    return sorted(todo, key=lambda key: (_solver_key(items[key]), order[key]))


class _LatencySolvers:
    """The solver of the latency rollouts now being timed here, one per :func:`_solver_key`.

    Built by :func:`_latency_solver` for the first cell of its key; the previous key's solver
    is dropped (the cells come grouped by key). Call with the collector frozen; the new solver
    is left frozen too, and every :data:`FULL_COLLECT_EVERY` solvers a full collection frees
    what the earlier ones left in reference cycles.
    """

    def __init__(self) -> None:
        self.key: str | None = None
        self.ocp: Any = None
        self.solver: Any = None
        self.builds = 0
        self.build_seconds = 0.0

    def drop(self) -> None:
        self.key = self.ocp = self.solver = None

    def get(self, cell: Cell) -> tuple[Any, Any]:
        key = _solver_key(cell)
        if key == self.key:
            return self.ocp, self.solver
        self.drop()
        t0 = time.perf_counter()
        if self.builds and self.builds % FULL_COLLECT_EVERY == 0:  # what earlier solvers left in reference cycles
            gc.unfreeze()
            gc.collect()
            gc.freeze()
        self.builds += 1
        try:
            ocp, solver = _latency_solver(cell)
        finally:
            gc.collect()  # a short pass: only what the build made is not frozen
            gc.freeze()
            self.build_seconds += time.perf_counter() - t0
        self.key, self.ocp, self.solver = key, ocp, solver
        return ocp, solver


def _time_latencies(
    rows: dict[str, dict[str, Any]], items: dict[str, Cell], progress: bool | str | None
) -> dict[str, Any]:
    """Fill in the call times of every row without an error, serially here; return how long it took, per cell."""
    from ..distributed import pinned_threads

    todo = _latency_order(rows, items)  # a solver per key, built once
    solvers = _LatencySolvers()
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    bar = progress_bar(total=len(todo), desc="bench latency", unit="cell", progress=progress)
    with pinned_threads() as pinned:
        gc.collect()
        gc.freeze()
        try:
            for key in todo:
                cell = items[key]
                if not bar.disable:
                    bar.set_postfix_str(cell.key[:60])
                t_cell = time.perf_counter()
                try:
                    ocp, solver = solvers.get(cell)
                    pinned.pin()  # torch, where this build imported it
                    gc.collect()  # what is not frozen: what the last rollout left (a short pass)
                    gc.freeze()  # then the timed calls' collections walk only what they make
                    timing = latency_metrics(ocp, solver, cell)
                except Exception as exc:  # as when a cell's rollouts fail: the row says why, the run goes on
                    rows[key] = _failed_row(cell, exc) | {"wall_time": rows[key]["wall_time"]}
                    solvers.drop()  # a solver that raised is not reused
                else:
                    rows[key].update(timing)
                seconds[key] = time.perf_counter() - t_cell
                rows[key]["wall_time"] += seconds[key]
                bar.update()
        finally:
            solvers.drop()
            gc.unfreeze()
            bar.close()
    return {
        "serial_s": time.perf_counter() - t0,
        "builds": solvers.builds,
        "build_s": solvers.build_seconds,
        "pinned": {"torch": pinned.torch, "blas": pinned.blas},
        "latency_s": seconds,
    }


def _previous_seconds(out: Path | None) -> dict[str, float]:
    """Seconds of each cell's rollouts in the run already in ``out`` (by cell id), if there is one."""
    try:
        data = json.loads((Path(out) / "metrics.json").read_text())  # type: ignore[arg-type]
        cells = data["meta"]["time_breakdown"]["cells"]
        return {key: float(v["rollouts_s"]) for key, v in cells.items() if v.get("rollouts_s") is not None}
    except (TypeError, OSError, ValueError, KeyError, AttributeError):
        return {}


def _run_cells(
    cells: list[Cell],
    progress: bool | str | None,
    workers: int | None = None,
    scheduler: str | None = None,
    out: Path | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The rows of ``cells``, in order, each once, and where the time went.

    The rollouts (:func:`run_rollouts`) run serially or on Dask (:func:`.distributed.run_tasks`),
    the longest first by the run already in ``out`` (else in the config's order); then the
    latency rollouts serially here (:func:`_time_latencies`). Neither order changes a result.
    """
    from ..distributed import run_tasks

    every = dict(zip(cell_ids(cells), cells))
    # A cell whose work another cell already does (a sweep's point that is also a scenario, say) is run once:
    # the run is deterministic, so its numbers would be the same; each cell keeps its own names in its row.
    first: dict[str, str] = {}
    shared = {key: first.setdefault(_work_key(cell), key) for key, cell in every.items()}
    items = {key: cell for key, cell in every.items() if shared[key] == key}
    before = _previous_seconds(out)
    position = {key: i for i, key in enumerate(items)}

    def expected(key: str) -> tuple[float, int]:
        return (-before.get(key, 0.0), position[key])

    schedule = {key: items[key] for key in sorted(items, key=expected)}

    def lost(key: str, exc: BaseException) -> dict[str, Any]:  # the task itself failed (its workers kept dying)
        row = _cell_row(items[key])
        row["error"] = f"{type(exc).__name__}: {exc} (the cell's task failed on the cluster)"
        row["wall_time"] = None
        return row

    started: list[float] = []

    def announce(line: str) -> None:
        started.append(time.perf_counter())
        print(line, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    results = run_tasks(
        run_rollouts, schedule, workers=workers, scheduler=scheduler, progress=progress, desc="bench", unit="cell",
        on_error=lost, label=lambda key, cell: cell.key, announce=announce,
    )  # fmt: skip
    parallel = time.perf_counter() - t0  # the cluster (if any) is closed: nothing else runs from here on
    rows = {key: results[key] for key in items}
    rollout_s = {key: row["wall_time"] for key, row in rows.items()}
    _REUSABLE.clear()  # what a serial run kept here (a cluster's workers have gone with it)
    latency = _time_latencies(rows, items, progress)
    for key, cell in every.items():
        if shared[key] != key:  # the numbers of the cell that did the work, under this cell's own names
            rows[key] = {**rows[shared[key]], **{name: getattr(cell, name) for name in _NAMES}, "wall_time": 0.0}
            rollout_s[key] = 0.0
    rows = {key: rows[key] for key in every}
    breakdown = {
        "workers": workers,
        "processes": None if scheduler is not None else 1 if workers is None else workers + 1,
        "parallel_s": parallel,
        "cluster_start_s": started[0] - t0 if started else None,
        "serial_s": latency["serial_s"],
        "solver_builds": latency["builds"],
        "solver_build_s": latency["build_s"],
        "pinned": latency["pinned"],
        "cells": {
            key: {"rollouts_s": rollout_s[key], "latency_s": latency["latency_s"].get(key)}
            | ({"same_work_as": shared[key]} if shared[key] != key else {})
            for key in every
        },
        "shared_cells": sum(shared[key] != key for key in every),
    }
    return [{"cell_id": key, **row} for key, row in rows.items()], breakdown


def _write_outputs(
    rows: list[dict[str, Any]],
    config: BenchConfig,
    seconds: float,
    folder: Path,
    execution: dict[str, Any] | None = None,
    breakdown: dict[str, Any] | None = None,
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
    if breakdown is not None:
        meta["time_breakdown"] = breakdown
    (folder / "metrics.json").write_text(json.dumps({"meta": meta, "cells": rows}, indent=1, default=float))
    write_metrics_csv(rows, folder)
    write_table(tidy_table(rows), folder)
    write_figures(rows, folder)
    (folder / "report.md").write_text(report_text(rows, config.speed_baseline, seconds, execution, breakdown))


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def local_workers(n_cells: int, say: Callable[[str], None] | None = None) -> int | None:
    """What ``workers="auto"`` means here: a worker process per core, at most one per cell; ``None``: serially.

    One core or one cell runs serially. Without the ``distributed`` extra the run is serial too,
    and ``say`` (default: stderr) gets one line saying what to install to use every core.
    """
    from ..distributed import INSTALL_HINT, available, cores

    n = min(cores(), n_cells)
    if n <= 1:
        return None
    if not available():
        (say or _say)(
            f"ocp-toolbox bench: running the cells serially in this process; {INSTALL_HINT} makes the bench use "
            f"every core ({cores()} here)"
        )
        return None
    return n


def run_bench(
    config: str | Path | BenchConfig | None = None,
    out: str | Path = "bench-out",
    jobs: int = 1,
    progress: bool | str | None = None,
    *,
    workers: int | str | None = None,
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
    workers : int or "auto", optional
        Run the cells' rollouts on a local Dask cluster of this many worker processes (dashboard
        address printed). ``"auto"`` (what ``ocp-toolbox bench`` does by default): a worker per
        core, at most one per cell; serially on one core, or, with a line saying what to
        install, without the ``distributed`` extra.
    scheduler : str, optional
        Run the cells' rollouts on the running Dask cluster of this scheduler (``tcp://host:port``).

    Without ``workers`` and ``scheduler`` the cells run serially in this process. Wherever
    the rollouts run, the call times are measured afterwards, serially in this process, one
    cell at a time (see the module docstring). Every way gives the same metrics (timings
    aside); the report and ``metrics.json`` (``meta.execution``, ``meta.time_breakdown``) say
    where the cells ran, how the call times were measured and where the time went.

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
        extra (``workers`` a number, or ``scheduler``) or a scheduler that cannot be reached.
    """
    from ..distributed import check_execution, cores, describe_execution

    cfg = config if isinstance(config, BenchConfig) else load_config(config)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer; got {jobs!r}.")
    if jobs > 1:
        if workers is not None and workers != jobs:
            raise ConfigError(
                f"jobs is the old name of workers; give one of them (got jobs={jobs}, workers={workers})."
            )
        workers = jobs
    auto = isinstance(workers, str) and workers == AUTO
    if auto:
        if scheduler is not None:
            raise DistributedError(
                "give either workers (a local cluster started here) or scheduler (a running cluster), not both."
            )
        workers = local_workers(len(cfg.cells))
    check_execution(workers, scheduler)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    rows, breakdown = _run_cells(cfg.cells, progress, workers, scheduler, Path(out))  # type: ignore[arg-type]
    seconds = time.perf_counter() - t0
    execution = describe_execution(workers, scheduler)  # type: ignore[arg-type]
    timing = LATENCY_TIMING
    if not breakdown["pinned"]["blas"]:
        timing += "; without threadpoolctl, a BLAS library loaded before kept its own thread count"
    execution.update(timing=timing, workers_auto=auto, processes=breakdown["processes"], cores=cores())
    atomic_folder(Path(out), lambda folder: _write_outputs(rows, cfg, seconds, folder, execution, breakdown))
    return rows


def failed_cells(rows: Iterable[dict[str, Any]]) -> list[str]:
    """Keys of the cells that failed, with their errors."""
    return [f"{r['problem']} | {r['scenario']} | {r['solver']}: {r['error']}" for r in rows if r.get("error")]
