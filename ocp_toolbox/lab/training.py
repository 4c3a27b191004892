"""``ocp-toolbox train SOLVER ...``: a learned backend's training command, one policy or one per seed.

A learned backend plugs in through its solver class: ``training_command()`` returns an object
with the backend's own arguments and one training (see :class:`TrainingCommand`). The lab owns
the rest: the ``--seeds`` sweep, the cluster flags (``--workers N`` / ``--scheduler ADDRESS``),
the fan-out of one task per seed over :func:`ocp_toolbox.lab.distributed.run_tasks`, the
held-out evaluation that ranks the seeds, and the output folder, written whole or not at all
(:func:`ocp_toolbox.lab.files.atomic_folder`). The backends never import the lab.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
import tempfile
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

from ..contract.registry import solver_class
from ..errors import DistributedError, OCPToolboxError, SolverOptionError
from .arguments import add_cluster_arguments
from .distributed import check_execution, describe_execution, run_tasks
from .files import atomic_folder

__all__ = ["TrainingCommand", "training_command", "train_command", "parse_seeds", "rank", "EVAL_SEED"]

EVAL_SEED = 1_000_003  # the held-out rollouts' seed: far from the small training seeds


class TrainingCommand(Protocol):
    """What a learned backend's ``training_command()`` returns (its class's plug-in point).

    ``add_arguments(parser)`` declares the backend's own flags (with ``--seed``, ``--out``,
    ``--progress`` / ``--no-progress``); ``run(args, argv, prog)`` trains one policy and returns
    the exit status; ``sweep(args)`` checks the arguments of a sweep and returns a picklable
    spec (with ``name``, ``problem_call``); ``train_one(spec, seed, command)`` trains one
    policy on a worker and returns ``(ocp, solver, history)``, the solver able to ``save`` and
    to make a ``controller()``.
    """

    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...  # noqa: D102

    def run(self, args: argparse.Namespace, argv: list[str], prog: str) -> int: ...  # noqa: D102

    def sweep(self, args: argparse.Namespace) -> dict[str, Any]: ...  # noqa: D102

    def train_one(self, spec: dict[str, Any], seed: int, command: str) -> tuple[Any, Any, dict]: ...  # noqa: D102


def training_command(solver: str) -> TrainingCommand:
    """The training command of backend ``solver``; :class:`SolverOptionError` where it has nothing to train."""
    cls = solver_class(solver)
    factory = getattr(cls, "training_command", None)
    if factory is None:
        raise SolverOptionError(
            f"solver {solver!r} has nothing to train; only learned backends (those with training_command) do."
        )
    return factory()


def parse_seeds(text: str) -> list[int]:
    """The seeds of ``--seeds``: comma-separated non-negative integers and ranges ``a-b`` (both ends included).

    Raises
    ------
    SolverOptionError
        For anything else, an empty list, a range that runs backwards, or a seed given twice.
    """
    seeds: list[int] = []
    for part in str(text).split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise SolverOptionError(
                f"--seeds takes non-negative integers and ranges, e.g. '0-7' or '0,3,5-6'; got {text!r}."
            )
        first, last = int(match.group(1)), int(match.group(2) or match.group(1))
        if last < first:
            raise SolverOptionError(f"--seeds: the range {part.strip()!r} runs backwards; write {last}-{first}.")
        seeds += range(first, last + 1)
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise SolverOptionError(f"--seeds gives seed(s) {repeated} more than once; give each once.")
    return seeds


def _add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seeds",
        default=None,
        metavar="LIST",
        help="train one policy per seed (e.g. 0-7 or 0,3,5-6), evaluate each on held-out noisy rollouts, keep "
        "every checkpoint in the --out folder and name the best by that cost",
    )
    add_cluster_arguments(p, "the seeds' trainings", prefix="with --seeds: ")
    p.add_argument(
        "--eval-rollouts", type=int, default=32, help="with --seeds: held-out rollouts per policy (default 32)"
    )
    p.add_argument(
        "--eval-phases", type=int, default=4, help="with --seeds: phases of each held-out rollout (default 4)"
    )
    p.add_argument(
        "--eval-noise",
        type=float,
        default=0.1,
        help="with --seeds: noise scale of the held-out rollouts (ocp_toolbox.simulate's noise_scale; default 0.1)",
    )
    p.add_argument(
        "--eval-seed",
        type=int,
        default=None,
        help=f"with --seeds: seed of the held-out starts and noise, not one of the training seeds "
        f"(default {EVAL_SEED})",
    )


def train_command(solver: str, argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Run ``ocp-toolbox train SOLVER ARGS``; returns the exit status (2 for bad arguments, 1 for failed seeds)."""
    prog = prog or f"ocp-toolbox train {solver}"
    command = training_command(solver)
    parser = argparse.ArgumentParser(prog=prog, description=f"Train the {solver} policy and save a checkpoint.")
    command.add_arguments(parser)
    _add_sweep_arguments(parser)
    args_list = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(args_list)
    try:
        if args.seeds is not None:
            return _sweep(solver, command, args, args_list, prog)
        if args.workers is not None or args.scheduler is not None:
            raise SolverOptionError(
                "--workers and --scheduler train one policy per seed on a cluster: give --seeds too (e.g. --seeds 0-7)."
            )
        return command.run(args, args_list, prog)
    except OCPToolboxError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def _sweep(solver: str, command: TrainingCommand, args: argparse.Namespace, args_list: list[str], prog: str) -> int:
    """``--seeds``: check the arguments, train one policy per seed (:func:`train_seeds`), print the outcome."""
    seeds = parse_seeds(args.seeds)
    if getattr(args, "seed", None) is not None:
        raise SolverOptionError("give --seed (one policy) or --seeds (one per seed), not both.")
    spec = command.sweep(args)  # the backend's own checks; a bad problem fails here, before any task is sent
    for name in ("eval_rollouts", "eval_phases"):
        if getattr(args, name) < 1:
            raise SolverOptionError(
                f"--{name.replace('_', '-')} must be a positive integer; got {getattr(args, name)}."
            )
    if not args.eval_noise >= 0:
        raise SolverOptionError(f"--eval-noise must be a non-negative number; got {args.eval_noise}.")
    eval_seed = EVAL_SEED if args.eval_seed is None else args.eval_seed
    if eval_seed in seeds:
        raise SolverOptionError(
            f"--eval-seed {eval_seed} is one of the training seeds; the held-out rollouts need another seed."
        )
    try:
        check_execution(args.workers, args.scheduler)
    except DistributedError as exc:
        raise SolverOptionError(f"--workers / --scheduler: {exc}") from exc
    out = Path(args.out or f"{spec['name']}-seeds")
    evaluation = {"rollouts": args.eval_rollouts, "phases": args.eval_phases, "noise_scale": args.eval_noise,
                  "seed": eval_seed}  # fmt: skip
    summary = train_seeds(
        solver, spec, seeds, out, evaluation=evaluation, command=" ".join([prog] + [shlex.quote(a) for a in args_list]),
        workers=args.workers, scheduler=args.scheduler,
        progress=True if args.progress else False if args.no_progress else None,
    )  # fmt: skip
    return _print_sweep(summary, args, seeds, out, prog)


