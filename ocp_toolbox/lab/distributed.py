"""Independent tasks (benchmark cells, training runs) run serially here or on a Dask cluster.

The toolbox writes no scheduler of its own: :func:`run_tasks` hands the tasks to
``dask.distributed``, either a :class:`~distributed.LocalCluster` of ``workers`` processes
started here (its dashboard address is printed) or a running scheduler at ``scheduler``
(started with ``dask scheduler`` and joined by ``dask worker ADDRESS`` processes, each with
this project and its ``distributed`` extra installed at the same versions). Without either,
the tasks run one after the other in this process, as a plain loop would.

What the cluster guarantees, and what this module adds:

- **Nothing lost, nothing twice.** A task whose worker dies (killed, out of memory) is
  rescheduled by Dask on another worker; ``retries`` covers errors raised on the way. The
  results come back keyed by the caller's task id, one per id: a task that Dask reports more
  than once is kept once. A task that still fails (its worker died on it every time) is
  handed to ``on_error``, so the others go on.
- **Timings that mean something.** On a worker, tasks run one at a time per worker process
  (a process-wide lock, whatever ``--nthreads`` the worker was started with) with OpenMP,
  BLAS and torch threads pinned to one (environment variables given to the local cluster's
  worker processes, and set again around every task). Per-call latencies measured inside a
  task are then those of one single-threaded core, not of a task competing with its
  neighbours; :data:`TIMING` says so in words for reports. (The benchmark goes further: it
  times its control calls after the cluster's work is done, serially in this process, with
  :func:`pinned_threads`; see :mod:`ocp_toolbox.lab.bench.runner`.)
- **Interrupts.** ``Ctrl-C`` on the client cancels the outstanding tasks and closes the
  cluster it started; nothing is returned, so callers that write their outputs afterwards
  (atomically, see :func:`ocp_toolbox.lab.files.atomic_folder`) leave the previous ones intact.

``dask`` and ``distributed`` are imported only when a cluster is asked for; without them
:class:`~ocp_toolbox.errors.DistributedError` says what to install.
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import IO, Any, TypeVar

from ..errors import DistributedError
from ..progress import ProgressOption, progress_bar

__all__ = [
    "INSTALL_HINT",
    "PINNED_ENV",
    "SERIAL_TIMING",
    "TIMING",
    "WORKER_CONFIG",
    "available",
    "check_execution",
    "connect",
    "cores",
    "describe_execution",
    "pinned_threads",
    "require",
    "run_tasks",
]

T = TypeVar("T")

#: How to install what running on Dask needs (here and on every worker).
INSTALL_HINT = 'pip install -e ".[distributed]"'

#: Environment of the worker processes: one thread for OpenMP, the BLAS libraries and numexpr.
PINNED_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

#: How timings taken inside a task were measured, for reports: on a cluster ...
TIMING = (
    "measured on the Dask workers, one task per worker process at a time, with the worker's OpenMP, BLAS and "
    "torch threads pinned to one"
)
#: ... and without one.
SERIAL_TIMING = "measured serially, one task at a time in this process"

#: Dask configuration of the local cluster's workers (with both, the bench's rollouts took 114 CPU-seconds
#: against 129 in one run each). No statistical profiler: it takes the GIL every 10 ms to walk the running task's
#: stack. glibc's own heap trimming: Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 (memory back
#: to the OS early), and glibc then trims and regrows the heap around every allocation-heavy solve (IPOPT's calls
#: were 5-12 % slower on a worker than in a plain process, and on a par without it); the thread variables it sets
#: stay. Workers of a running scheduler get the first with ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``.
WORKER_CONFIG: dict[str, Any] = {
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}

#: Seconds to wait for the first worker of a scheduler to join before giving up.
WORKER_WAIT_S = 120.0

_ONE_AT_A_TIME = threading.Lock()  # per worker process: one task at a time, whatever its thread count
#: Tasks between two full garbage collections on a worker (see :func:`_on_worker`).
FULL_COLLECT_EVERY = 20
_tasks_run = 0


def require() -> Any:
    """Import ``distributed`` (and ``dask``), or say what to install.

    Returns
    -------
    module
        The ``distributed`` package.

    Raises
    ------
    DistributedError
        If ``dask`` or ``distributed`` is not installed.
    """
    try:
        import dask  # noqa: F401
        import distributed
    except ImportError as exc:
        raise DistributedError(
            f"running on Dask (--workers / --scheduler) needs the optional packages dask and distributed, and "
            f"{exc.name or 'one of them'} is not installed; install them with {INSTALL_HINT} "
            "(on every worker machine too), or run without --workers and --scheduler (serially)."
        ) from exc
    return distributed


def available() -> bool:
    """Whether ``dask`` and ``distributed`` can be imported here (the ``distributed`` extra)."""
    try:
        require()
    except DistributedError:
        return False
    return True


def cores() -> int:
    """The cores this process may run on: its CPU affinity where the platform has one, else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def check_execution(workers: int | None = None, scheduler: str | None = None) -> None:
    """Check the choice of where to run: serially (neither), ``workers`` local processes, or a ``scheduler``.

    Raises
    ------
    DistributedError
        If both are given, ``workers`` is not a positive integer, or ``scheduler`` is not a non-empty string.
    """
    if workers is not None and scheduler is not None:
        raise DistributedError(
            "give either workers (a local cluster started here) or scheduler (a running cluster), not both."
        )
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise DistributedError(f"workers must be a positive integer (worker processes); got {workers!r}.")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise DistributedError(
            f"scheduler must be the address of a running Dask scheduler, e.g. 'tcp://10.0.0.5:8786'; got {scheduler!r}."
        )


