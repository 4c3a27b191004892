"""Command line: ``ocp-toolbox`` (or ``python -m ocp_toolbox``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from ..errors import OCPToolboxError
from .arguments import add_cluster_arguments

__all__ = ["main", "build_parser"]


def _cmd_solvers(args: argparse.Namespace) -> int:
    from ..contract.registry import declared_solvers, make_problem

    ocp = make_problem(args.problem) if args.problem else None
    rows = []
    for name, cls in declared_solvers().items():
        if isinstance(cls, Exception):  # a broken plug-in is shown, not fatal
            rows.append((name, "broken", f"{type(cls).__name__}: {cls}"))
        elif not cls.is_available():
            rows.append((name, f"needs {', '.join(cls.requires)}", cls.description))
        elif ocp is None:
            rows.append((name, "available", cls.description))
        else:
            reason = cls.capabilities.refusal(name, ocp.features)
            rows.append((name, "takes it" if reason is None else "refuses", reason or cls.description))
    if ocp is not None:
        print(f"{ocp.describe()}\n")
    width = max(len(r[0]) for r in rows)
    state = max(len(r[1]) for r in rows)
    for name, status, text in rows:
        print(f"{name:<{width}}  {status:<{state}}  {text}")
    return 0


def _cmd_problems(args: argparse.Namespace) -> int:
    from ..contract.registry import available_problems, problem_factory

    rows = []
    for name in available_problems():
        factory = problem_factory(name)
        doc = (factory.__doc__ or "").strip().splitlines()
        rows.append((name, f"{factory.__module__}:{factory.__qualname__}", doc[0] if doc else ""))
    widths = [max((len(r[k]) for r in rows), default=0) for k in (0, 1)]
    for name, reference, text in rows:
        print(f"{name:<{widths[0]}}  {reference:<{widths[1]}}  {text}".rstrip())
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    import json

    from .bench import config_text, failed_cells, run_bench
    from .bench.report import success_summary, time_breakdown

    if args.print_config:
        print(config_text(args.config), end="")
        return 0
    if args.serial and (args.workers is not None or args.scheduler is not None):
        from ..errors import DistributedError

        raise DistributedError("give --serial, or --workers / --scheduler, not both.")
    # By default the rollouts use every core (a local Dask cluster; serially without the distributed extra).
    workers = args.workers if args.workers is not None or args.scheduler is not None or args.serial else "auto"
    rows = run_bench(
        args.config,
        out=args.out,
        progress=False if args.quiet else None,
        workers=workers,
        scheduler=args.scheduler,
    )
    files = sorted(p.name for p in Path(args.out).iterdir())
    try:
        data = json.loads((Path(args.out) / "metrics.json").read_text())
        meta = data["meta"]
        print("\n".join(time_breakdown(data["cells"], meta["time_breakdown"], markdown=False)))
        print()
        print("\n".join(success_summary(data["cells"])))
        print()
    except (OSError, ValueError, KeyError):  # the outputs are written; only the summary is missing
        pass
    print(f"wrote {args.out}/: {', '.join(files)} ({len(rows)} cells)")
    failed = failed_cells(rows)
    for line in failed:
        print(f"failed cell: {line}", file=sys.stderr)
    if failed:
        # The last line says what failed; the exit code says that something did.
        print(
            f"ocp-toolbox bench: {len(failed)} of {len(rows)} cells failed (see {args.out}/report.md)", file=sys.stderr
        )
        return 1
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    numbers = reproduce(
        args.out,
        paper=args.paper,
        retrain=args.retrain,
        iterations=args.iterations,
        seed=args.seed,
        progress=False if args.quiet else None,
    )
    figures = sorted(p.name for p in Path(args.out).glob("*.png"))
    print(f"wrote {args.out}/summary.md, numbers.json and {len(figures)} figures: {', '.join(figures) or 'none'}")
    failures = numbers.get("failures", [])
    if failures:
        for line in failures:
            print(f"failed: {line}", file=sys.stderr)
        print(f"ocp-toolbox reproduce: {len(failures)} part(s) failed (see {args.out}/summary.md)", file=sys.stderr)
        return 1
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .training import train_command

    # A learned backend's class declares its training command (training_command()); the lab runs it.
    return train_command(args.solver, args.args, prog=f"ocp-toolbox train {args.solver}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ocp-toolbox``; subcommands register themselves here."""
    parser = argparse.ArgumentParser(
        prog="ocp-toolbox", description="Optimal-control toolbox: solvers, training, benchmarks, paper reproduction."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("solvers", help="list the solver backends and whether they can be used here")
    p.add_argument(
        "--problem",
        default=None,
        metavar="NAME",
        help="a registered problem (see 'ocp-toolbox problems'): say which backends take it and, for the others, why",
    )
    p.set_defaults(func=_cmd_solvers)
    p = sub.add_parser("problems", help="list the registered problems (names for make_problem and configs)")
    p.set_defaults(func=_cmd_problems)

    p = sub.add_parser(
        "bench",
        help="run the comparative benchmark (the registered default without --config)",
        description="Run the comparative benchmark. Each cell's rollouts (untimed) run on a local Dask cluster of a "
        "worker process per core by default (serially with --serial, or without the distributed extra), or on "
        "--workers N / --scheduler ADDRESS; afterwards every cell's latency rollout (its call times) runs serially "
        "in this process, one cell at a time, threads pinned to one. The last lines say where the time went.",
    )
    p.add_argument(
        "--config",
        type=str,
        default=None,
        help="TOML config file or registered name (see --print-config for the default)",
    )
    p.add_argument("--out", type=str, default="bench-out", help="output folder, replaced whole at the end")
    add_cluster_arguments(
        p, "the cells' rollouts", otherwise="on every core (a local cluster) where the distributed extra is installed"
    )
    p.add_argument(
        "--serial",
        action="store_true",
        help="run every cell in this process, one after the other (by default the rollouts run on a local Dask "
        "cluster of a worker process per core, where the distributed extra is installed); call times are measured "
        "serially in this process either way",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar (by default one shows only on a terminal)")
    p.add_argument(
        "--print-config", action="store_true", help="print the config (default: the registered one) and exit"
    )
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("reproduce", help="rebuild a registered paper's experiments (figures and summary.md)")
    p.add_argument("--paper", type=str, default=None, help="which registered reproduction (default: the only one)")
    p.add_argument("--out", type=str, default="reproduce-out", help="output folder, replaced whole at the end")
    p.add_argument("--retrain", action="store_true", help="train the policies afresh instead of the shipped ones")
    p.add_argument("--iterations", type=int, default=None, help="training iterations with --retrain")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (and of training)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (by default one shows only on a terminal)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("train", help="train a learned backend, e.g. 'ocp-toolbox train fbsde --help'")
    p.add_argument("solver", help="name of a learned backend")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the backend's own training arguments")
    p.set_defaults(func=_cmd_train)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OCPToolboxError as exc:
        print(f"ocp-toolbox: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
