"""Training entry point of the FBSDE backend (``ocp-toolbox train fbsde ...``).

Examples
--------
Train the paper's default scenario and write a checkpoint::

    python -m solvers.fbsde --problem lipm --seed 0 --out lipm.npz
    python -m solvers.fbsde --problem lipm --kw cop_limit=0.15 --kw v_min=1.0 --out lipm_vmin.npz

Re-make a shipped checkpoint (written to ``solvers/fbsde/checkpoints`` and recorded in its index)::

    python -m solvers.fbsde --scenario lipm-box0.075 --ship

Problems are found by name through :func:`ocp_toolbox.make_problem` (or as ``module:function``);
scenarios through the ``ocp_toolbox.scenarios`` entry points (:func:`ocp_toolbox.plugins.scenarios`),
which problem packages register: this module names neither.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shlex
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ocp_toolbox import plugins
from ocp_toolbox.errors import OCPToolboxError, SolverOptionError
from ocp_toolbox.problem import OCP
from ocp_toolbox.registry import available_problems, problem_factory
from ocp_toolbox.registry import make_problem as _make_problem

from .pretrained import CHECKPOINT_DIR

__all__ = ["train_cli", "build_parser", "SCENARIOS", "scenarios", "make_problem"]

_SOLVER = "fbsde"  # this backend's registry name: the scenarios it trains are those registered for it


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
    p.add_argument("--iterations", type=int, default=None, help="training iterations (default: the option, 600)")
    p.add_argument("--batch-size", type=int, default=None, help="rollouts per iteration (default 256)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, starts and noise (default 0)")
    p.add_argument("--device", default=None, help="cpu or cuda (default cpu)")
    p.add_argument("--dtype", default=None, choices=["float64", "float32"], help="training dtype (default float64)")
    p.add_argument("--threads", type=int, default=None, help="torch threads during training")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="any FBSDESolver option")
    p.add_argument("--out", default=None, help="checkpoint path (.npz); default <scenario or problem>.npz")
    p.add_argument(
        "--ship", action="store_true", help="write into the package's checkpoints/ and record it in index.json"
    )
    bar = p.add_mutually_exclusive_group()
    bar.add_argument("--progress", action="store_true", help="a tqdm bar even when stderr is no terminal")
    bar.add_argument("--no-progress", action="store_true", help="no tqdm bar (default: one only on a terminal)")
    return p


def _record(entry: dict[str, Any], directory: Path) -> None:
    """Add or replace ``entry`` in ``directory/index.json``, under a lock and written atomically."""
    index_path = directory / "index.json"
    with open(directory / ".index.lock", "w") as lock:
        try:  # concurrent --ship runs must not lose each other's entries
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        index = {"checkpoints": []}
        if index_path.is_file():
            index = json.loads(index_path.read_text())
        index["checkpoints"] = [e for e in index["checkpoints"] if e["scenario"] != entry["scenario"]] + [entry]
        index["checkpoints"].sort(key=lambda e: e["scenario"])
        tmp = index_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, index_path)


def train_cli(argv: Sequence[str] | None = None, prog: str = "ocp-toolbox train fbsde") -> int:
    """Train an FBSDE policy from the command line; returns the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments (default ``sys.argv[1:]``); see :func:`build_parser`.
    prog : str
        Program name shown in help and recorded in the checkpoint's command.
    """
    from .solver import FBSDESolver  # here: the package imports this module before the solver

    args_list = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(args_list)
    try:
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
        options = {**extra, **_pairs(args.option, "--option")}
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
        if args.ship:
            _record(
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