def describe_execution(workers: int | None = None, scheduler: str | None = None) -> dict[str, Any]:
    """Where tasks ran and how their timings were taken, as plain data (for ``metrics.json`` and reports)."""
    if scheduler is not None:
        return {"mode": "scheduler", "scheduler": scheduler, "workers": None, "timing": TIMING}
    if workers is not None:
        return {"mode": "local cluster", "scheduler": None, "workers": workers, "timing": TIMING}
    return {"mode": "serial", "scheduler": None, "workers": None, "timing": SERIAL_TIMING}


def _say(message: str, stream: IO[str] | None = None) -> None:
    print(message, file=sys.stderr if stream is None else stream, flush=True)


def _dashboard_note(link: str | None) -> str:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return f"dask dashboard: {link} (its pages need bokeh: pip install bokeh)"
    return f"dask dashboard: {link}"


@contextmanager
def connect(
    workers: int | None = None,
    scheduler: str | None = None,
    announce: Callable[[str], None] | None = None,
    timeout: float = 20.0,
) -> Iterator[Any]:
    """A ``distributed.Client`` on a local cluster of ``workers`` processes, or on the scheduler at ``scheduler``.

    The local cluster runs one thread per worker process, with :data:`PINNED_ENV` in its
    environment; its dashboard address is announced. On leaving (normally, on an error or on
    ``Ctrl-C``) the client is closed, and the local cluster with it.

    Parameters
    ----------
    workers : int, optional
        Start a :class:`~distributed.LocalCluster` of this many worker processes.
    scheduler : str, optional
        Connect to the running scheduler at this address (``tcp://host:port``).
    announce : callable, optional
        Receives one line about the cluster (default: printed to stderr).
    timeout : float
        Seconds to wait for the scheduler to answer.

    Yields
    ------
    distributed.Client

    Raises
    ------
    DistributedError
        Without the extra, for a bad choice (see :func:`check_execution`), for a scheduler that
        cannot be reached, or one that no worker joins within :data:`WORKER_WAIT_S` seconds.
    """
    check_execution(workers, scheduler)
    if workers is None and scheduler is None:
        raise DistributedError("connect() needs workers or scheduler; without either, tasks run serially.")
    distributed = require()
    say = announce or _say
    cluster = None
    client = None
    try:
        if scheduler is not None:
            try:
                client = distributed.Client(scheduler, timeout=f"{timeout}s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise DistributedError(
                    f"could not reach a Dask scheduler at {scheduler!r} ({type(exc).__name__}: {exc}); start one "
                    "with 'dask scheduler' and workers with 'dask worker ADDRESS', and pass the address it prints."
                ) from exc
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except (OSError, TimeoutError) as exc:
                raise DistributedError(
                    f"no worker joined the Dask scheduler at {scheduler!r} within {WORKER_WAIT_S:g} s; start "
                    f"some with 'dask worker {scheduler}' (the project and its distributed extra installed)."
                ) from exc
            n = len(client.scheduler_info().get("workers", {}))
            say(f"dask: scheduler {scheduler}, {n} worker(s); " + _dashboard_note(client.dashboard_link))
        else:
            try:
                import dask

                with dask.config.set(WORKER_CONFIG):  # the nannies pass it on to their workers
                    cluster = distributed.LocalCluster(
                        n_workers=workers,
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address=":0",
                        env=dict(PINNED_ENV),
                    )
            except (OSError, RuntimeError, TimeoutError) as exc:
                raise DistributedError(
                    f"the local Dask cluster of {workers} worker(s) did not start ({type(exc).__name__}: {exc}). "
                    "Its workers are new Python processes that import the main module: run from a script file "
                    "(with an `if __name__ == '__main__':` guard) or the ocp-toolbox command, not from stdin."
                ) from exc
            client = distributed.Client(cluster, set_as_default=False)
            say(f"dask: local cluster of {workers} worker process(es); " + _dashboard_note(cluster.dashboard_link))
        yield client
    finally:
        for closable in (client, cluster):
            if closable is not None:
                try:
                    closable.close()
                except Exception:  # closing must not hide what happened before
                    pass


