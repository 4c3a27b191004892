"""The FBSDE training command (``ocp-toolbox train fbsde ...``, ``python -m solvers.fbsde ...``): its arguments.

:func:`build_parser` declares the arguments and :func:`train_cli` runs the command: one
training, saved as a checkpoint (``--ship``: into the shipped checkpoints, recorded by
:func:`~solvers.fbsde.pretrained.record_checkpoint`), or with ``--seeds`` one policy per seed,
trained and ranked by :func:`solvers.fbsde.seeds.train_seeds` after the arguments are checked here.

Examples
--------
Train the paper's default scenario and write a checkpoint::

    python -m solvers.fbsde --problem lipm --seed 0 --out lipm.npz
    python -m solvers.fbsde --problem lipm --kw cop_limit=0.15 --kw v_min=1.0 --out lipm_vmin.npz

Re-make a shipped checkpoint (written to ``solvers/fbsde/checkpoints`` and recorded in its index)::

    python -m solvers.fbsde --scenario lipm-box0.075 --ship

Train one policy per seed, on a local Dask cluster of two processes (or ``--scheduler ADDRESS``),
evaluate each on held-out noisy rollouts and name the best::

    ocp-toolbox train fbsde --scenario lipm-box0.075 --seeds 0-7 --workers 2 --out box0.075-seeds

Problems are found by name through :func:`ocp_toolbox.make_problem` (or as ``module:function``);
scenarios through the ``ocp_toolbox.scenarios`` entry points (:func:`ocp_toolbox.contract.plugins.scenarios`),
which problem packages register: this module names neither.
"""

from __future__ import annotations

import argparse
import ast
import re
import shlex
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ocp_toolbox.contract import plugins
from ocp_toolbox.contract.registry import available_problems, problem_factory
from ocp_toolbox.contract.registry import make_problem as _make_problem
from ocp_toolbox.errors import DistributedError, OCPToolboxError, SolverOptionError
from ocp_toolbox.lab.arguments import add_cluster_arguments
from ocp_toolbox.lab.distributed import check_execution
from ocp_toolbox.model.problem import OCP

from .pretrained import CHECKPOINT_DIR, record_checkpoint
from .seeds import train_seeds
from .solver import FBSDESolver

__all__ = ["train_cli", "build_parser", "SCENARIOS", "scenarios", "make_problem", "parse_seeds"]

_SOLVER = "fbsde"  # this backend's registry name: the scenarios it trains are those registered for it


def _iterations(text: str) -> int | str:
    """``--iterations``: a positive integer or ``auto``."""
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto'; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto'; got {text!r}")
    return value


def scenarios() -> dict[str, plugins.Scenario]:
    """The registered training scenarios of this backend, by name (entry points ``ocp_toolbox.scenarios``)."""
    return plugins.scenarios(solver=_SOLVER)


class _ScenarioTable(Mapping):
    """``name -> (problem, problem keywords, solver options)`` of :func:`scenarios`, read when first used."""

    def _table(self) -> dict[str, tuple[str, dict[str, Any], dict[str, Any]]]:
        return {k: (s.problem, dict(s.problem_options), dict(s.solver_options)) for k, s in scenarios().items()}

    def __getitem__(self, name: str) -> tuple[str, dict[str, Any], dict[str, Any]]:
        return self._table()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._table())

    def __len__(self) -> int:
        return len(self._table())


#: The registered scenarios as ``name -> (problem, keywords, extra solver options)``.
SCENARIOS: Mapping[str, tuple[str, dict[str, Any], dict[str, Any]]] = _ScenarioTable()


def _literal(text: str) -> Any:
    low = text.strip().lower()
    if low in ("inf", "+inf", "infinity"):
        return float("inf")
    if low == "-inf":
        return float("-inf")
    if low == "none":
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _pairs(items: Sequence[str], what: str) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SolverOptionError(f"{what} must be given as key=value; got {item!r}.")
        out[key.strip()] = _literal(value)
    return out


def make_problem(problem: str, keywords: dict[str, Any]) -> OCP:
    """:func:`ocp_toolbox.make_problem` with the keywords as a dict (a registered name or ``module:function``)."""
    return _make_problem(problem, **keywords)


def _call_text(problem: str, keywords: dict[str, Any]) -> str:
    """How the checkpoint's problem was built, e.g. ``module.factory(key=value)`` (recorded in the index)."""
    factory = problem_factory(problem)
    args = ", ".join(f"{k}={v!r}" if v != float("inf") else f"{k}=float('inf')" for k, v in keywords.items())
    return f"{factory.__module__.split('.')[-1]}.{factory.__qualname__}({args})"