def _print_sweep(summary: dict[str, Any], args: argparse.Namespace, seeds: list[int], out: Path, prog: str) -> int:
    for r in summary["policies"]:
        if r["error"]:
            print(f"seed {r['seed']}: failed: {r['error']}", file=sys.stderr)
            continue
        ev = r["evaluation"]
        cost = "-" if ev["cost_mean"] is None else f"{ev['cost_mean']:.4f}"
        print(
            f"seed {r['seed']}: held-out cost {cost}, success {ev['success_rate']:.0%} "
            f"({args.eval_rollouts} rollouts x {args.eval_phases} phases, noise {args.eval_noise:g}); "
            f"trained in {r['wall_time']:.1f} s"
        )
    failed = [r for r in summary["policies"] if r["error"]]
    best = summary["best"]
    if best is not None:
        print(f"best: seed {best['seed']} (copied to {out / 'best.npz'}); all in {out}/, summary.json")
    if failed:
        print(f"{prog}: {len(failed)} of {len(seeds)} seeds failed (see {out}/summary.json)", file=sys.stderr)
        return 1
    return 0


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda v: v.item() if hasattr(v, "item") else repr(v)))


def train_seed(task: dict[str, Any]) -> dict[str, Any]:
    """One task of a sweep (runs on a worker): train one seed's policy and score it on held-out noisy rollouts.

    Parameters
    ----------
    task : dict
        ``solver`` (the backend's name), ``spec`` (its :meth:`TrainingCommand.sweep`), ``seed``,
        ``evaluation`` (``rollouts``, ``phases``, ``noise_scale``, ``seed``) and ``command``.

    Returns
    -------
    dict
        ``seed``, ``checkpoint`` (the file's bytes: workers need not share a file system with
        the client), ``training`` (the solver's ``training_info``), ``final_batch_cost``,
        ``evaluation`` (metrics of :func:`ocp_toolbox.evaluate` on the held-out rollouts),
        ``wall_time`` and ``error`` (``None``, or what went wrong: a failed seed does not stop the others).
    """
    from ..harness.evaluation import evaluate
    from ..harness.simulation import simulate

    t0 = time.perf_counter()
    result: dict[str, Any] = {"seed": task["seed"], "checkpoint": None, "error": None}
    try:
        command = training_command(task["solver"])
        ocp, solver, history = command.train_one(task["spec"], task["seed"], task["command"])
        with tempfile.TemporaryDirectory() as tmp:
            path = solver.save(
                Path(tmp) / "policy.npz", command=task["command"], problem_call=task["spec"]["problem_call"]
            )
            result["checkpoint"] = path.read_bytes()
        ev = task["evaluation"]
        x0 = ocp.sample_initial_states(ev["rollouts"], ev["seed"])
        metrics = evaluate(ocp, simulate(ocp, solver.controller(), x0, ev["phases"], ev["noise_scale"], ev["seed"]))
        keep = ("success_rate", "cost_mean", "cost_std", "max_state_violation", "max_control_violation")
        result["evaluation"] = {k: metrics[k] for k in keep}
        result["training"] = _jsonable(solver.training_info)
        costs = history.get("cost") or [None]
        result["final_batch_cost"] = None if costs[-1] is None else float(costs[-1])
    except Exception as exc:  # one failed seed is reported, the others go on
        result["error"] = f"{type(exc).__name__}: {exc} ({traceback.format_exc(limit=3).splitlines()[-1]})"
    result["wall_time"] = time.perf_counter() - t0
    return result