class _Pinned:
    """What :func:`pinned_threads` pinned, and how to undo it."""

    def __init__(self) -> None:
        self.saved_env = {k: os.environ.get(k) for k in PINNED_ENV}
        self.torch_threads: int | None = None
        self.limiter: Any = None
        self.torch = False
        self.blas = False

    def pin(self) -> None:
        """Pin what is loaded now (again after a build that imported torch; a no-op for what is pinned)."""
        os.environ.update(PINNED_ENV)
        torch = sys.modules.get("torch")  # never imported here: it would weigh on every collector pass
        if torch is not None and self.torch_threads is None:
            self.torch_threads = torch.get_num_threads()
            torch.set_num_threads(1)
            self.torch = True
        if self.limiter is None:
            try:
                from threadpoolctl import threadpool_limits
            except ImportError:
                return
            self.limiter = threadpool_limits(limits=1)
            self.blas = True

    def restore(self) -> None:
        if self.limiter is not None:
            self.limiter.restore_original_limits()
        torch = sys.modules.get("torch")
        if torch is not None and self.torch_threads is not None:
            torch.set_num_threads(self.torch_threads)
        for k, v in self.saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def pinned_threads() -> Iterator[_Pinned]:
    """OpenMP, BLAS and torch threads pinned to one in this process while inside; restored on leaving.

    Sets :data:`PINNED_ENV` (read by libraries loaded later), torch's intra-op threads (when
    torch is loaded) and, where ``threadpoolctl`` is installed, the thread pools of the BLAS and
    OpenMP libraries already loaded (without it, those keep the threads they started with).
    Yields an object whose ``pin()`` pins again what was loaded since (torch imported by a
    build), and whose ``torch`` and ``blas`` say what was pinned.
    """
    pinned = _Pinned()
    pinned.pin()
    try:
        yield pinned
    finally:
        pinned.restore()


def _pin_threads() -> None:
    os.environ.update(PINNED_ENV)
    torch = sys.modules.get("torch")  # never imported here: it would weigh on every collector pass
    if torch is not None:
        torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1)


def _frozen_heap(func: Callable[[Any], T], item: Any) -> T:
    """``func(item)`` with the process's long-lived objects frozen out of the garbage collector.

    A process that has loaded torch, CasADi (and, on a worker, Dask) holds some 250,000
    objects; a full collection walks them all (0.1-0.2 s). The benchmark runs one before it
    times control calls, so for cheap cells that walk was most of the cell. Frozen, the
    task's own collections walk only what the task made; a full collection every
    :data:`FULL_COLLECT_EVERY` tasks frees what earlier tasks left in reference cycles.
    Results are unchanged: only when cyclic garbage is freed moves.
    """
    global _tasks_run
    if _tasks_run % FULL_COLLECT_EVERY == 0:
        gc.collect()
    _tasks_run += 1
    gc.freeze()
    try:
        return func(item)
    finally:
        gc.unfreeze()