def _default_problem(table: Mapping[str, plugins.Scenario]) -> str | None:
    """The problem every registered scenario trains (None when they train several, or there are none)."""
    problems = {s.problem for s in table.values()}
    return problems.pop() if len(problems) == 1 else None


_EVAL_SEED = 1_000_003  # the held-out rollouts' seed: far from the small training seeds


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


def build_parser(prog: str = "ocp-toolbox train fbsde") -> argparse.ArgumentParser:
    """Arguments of :func:`train_cli`."""
    p = argparse.ArgumentParser(
        prog=prog, description="Train the deep FBSDE policy for a problem and save a checkpoint."
    )
    table = scenarios()
    default = _default_problem(table)
    p.add_argument(
        "--problem",
        default=None,
        help=f"problem: {', '.join(map(repr, available_problems()))} or module:function "
        f"(default {default or 'none: give one'}, the problem of the registered scenarios)",
    )
    p.add_argument("--kw", action="append", default=[], metavar="KEY=VALUE", help="keyword of the problem factory")
    p.add_argument("--scenario", choices=sorted(table), help="a shipped scenario (sets problem and keywords)")
    p.add_argument(
        "--iterations",
        type=_iterations,
        default=None,
        help="training iterations, or 'auto' (until the held-out ratio reaches target_ratio or stops improving; "
        "default: the option, 600)",
    )
    p.add_argument("--batch-size", type=int, default=None, help="rollouts per iteration (default 256)")
    p.add_argument("--seed", type=int, default=None, help="seed of weights, starts and noise (default 0)")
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
        f"(default {_EVAL_SEED})",
    )
    p.add_argument("--device", default=None, help="cpu or cuda (default cpu)")
    p.add_argument("--dtype", default=None, choices=["float64", "float32"], help="training dtype (default float64)")
    p.add_argument("--threads", type=int, default=None, help="torch threads during training")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="any FBSDESolver option")
    p.add_argument(
        "--out",
        default=None,
        help="checkpoint path (.npz; default <scenario or problem>.npz); with --seeds a folder, replaced whole "
        "(default <scenario or problem>-seeds)",
    )
    p.add_argument(
        "--ship", action="store_true", help="write into the package's checkpoints/ and record it in index.json"
    )
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", help="a tqdm bar even when stderr is no terminal")
    bar.add_argument("--no-progress", action="store_true", help="no tqdm bar (default: one only on a terminal)")
    return p


