"""One FBSDE policy per seed, serially or on Dask: the orchestrator behind ``ocp-toolbox train fbsde --seeds``.

:func:`train_seeds` hands one task per seed to :func:`ocp_toolbox.lab.distributed.run_tasks`
(in this process, on a local cluster or on a scheduler); each task, :func:`train_seed`, trains
a policy, saves its checkpoint and scores it on held-out noisy rollouts. Every checkpoint is
kept; the best by :func:`rank` is also copied to ``best.npz``, and ``summary.json`` records
every seed's figures. The output folder is written whole or not at all
(:func:`ocp_toolbox.lab.files.atomic_folder`). The command line that checks the arguments and
prints the outcome is :mod:`solvers.fbsde.cli`.
"""

from __future__ import annotations

import json
import tempfile
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import ocp_toolbox as ot
from ocp_toolbox.contract.registry import make_problem
from ocp_toolbox.lab.distributed import describe_execution, run_tasks
from ocp_toolbox.lab.files import atomic_folder
from ocp_toolbox.progress import ProgressOption

from .solver import FBSDESolver

__all__ = ["train_seed", "rank", "train_seeds"]


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda v: v.item() if hasattr(v, "item") else repr(v)))


def train_seed(spec: dict[str, Any]) -> dict[str, Any]:
    """Train one policy and score it on held-out noisy rollouts (one task of ``--seeds``; runs on a worker).

    Parameters
    ----------
    spec : dict
        ``problem``, ``keywords``, ``options`` (solver options), ``train`` (keywords of
        :meth:`FBSDESolver.train`), ``seed``, ``evaluation`` (``rollouts``, ``phases``,
        ``noise_scale``, ``seed``), ``command`` and ``problem_call`` (recorded in the checkpoint).

    Returns
    -------
    dict
        ``seed``, ``checkpoint`` (the file's bytes: workers need not share a file system with
        the client), ``training`` (the solver's training information), ``final_batch_cost``,
        ``evaluation`` (metrics of :func:`ocp_toolbox.evaluate` on the held-out rollouts),
        ``wall_time`` and ``error`` (``None``, or what went wrong: a failed seed does not stop
        the others).
    """
    t0 = time.perf_counter()
    result: dict[str, Any] = {"seed": spec["seed"], "checkpoint": None, "error": None}
    try:
        ocp = make_problem(spec["problem"], **spec["keywords"])
        solver = FBSDESolver(ocp, **spec["options"])
        history = solver.train(seed=spec["seed"], progress=False, **spec["train"])
        with tempfile.TemporaryDirectory() as tmp:
            path = solver.save(Path(tmp) / "policy.npz", command=spec["command"], problem_call=spec["problem_call"])
            result["checkpoint"] = path.read_bytes()
        ev = spec["evaluation"]
        x0 = ocp.sample_initial_states(ev["rollouts"], ev["seed"])
        traj = ot.simulate(ocp, solver.controller(), x0, ev["phases"], ev["noise_scale"], ev["seed"])
        metrics = ot.evaluate(ocp, traj)
        keep = ("success_rate", "cost_mean", "cost_std", "max_state_violation", "max_control_violation")
        result["evaluation"] = {k: metrics[k] for k in keep}
        result["training"] = _jsonable(solver.training_info)
        costs = history.get("cost") or [None]
        result["final_batch_cost"] = None if costs[-1] is None else float(costs[-1])
    except Exception as exc:  # one failed seed is reported, the others go on
        result["error"] = f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=3).splitlines()[-1]})"
    result["wall_time"] = time.perf_counter() - t0
    return result


def rank(result: Mapping[str, Any]) -> tuple[float, float]:
    """Sort key of a trained policy: most held-out rollouts succeeding, then least mean cost over them."""
    ev = result.get("evaluation") or {}
    cost = ev.get("cost_mean")
    return (-float(ev.get("success_rate") or 0.0), float("inf") if cost is None else float(cost))