def _on_worker(func: Callable[[Any], T], item: Any) -> T:
    """Run ``func(item)`` on a worker: alone in its process, threads pinned to one, the heap frozen (as serially)."""
    with _ONE_AT_A_TIME:
        _pin_threads()
        try:
            return _frozen_heap(func, item)
        finally:
            _pin_threads()  # a task that imported torch leaves it pinned for the next


def run_tasks(
    func: Callable[[Any], T],
    items: Mapping[str, Any],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: ProgressOption = None,
    desc: str = "tasks",
    unit: str = "task",
    retries: int = 2,
    on_error: Callable[[str, BaseException], T] | None = None,
    label: Callable[[str, Any], str] | None = None,
    announce: Callable[[str], None] | None = None,
) -> dict[str, T]:
    """``{id: func(item)}`` for every ``id, item`` of ``items``: serially, or on Dask (see the module docstring).

    Parameters
    ----------
    func : callable
        A module-level function (workers import it by name) of one item.
    items : mapping of str to object
        The tasks by id; ids are the keys of the result (and, with a run token, Dask's keys).
    workers, scheduler
        Where to run (see :func:`connect`); neither: serially in this process, in order.
    progress : bool, "auto" or None
        A bar over the tasks (on the client): ``None``/``"auto"`` only on a terminal.
    desc, unit : str
        Text of the bar.
    retries : int
        Dask retries of a task that raised (a task whose worker died is rescheduled anyway).
    on_error : callable, optional
        ``on_error(id, exception)`` gives the result of a task that failed on the cluster
        (e.g. ``KilledWorker`` when its workers kept dying on it); without it the error propagates.
    label : callable, optional
        ``label(id, item)``: the text shown after the bar while a task runs serially.
    announce : callable, optional
        Receives the line about the cluster (default: printed to stderr).

    Returns
    -------
    dict of str to object
        One result per id, in the order of ``items``.

    Tasks start in the order of ``items`` (on a cluster, as workers free up: Dask's scheduler
    keeps the order of one ``map``), so a caller can put its longest tasks first.
    """
    check_execution(workers, scheduler)
    ids = list(items)
    bar = progress_bar(total=len(ids), desc=desc, unit=unit, progress=progress)
    results: dict[str, T] = {}
    try:
        if workers is None and scheduler is None:
            for key in ids:
                if label is not None and not bar.disable:
                    bar.set_postfix_str(label(key, items[key])[:60])
                results[key] = _frozen_heap(func, items[key])
                bar.update()
        else:
            results = _run_on_cluster(func, items, workers, scheduler, bar, retries, on_error, announce)
    finally:
        bar.close()
    return {key: results[key] for key in ids}


def _run_on_cluster(
    func: Callable[[Any], T],
    items: Mapping[str, Any],
    workers: int | None,
    scheduler: str | None,
    bar: Any,
    retries: int,
    on_error: Callable[[str, BaseException], T] | None,
    announce: Callable[[str], None] | None,
) -> dict[str, T]:
    distributed = require()
    token = uuid.uuid4().hex[:8]  # this run's keys: a cancelled earlier run's tasks are never mistaken for ours
    keys = {f"ocp-{token}-{key}": key for key in items}
    results: dict[str, T] = {}
    with connect(workers, scheduler, announce) as client:
        futures = client.map(
            _on_worker, [func] * len(keys), [items[k] for k in keys.values()], key=list(keys), retries=retries,
            pure=False,
        )  # fmt: skip
        try:
            for future in distributed.as_completed(futures, loop=client.loop):
                key = keys[future.key]
                if key in results:  # never a second result for one task
                    continue
                try:
                    results[key] = future.result()
                except Exception as exc:  # reported through on_error, the others go on
                    if on_error is None:
                        raise
                    results[key] = on_error(key, exc)
                future.release()
                bar.update()
        except BaseException:
            try:  # Ctrl-C or an error: leave nothing running on the cluster
                client.cancel(futures)
            except Exception:  # the interrupt is what matters
                pass
            raise
    missing = [k for k in items if k not in results]
    if missing:  # as_completed yields every future; this would be a bug in the bookkeeping
        raise DistributedError(f"the cluster returned no result for {len(missing)} task(s): {missing[:5]}")
    return results
