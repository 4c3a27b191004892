"""Running the cells: one cell (:func:`run_cell`), all of a config (:func:`run_bench`).

A cell's work has two parts. Its rollouts (the batched closed loops of ``rollouts`` starts
over ``n_phases`` phases, and their evaluation: all its metrics but the call times) are
untimed: :func:`run_rollouts` runs them on a problem and solver of the cell's own, so that its
numbers are a new solver's wherever and after whatever it runs, cells in parallel where a run
has worker processes (:func:`ocp_toolbox.lab.distributed.run_tasks`; workers import
:func:`run_rollouts` by its module path). Its latency rollout (one start, ``latency_phases``
phases, every call timed) gives the call-time metrics; :func:`run_bench` runs those after every
cell's rollouts have finished, serially in this process (:func:`.latency.time_latencies`).
Which of a cell's starts any controller can recover (:func:`recoverable_starts`, the
clairvoyant check of :mod:`ocp_toolbox.harness.viability`) depends on its problem, starts, noise
and loop, not on its solver: it is computed once per distinct set of them, serially in this
process, and added to every row that shares it. :func:`run_bench` then writes every output into
a temporary folder that replaces ``out`` in one rename.
"""

from __future__ import annotations

import gc
import json
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ...contract.registry import make_problem, make_solver
from ...errors import ConfigError, DistributedError
from ...harness.evaluation import evaluate
from ...harness.simulation import simulate
from ...harness.viability import viability
from ..files import atomic_folder
from .config import BenchConfig, Cell, cell_ids, load_config
from .latency import LATENCY_TIMING, latency_metrics, time_latencies
from .report import report_text, write_figures
from .tables import TIMING_KEYS, cell_row, failed_row, tidy_table, write_metrics_csv, write_table

#: ``workers=AUTO`` (the command's default): a local Dask cluster of a worker process per core.
AUTO = "auto"


def _starts(cell: Cell, ocp: Any) -> np.ndarray:
    """The cell's start states: ``rollouts`` times the nominal start, or ``rollouts`` draws by its seed."""
    if cell.start == "nominal":
        return np.tile(ocp.initial_state, (cell.rollouts, 1))
    return ocp.sample_initial_states(cell.rollouts, cell.seed)


def _rollouts(cell: Cell) -> tuple[dict[str, Any], Any, Any]:
    """The untimed part of a cell: its row without call times (placeholders), and the problem and solver it ran.

    The problem and the solver are built here, for this cell alone: a solver that served an
    earlier cell could carry that cell's last solves into this one's.
    """
    row = cell_row(cell)
    t0 = time.perf_counter()
    ocp = solver = None
    try:
        ocp = make_problem(cell.factory, **cell.problem_options)
        solver = make_solver(cell.backend or cell.solver, ocp, **cell.solver_options)
        traj = simulate(
            ocp, solver.controller(), _starts(cell, ocp), cell.n_phases, cell.noise_scale, cell.seed,
            divergence_bound=cell.divergence_bound,
        )  # fmt: skip
        metrics = evaluate(ocp, traj)
        # The sizes a scaling study reads (lab/bench/scaling.py): the problem's states, the solver's horizon.
        metrics.update(nx=ocp.nx, nu=ocp.nu, horizon=getattr(solver, "horizon", None))
        # The call times of batched calls would amortise over the batch: the latency rollout's replace them
        # (None until then; the keys keep their places in the row).
        metrics.update(dict.fromkeys(TIMING_KEYS), call_times=None)
        row.update({k: v for k, v in metrics.items() if k not in ("cost", "state_names")})
        row["rollout_cost"] = metrics["cost"]
        row["error"] = None
    except Exception as exc:  # a failed cell is reported, the run goes on
        row = failed_row(cell, exc)
        ocp = solver = None
    row["wall_time"] = time.perf_counter() - t0
    return row, ocp, solver


def run_rollouts(cell: Cell) -> dict[str, Any]:
    """The untimed part of one cell: its rollouts and their metrics, the call times left ``None``; never raises.

    The task :func:`run_bench` spreads over worker processes. A failure is returned as a row
    with its error; ``wall_time`` is the seconds this part took.
    """
    return _rollouts(cell)[0]


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run one whole cell in this process (rollouts, then the latency rollout on their solver); never raises.

    :func:`run_bench` splits the two parts (see the module docstring); this is both in a row,
    for one cell on its own. A failure is returned as a row with its error.
    """
    row, ocp, solver = _rollouts(cell)
    if row["error"] is None:
        t0 = time.perf_counter()
        try:
            gc.collect()
            gc.freeze()  # the collector's full passes (tens of ms with torch loaded) would land in a timed call
            try:
                row.update(latency_metrics(ocp, solver, cell))
            finally:
                gc.unfreeze()
        except Exception as exc:
            row = failed_row(cell, exc) | {"wall_time": row["wall_time"]}
        row["wall_time"] += time.perf_counter() - t0
    return with_recoverable(row, _recoverable(cell, ocp))


#: What decides a cell's starts, their noise and its loop, hence which starts are recoverable: not its solver.
_VIABILITY_KEYS = ("factory", "problem_options", "start", "rollouts", "seed", "noise_scale", "n_phases",
                   "divergence_bound")  # fmt: skip
#: The fields :func:`recoverable_starts` gives a row (:func:`with_recoverable` adds the success rate over them).
RECOVERABLE_FIELDS = ("recoverable", "recoverable_min_violation", "recoverable_method", "recoverable_starts",
                      "unrecoverable_starts", "recoverable_error")  # fmt: skip


def _viability_key(cell: Cell) -> str:
    return json.dumps({k: getattr(cell, k) for k in _VIABILITY_KEYS}, sort_keys=True, default=repr)


def _recoverable(cell: Cell, ocp: Any = None) -> dict[str, Any]:
    """The :data:`RECOVERABLE_FIELDS` of ``cell``'s starts (on ``ocp``, else a problem built here); never raises."""
    try:
        ocp = make_problem(cell.factory, **cell.problem_options) if ocp is None else ocp
        v = viability(
            ocp, _starts(cell, ocp), cell.n_phases, cell.noise_scale, cell.seed, divergence_bound=cell.divergence_bound
        )
    except Exception as exc:  # the cell's own row reports a problem that cannot be built; this says why too
        return dict.fromkeys(RECOVERABLE_FIELDS) | {"recoverable_error": f"{type(exc).__name__}: {exc}"}
    data = v.as_dict()
    return {
        "recoverable": data["recoverable"],
        "recoverable_min_violation": data["min_violation"],
        "recoverable_method": v.method,
        "recoverable_starts": v.n_recoverable,
        "unrecoverable_starts": v.n_unrecoverable,
        "recoverable_error": None,
    }