def rank(result: dict[str, Any]) -> tuple[float, float]:
    """Sort key of a trained policy: most held-out rollouts succeeding, then least mean cost over them."""
    ev = result.get("evaluation") or {}
    cost = ev.get("cost_mean")
    return (-float(ev.get("success_rate") or 0.0), float("inf") if cost is None else float(cost))


def train_seeds(
    solver: str,
    spec: dict[str, Any],
    seeds: Sequence[int],
    out: Path,
    *,
    evaluation: dict[str, Any],
    command: str,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Train one policy per seed (serially, or on Dask), keep them all in ``out`` and name the best.

    ``out`` is replaced whole: ``seed-N.npz`` per trained seed, ``best.npz`` (by :func:`rank`) and
    ``summary.json``. Returns the summary as written: ``command``, ``problem``, ``seeds``,
    ``evaluation`` (with ``best_by``), ``execution``, ``best`` (``seed`` and ``file``, or ``None``
    where every seed failed) and ``policies`` (per seed, in the order of ``seeds``).
    """
    items = {f"seed-{seed}": {"solver": solver, "spec": spec, "seed": seed, "evaluation": evaluation,
                              "command": f"{command}  # seed {seed}"} for seed in seeds}  # fmt: skip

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
        "problem": spec["problem_call"],
        "seeds": list(seeds),
        "evaluation": {**evaluation, "best_by": "most held-out rollouts succeeding, then least mean cost over them"},
        "execution": describe_execution(workers, scheduler),
        "best": None if best is None else {"seed": best["seed"], "file": f"seed-{best['seed']}.npz"},
        "policies": [
            {"seed": r["seed"], "file": None if r["error"] else f"seed-{r['seed']}.npz",
             **{k: r.get(k) for k in ("evaluation", "final_batch_cost", "training", "wall_time", "error")}}
            for r in results.values()
        ],
    }  # fmt: skip

    def fill(folder: Path) -> None:
        for r in results.values():
            if r["checkpoint"] is not None:
                (folder / f"seed-{r['seed']}.npz").write_bytes(r["checkpoint"])
        if best is not None:
            (folder / "best.npz").write_bytes(best["checkpoint"])
        (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=repr) + "\n")

    atomic_folder(out, fill)
    return summary
