"""The bench's call times: one latency rollout per cell, every call timed, serially in this process.

:func:`time_latencies` runs after every cell's rollouts have finished (see :mod:`.runner`), one
cell at a time, with threads pinned to one and the garbage collector frozen, so that the times
are those of one single-threaded core with nothing else running. The cells of one solver key
(:func:`solver_key`: the same problem and the same backend with the same options) are timed in a
row on one solver, built, prepared and warmed up once (:func:`latency_solver`): only times come
from it, so sharing it changes no number of a row.
"""

from __future__ import annotations

import gc
import json
import time
from typing import Any

from ...contract.registry import make_problem, make_solver
from ...harness.evaluation import call_time_metrics
from ...harness.simulation import simulate
from ...progress import progress_bar
from ..distributed import FULL_COLLECT_EVERY
from .config import Cell
from .tables import failed_row

__all__ = ["LATENCY_TIMING", "latency_metrics", "latency_solver", "solver_key", "time_latencies"]

#: How the bench's call times are measured (``meta.execution.timing``, and the report's words).
LATENCY_TIMING = (
    "measured serially in this process after every cell's rollouts had finished, one cell at a time, with "
    "OpenMP, BLAS and torch threads pinned to one and the garbage collector frozen (excluded: the solver's set-up, "
    "its preparation and an untimed run of the whole latency rollout on it)"
)


def solver_key(cell: Cell) -> str:
    """Cells of one key can share a solver: the same problem factory and options, the same backend and options."""
    return json.dumps(
        [cell.factory, cell.problem_options, cell.backend or cell.solver, cell.solver_options], sort_keys=True,
        default=repr,
    )  # fmt: skip


def latency_metrics(ocp: Any, solver: Any, cell: Cell) -> dict[str, Any]:
    """The call-time metrics of ``cell`` from one latency rollout of ``solver`` (every call timed).

    One rollout alone from the nominal start, so each call computes one control (batched calls
    would amortise), of ``min(n_phases, latency_phases)`` phases with the cell's noise and seed,
    on a new controller of ``solver``. The caller sets the scene (collector frozen, threads pinned).

    Parameters
    ----------
    ocp : OCP
    solver : Solver
    cell : Cell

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
    metrics: dict[str, Any] = dict(call_time_metrics(lat))
    metrics["call_times"] = lat.call_time[lat.call_time > 0].tolist()
    return metrics


def latency_solver(cell: Cell) -> tuple[Any, Any]:
    """A problem and solver for ``cell``'s latency rollouts, set up so that no timed call pays for set-up.

    The solver is prepared (:meth:`~ocp_toolbox.Solver.prepare`: every phase offset's NLP, QP
    workspace or cvxpy problem), then runs the cell's whole latency rollout once untimed. That one
    rule serves every backend without asking what it carries from one solve to the next: its
    first calls, and anything built at first use, are paid for there; and a solver whose solves
    start from its own last one (OSQP's and DAQP's workspaces) starts the timed rollout from the
    same closed loop's history at every sample, as ``benchmarks/bench_mpc.py``'s repeated loops do
    (after the first phase alone, DAQP's later phases would start from the transient's working
    sets: about 1.3x the time). For a solver that keeps nothing between solves the later phases
    of the warm-up change no time; they cost one more latency rollout per solver key.

    Parameters
    ----------
    cell : Cell

    Returns
    -------
    tuple
        ``(ocp, solver)``.
    """
    ocp = make_problem(cell.factory, **cell.problem_options)
    solver = make_solver(cell.backend or cell.solver, ocp, **cell.solver_options)
    prepare = getattr(solver, "prepare", None)
    if prepare is not None:
        prepare()
    latency_metrics(ocp, solver, cell)
    return ocp, solver


def _latency_order(rows: dict[str, dict[str, Any]], items: dict[str, Cell]) -> list[str]:
    """The cells to time (those without an error), grouped by solver key, in the config's order within a key."""
    order = {key: i for i, key in enumerate(items)}
    todo = [key for key in items if rows[key].get("error") is None]
    return sorted(todo, key=lambda key: (solver_key(items[key]), order[key]))


class _LatencySolvers:
    """The solver of the latency rollouts now being timed here, one per :func:`solver_key`.

    Built by :func:`latency_solver` for the first cell of its key; the previous key's solver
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
        key = solver_key(cell)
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
            ocp, solver = latency_solver(cell)
        finally:
            gc.collect()  # a short pass: only what the build made is not frozen
            gc.freeze()
            self.build_seconds += time.perf_counter() - t0
        self.key, self.ocp, self.solver = key, ocp, solver
        return ocp, solver


def time_latencies(
    rows: dict[str, dict[str, Any]], items: dict[str, Cell], progress: bool | str | None
) -> dict[str, Any]:
    """Fill in the call times of every row without an error, serially here; return where the time went.

    Parameters
    ----------
    rows : dict
        The rows of the cells' rollouts by cell id; updated in place (a cell whose latency
        rollout raises gets the error row instead, its wall time kept).
    items : dict
        The cells by cell id.
    progress : bool, "auto" or None
        A bar over the cells.

    Returns
    -------
    dict
        ``serial_s``, ``builds``, ``build_s``, ``pinned`` (what was pinned) and ``latency_s`` (seconds per cell).
    """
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
                    rows[key] = failed_row(cell, exc) | {"wall_time": rows[key]["wall_time"]}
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