def recoverable_starts(cells: Iterable[Cell]) -> list[dict[str, Any]]:
    """Which starts of each cell any controller can recover, computed once per distinct problem, starts and loop.

    Every solver of a scenario faces the same starts and noise draws, so the clairvoyant check
    (:func:`ocp_toolbox.harness.viability.viability`: the least worst violation of the judged
    constraints over the whole loop, with the rollout's noise known in advance) is run once per
    distinct factory, problem options, starts, seed, noise scale, loop length and divergence
    bound, on one problem per factory and options, serially in this process; it is deterministic.

    Parameters
    ----------
    cells : iterable of Cell

    Returns
    -------
    list of dict
        Per cell, in order: its :data:`RECOVERABLE_FIELDS`, ``recoverable`` one
        entry per start (``True``, ``False`` or ``None`` for unknown), ``recoverable_starts`` and
        ``unrecoverable_starts`` the counts of ``True`` and ``False``, ``recoverable_error`` why
        the check could not run (the other fields then ``None``).
    """
    problems: dict[str, Any] = {}
    done: dict[str, dict[str, Any]] = {}
    out: list[dict[str, Any]] = []
    for cell in cells:
        key = _viability_key(cell)
        if key not in done:
            which = json.dumps([cell.factory, cell.problem_options], sort_keys=True, default=repr)
            if which not in problems:
                try:
                    problems[which] = make_problem(cell.factory, **cell.problem_options)
                except Exception:  # _recoverable builds it again and says why it fails
                    problems[which] = None
            done[key] = _recoverable(cell, problems[which])
        out.append(done[key])
    return out


def with_recoverable(row: dict[str, Any], fields: dict[str, Any]) -> dict[str, Any]:
    """``row`` with the :data:`RECOVERABLE_FIELDS` of its starts and ``success_rate_recoverable``.

    ``success_rate_recoverable`` is the share of the starts certified recoverable whose rollout
    succeeded: ``None`` without such a start, or for a failed cell.
    """
    row.update({k: list(v) if isinstance(v, list) else v for k, v in fields.items()})  # rows share no list
    flags, success = fields.get("recoverable"), row.get("rollout_success")
    rate = None
    if flags and success and len(flags) == len(success) and any(f is True for f in flags):
        chosen = [bool(s) for f, s in zip(flags, success) if f is True]
        rate = sum(chosen) / len(chosen)
    row["success_rate_recoverable"] = None if row.get("error") else rate
    return row


#: What names a cell without changing its work: a scenario's or sweep's name, the axes a sweep gave it.
_NAMES = ("scenario", "sweep", "axes")


def _work_key(cell: Cell) -> str:
    """Cells of one key do the same work (every value that defines it but the names) and get the same numbers."""
    return json.dumps({k: v for k, v in asdict(cell).items() if k not in _NAMES}, sort_keys=True, default=repr)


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
    latency rollouts serially here (:func:`.latency.time_latencies`), then which starts are
    recoverable (:func:`recoverable_starts`). Neither order changes a result.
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
        row = cell_row(items[key])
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
    latency = time_latencies(rows, items, progress)
    for key, cell in every.items():
        if shared[key] != key:  # the numbers of the cell that did the work, under this cell's own names
            rows[key] = {**rows[shared[key]], **{name: getattr(cell, name) for name in _NAMES}, "wall_time": 0.0}
            rollout_s[key] = 0.0
    t1 = time.perf_counter()
    recoverable = dict(zip(every, recoverable_starts(every.values())))
    rows = {key: with_recoverable(rows[key], recoverable[key]) for key in every}
    viability_s = time.perf_counter() - t1
    breakdown = {
        "workers": workers,
        "processes": None if scheduler is not None else 1 if workers is None else workers + 1,
        "parallel_s": parallel,
        "cluster_start_s": started[0] - t0 if started else None,
        "serial_s": latency["serial_s"],
        "viability_s": viability_s,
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