def train_seeds(
    problem: str,
    keywords: dict[str, Any],
    options: dict[str, Any],
    seeds: Sequence[int],
    out: Path,
    *,
    train: dict[str, Any],
    evaluation: dict[str, Any],
    command: str,
    problem_call: str,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: ProgressOption = None,
) -> dict[str, Any]:
    """Train one policy per seed (serially, or on Dask), keep them all in ``out`` and name the best.

    Parameters
    ----------
    problem : str
        A registered problem name or ``module:function`` (built on each worker).
    keywords : dict
        Keywords of the problem factory.
    options : dict
        Solver options of :class:`~solvers.fbsde.solver.FBSDESolver`.
    seeds : sequence of int
        The training seeds, one policy each.
    out : Path
        The output folder, replaced whole: ``seed-N.npz`` per trained seed, ``best.npz`` and
        ``summary.json``.
    train : dict
        Keywords of :meth:`FBSDESolver.train` (iterations, batch size, device, dtype, threads).
    evaluation : dict
        The held-out rollouts: ``rollouts``, ``phases``, ``noise_scale`` and ``seed`` (not a training seed).
    command, problem_call : str
        Recorded in every checkpoint (the command with ``# seed N`` appended) and in the summary.
    workers, scheduler
        Where the tasks run (:func:`ocp_toolbox.lab.distributed.run_tasks`): in this process
        (both ``None``), on a local cluster of ``workers`` processes, or on the scheduler at that address.
    progress : bool or None
        A bar over the seeds (``None``: only on a terminal).

    Returns
    -------
    dict
        The summary as written to ``summary.json``: ``command``, ``problem``, ``seeds``,
        ``evaluation`` (with ``best_by``), ``execution``, ``best`` (``seed`` and ``file``, or
        ``None`` where every seed failed) and ``policies`` (per seed, in the order of ``seeds``:
        ``seed``, ``file``, ``evaluation``, ``final_batch_cost``, ``training``, ``wall_time`` and ``error``).
    """
    items = {
        f"seed-{seed}": {
            "problem": problem, "keywords": keywords, "options": options, "train": train, "seed": seed,
            "evaluation": evaluation, "command": f"{command}  # seed {seed}", "problem_call": problem_call,
        }
        for seed in seeds
    }  # fmt: skip

    def lost(key: str, exc: BaseException) -> dict[str, Any]:
        return {"seed": items[key]["seed"], "checkpoint": None, "wall_time": None,
                "error": f"{type(exc).__name__}: {exc} (the task failed on the cluster)"}  # fmt: skip

    results = run_tasks(
        train_seed, items, workers=workers, scheduler=scheduler, progress=progress, desc="train",
        unit="seed", on_error=lost, label=lambda key, item: key,
    )  # fmt: skip
    trained = sorted((r for r in results.values() if not r["error"]), key=rank)
    best = trained[0] if trained else None
    summary = {
        "command": command,
        "problem": problem_call,
        "seeds": seeds,
        "evaluation": {**evaluation, "best_by": "most held-out rollouts succeeding, then least mean cost over them"},
        "execution": describe_execution(workers, scheduler),
        "best": None if best is None else {"seed": best["seed"], "file": f"seed-{best['seed']}.npz"},
        "policies": [
            {
                "seed": r["seed"],
                "file": None if r["error"] else f"seed-{r['seed']}.npz",
                **{k: r.get(k) for k in ("evaluation", "final_batch_cost", "training", "wall_time", "error")},
            }
            for r in results.values()
        ],
    }

    def fill(folder: Path) -> None:
        for r in results.values():
            if r["checkpoint"] is not None:
                (folder / f"seed-{r['seed']}.npz").write_bytes(r["checkpoint"])
        if best is not None:
            (folder / "best.npz").write_bytes(best["checkpoint"])
        (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=repr) + "\n")

    atomic_folder(out, fill)
    return summary
