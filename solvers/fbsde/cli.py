"""The FBSDE training command (``ocp-toolbox train fbsde ...``): the backend's arguments and one training.

:class:`FBSDETraining` is this backend's plug-in point for the lab's ``train`` command
(:meth:`FBSDESolver.training_command <solvers.fbsde.solver.FBSDESolver.training_command>`):
:func:`add_arguments` declares the arguments, :meth:`FBSDETraining.run` trains one policy and
saves its checkpoint (``--ship``: into the shipped checkpoints, recorded by
:func:`~solvers.fbsde.pretrained.record_checkpoint`), and :meth:`FBSDETraining.train_one`
trains one seed of the lab's ``--seeds`` sweep, which the lab runs serially or on Dask
(:mod:`ocp_toolbox.lab.training`). :func:`train_cli` (``python -m solvers.fbsde``) is the
single training on its own, without the sweep.

Examples
--------
Train the paper's default scenario and write a checkpoint::

    ocp-toolbox train fbsde --problem lipm --seed 0 --out lipm.npz
    ocp-toolbox train fbsde --problem lipm --kw cop_limit=0.15 --kw v_min=1.0 --out lipm_vmin.npz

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
import shlex
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ocp_toolbox.contract import plugins
from ocp_toolbox.contract.registry import available_problems, problem_factory, solver_class
from ocp_toolbox.contract.registry import make_problem as _make_problem
from ocp_toolbox.errors import OCPToolboxError, SolverOptionError
from ocp_toolbox.model.problem import OCP

from .pretrained import CHECKPOINT_DIR, record_checkpoint

__all__ = [
    "FBSDETraining",
    "TRAINING",
    "train_cli",
    "build_parser",
    "add_arguments",
    "SCENARIOS",
    "scenarios",
    "make_problem",
]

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


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Declare the backend's training arguments on ``p`` (the lab adds ``--seeds`` and the cluster's)."""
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


def build_parser(prog: str = "python -m solvers.fbsde") -> argparse.ArgumentParser:
    """The arguments of :func:`train_cli`: one training (the sweep's are the lab's, ``ocp-toolbox train fbsde``)."""
    p = argparse.ArgumentParser(
        prog=prog,
        description="Train the deep FBSDE policy for a problem and save a checkpoint (one policy per seed on a "
        "cluster: ocp-toolbox train fbsde --seeds).",
    )
    add_arguments(p)
    return p


def train_cli(argv: Sequence[str] | None = None, prog: str = "python -m solvers.fbsde") -> int:
    """Train one FBSDE policy from the command line; returns the exit status (2 for bad arguments).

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
        return TRAINING.run(args, args_list, prog)
    except OCPToolboxError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def _train_keywords(args: argparse.Namespace) -> dict[str, Any]:
    """The keywords of :meth:`FBSDESolver.train` the arguments give (those given only)."""
    given = (("iterations", args.iterations), ("batch_size", args.batch_size), ("device", args.device),
             ("dtype", args.dtype), ("threads", args.threads))  # fmt: skip
    return {k: v for k, v in given if v is not None}


class FBSDETraining:
    """The ``fbsde`` backend's training command, as the lab's ``train`` command takes it (its plug-in point)."""

    add_arguments = staticmethod(add_arguments)

    def run(self, args: argparse.Namespace, args_list: list[str], prog: str) -> int:
        """Train one policy (``--seed``, default 0), save its checkpoint, print what it did; the exit status."""
        seed = 0 if args.seed is None else args.seed
        problem, keywords, options = _resolve_problem(args)
        ocp = make_problem(problem, keywords)
        solver = _solver(ocp, options)
        progress = True if args.progress else False if args.no_progress else None
        history = solver.train(seed=seed, progress=progress, **_train_keywords(args))
        name = _name(args, problem)
        out = CHECKPOINT_DIR / f"{name}.npz" if args.ship else Path(args.out or f"{name}.npz")
        command = " ".join([prog] + [shlex.quote(a) for a in args_list])
        path = solver.save(out, command=command, problem_call=_call_text(problem, keywords))
        info = solver.training_info
        print(
            f"trained {info['iterations']} iterations in {info['wall_time_s']:.1f} s "
            f"({info['device']}, {info['dtype']}, {info['torch_threads']} threads); final batch cost "
            f"{history['cost'][-1]:.4f}; saved {path}"
        )
        _print_report(solver.training_report)
        if args.ship:
            default = scenarios()[args.scenario].default if args.scenario else True
            record_checkpoint(
                {
                    "scenario": name,
                    "file": path.name,
                    "problem": _call_text(problem, keywords),
                    "fingerprint": ocp.fingerprint(),
                    "command": command,
                    "seed": seed,
                    "loss": solver.options.objective.loss,
                    "default": default,
                    "iterations": info["iterations"],
                    "wall_time_s": round(info["wall_time_s"], 1),
                    "torch_threads": info["torch_threads"],
                },
                CHECKPOINT_DIR,
            )
        return 0

    def sweep(self, args: argparse.Namespace) -> dict[str, Any]:
        """Check the arguments of a ``--seeds`` sweep; the spec every seed's task trains from (picklable)."""
        if args.ship:
            raise SolverOptionError(
                "--ship writes one shipped checkpoint; train the seeds first, then ship the best with --seed N --ship."
            )
        problem, keywords, options = _resolve_problem(args)
        make_problem(problem, keywords)  # a bad problem or keyword fails here, before any task is sent
        return {"problem": problem, "keywords": keywords, "options": options, "train": _train_keywords(args),
                "name": _name(args, problem), "problem_call": _call_text(problem, keywords)}  # fmt: skip

    def train_one(self, spec: dict[str, Any], seed: int, command: str) -> tuple[OCP, Any, dict[str, Any]]:
        """Train seed ``seed``'s policy from a :meth:`sweep` spec (on a worker): the problem, solver, history."""
        ocp = make_problem(spec["problem"], spec["keywords"])
        solver = _solver(ocp, spec["options"])
        history = solver.train(seed=seed, progress=False, **spec["train"])
        return ocp, solver, history


#: The instance :meth:`FBSDESolver.training_command` hands the lab.
TRAINING = FBSDETraining()


def _solver(ocp: OCP, options: dict[str, Any]) -> Any:
    """This backend's solver, found by its registered name (the solver module reaches this one, not back)."""
    return solver_class(_SOLVER)(ocp, **options)


def _name(args: argparse.Namespace, problem: str) -> str:
    """The scenario's name, or the problem's made file-safe: the default output's name."""
    return args.scenario or problem.replace(":", "_").replace(".", "_")


def _print_report(rep: dict[str, Any]) -> None:
    if rep:
        print(
            f"report: held-out noisy cost {rep['policy_cost_mean']:.5g} (V(x0) {rep['value_mean']:.5g}, "
            f"{100 * rep['value_error']:+.2f}%); noiseless {rep['cost_ratio']:.4g}x the "
            f"{rep['reference_solver'] or 'no'} reference on {rep['reference_starts']} held-out starts; "
            f"worst violation {rep['worst_violation']:.3g}"
            + ("; POOR: " + "; ".join(rep["warnings"]) if rep["far"] else "")
        )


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