def train_cli(argv: Sequence[str] | None = None, prog: str = "ocp-toolbox train fbsde") -> int:
    """Train an FBSDE policy from the command line; returns the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``); see :func:`build_parser`.
    prog : str
        Program name shown in help and recorded in the checkpoint's command.
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(args_list)
    try:
        if args.seeds is not None:
            return _train_seeds(args, args_list, prog)
        if args.workers is not None or args.scheduler is not None:
            raise SolverOptionError(
                "--workers and --scheduler train one policy per seed on a cluster: give --seeds too (e.g. --seeds 0-7)."
            )
        args.seed = 0 if args.seed is None else args.seed
        table = scenarios()
        problem, keywords, options = _resolve_problem(args)
        ocp = make_problem(problem, keywords)
        solver = FBSDESolver(ocp, **options)
        if args.threads is not None:
            options_train = {"threads": args.threads}
        else:
            options_train = {}
        history = solver.train(
            iterations=args.iterations,
            batch_size=args.batch_size,
            seed=args.seed,
            device=args.device,
            dtype=args.dtype,
            progress=True if args.progress else False if args.no_progress else None,
            **options_train,
        )
        name = args.scenario or problem.replace(":", "_").replace(".", "_")
        if args.ship:
            out = CHECKPOINT_DIR / f"{name}.npz"
        else:
            out = Path(args.out or f"{name}.npz")
        command = " ".join([prog] + [shlex.quote(a) for a in args_list])
        path = solver.save(out, command=command, problem_call=_call_text(problem, keywords))
        info = solver.training_info
        print(
            f"trained {info['iterations']} iterations in {info['wall_time_s']:.1f} s "
            f"({info['device']}, {info['dtype']}, {info['torch_threads']} threads); final batch cost "
            f"{history['cost'][-1]:.4f}; saved {path}"
        )
        rep = solver.training_report
        if rep:
            print(
                f"report: held-out noisy cost {rep['policy_cost_mean']:.5g} (V(x0) {rep['value_mean']:.5g}, "
                f"{100 * rep['value_error']:+.2f}%); noiseless {rep['cost_ratio']:.4g}x the "
                f"{rep['reference_solver'] or 'no'} reference on {rep['reference_starts']} held-out starts; "
                f"worst violation {rep['worst_violation']:.3g}"
                + ("; POOR: " + "; ".join(rep["warnings"]) if rep["far"] else "")
            )
        if args.ship:
            record_checkpoint(
                {
                    "scenario": name,
                    "file": path.name,
                    "problem": _call_text(problem, keywords),
                    "fingerprint": ocp.fingerprint(),
                    "command": command,
                    "seed": args.seed,
                    "loss": solver.options.loss,
                    "default": table[args.scenario].default if args.scenario else True,
                    "iterations": info["iterations"],
                    "wall_time_s": round(info["wall_time_s"], 1),
                    "torch_threads": info["torch_threads"],
                },
                CHECKPOINT_DIR,
            )
    except OCPToolboxError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _resolve_problem(args: argparse.Namespace) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """Problem name, its keywords and the solver options of ``args`` (scenario, --problem, --kw, --option)."""
    extra: dict[str, Any] = {}
    table = scenarios()
    if args.scenario:
        scenario = table[args.scenario]
        problem, extra = scenario.problem, dict(scenario.solver_options)
        keywords = {**scenario.problem_options, **_pairs(args.kw, "--kw")}
    else:
        problem, keywords = args.problem or _default_problem(table), _pairs(args.kw, "--kw")
        if problem is None:
            raise SolverOptionError(
                f"no default problem (the registered scenarios train several, or none); give --problem NAME "
                f"(one of {', '.join(available_problems())}, or module:function) or --scenario NAME."
            )
    return problem, keywords, {**extra, **_pairs(args.option, "--option")}


def _train_seeds(args: argparse.Namespace, args_list: list[str], prog: str) -> int:
    """``--seeds``: check the arguments, train one policy per seed (:func:`~solvers.fbsde.seeds.train_seeds`), print."""
    seeds = parse_seeds(args.seeds)
    if args.seed is not None:
        raise SolverOptionError("give --seed (one policy) or --seeds (one per seed), not both.")
    if args.ship:
        raise SolverOptionError(
            "--ship writes one shipped checkpoint; train the seeds first, then ship the best with --seed N --ship."
        )
    for name in ("eval_rollouts", "eval_phases"):
        if getattr(args, name) < 1:
            raise SolverOptionError(
                f"--{name.replace('_', '-')} must be a positive integer; got {getattr(args, name)}."
            )
    if not args.eval_noise >= 0:
        raise SolverOptionError(f"--eval-noise must be a non-negative number; got {args.eval_noise}.")
    eval_seed = _EVAL_SEED if args.eval_seed is None else args.eval_seed
    if eval_seed in seeds:
        raise SolverOptionError(
            f"--eval-seed {eval_seed} is one of the training seeds; the held-out rollouts need another seed."
        )
    try:
        check_execution(args.workers, args.scheduler)
    except DistributedError as exc:
        raise SolverOptionError(f"--workers / --scheduler: {exc}") from exc
    problem, keywords, options = _resolve_problem(args)
    make_problem(problem, keywords)  # a bad problem or keyword fails here, before any task is sent
    train = {k: v for k, v in (("iterations", args.iterations), ("batch_size", args.batch_size),
                               ("device", args.device), ("dtype", args.dtype), ("threads", args.threads))
             if v is not None}  # fmt: skip
    name = args.scenario or problem.replace(":", "_").replace(".", "_")
    out = Path(args.out or f"{name}-seeds")
    command = " ".join([prog] + [shlex.quote(a) for a in args_list])
    evaluation = {"rollouts": args.eval_rollouts, "phases": args.eval_phases, "noise_scale": args.eval_noise,
                  "seed": eval_seed}  # fmt: skip
    summary = train_seeds(
        problem, keywords, options, seeds, out, train=train, evaluation=evaluation, command=command,
        problem_call=_call_text(problem, keywords), workers=args.workers, scheduler=args.scheduler,
        progress=True if args.progress else False if args.no_progress else None,
    )  # fmt: skip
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
