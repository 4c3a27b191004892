"""Command line: ``ocp-toolbox`` (or ``python -m ocp_toolbox``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .errors import OCPToolboxError

__all__ = ["main", "build_parser"]


def _cmd_solvers(args: argparse.Namespace) -> int:
    from .registry import _load, _targets, available_solvers

    available = set(available_solvers())
    rows = []
    for name in sorted(_targets()):
        try:
            cls = _load(name, _targets()[name])
        except Exception as exc:  # a broken plug-in is shown, not fatal
            rows.append((name, "broken", str(exc)))
            continue
        if cls is None:
            continue
        state = "available" if name in available else f"needs {', '.join(cls.requires)}"
        rows.append((name, state, cls.description))
    width = max(len(r[0]) for r in rows)
    for name, state, text in rows:
        print(f"{name:<{width}}  {state:<10}  {text}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ocp-toolbox``; subcommands register themselves here."""
    parser = argparse.ArgumentParser(
        prog="ocp-toolbox", description="Optimal-control toolbox: solvers, training, benchmarks, paper reproduction."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("solvers", help="list the solver backends and whether they can be used here")
    p.set_defaults(func=_cmd_solvers)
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
