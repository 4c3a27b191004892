"""Compare two results files (a bench's ``metrics.json``, a reproduction's ``numbers.json``), timings aside.

What a refactoring that promises "numbers unchanged" is checked with: run the command on the code
before and after (e.g. ``PYTHONPATH=/path/to/old/checkout python -m ocp_toolbox bench --serial
--out before``), then::

    python benchmarks/diff_results.py before/metrics.json after/metrics.json

Every leaf value is compared exactly, except under keys that name a time (``time``, ``seconds``,
``wall``, ``call_time``, ``latency``, ...) or the machine (``python``, ``execution``), and those
named by ``--skip`` (e.g. ``--skip fig6``: the reproduction's computation-time figure); the
differing leaves are printed with their path, then the count. Exit status 1 when any differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from typing import Any

#: Substrings of the keys whose values are timings or describe the machine, not results.
TIMING_KEYS = ("time", "seconds", "speed", "wall", "call_time", "latency", "python", "execution", "elapsed", "setup")


def leaves(obj: Any, path: str = "", skip: tuple[str, ...] = TIMING_KEYS) -> Iterator[tuple[str, Any]]:
    """``(path, value)`` of every leaf of a JSON document, skipping keys that contain a word of ``skip``."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            if not any(word in str(key).lower() for word in skip):
                yield from leaves(value, f"{path}.{key}", skip)
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            yield from leaves(value, f"{path}[{i}]", skip)
    else:
        yield path, obj


def main(argv: list[str] | None = None) -> int:
    """Print the differing leaves of two results files; return 1 when any differs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after")
    parser.add_argument("--most", type=int, default=40, help="differing leaves to print (default 40)")
    parser.add_argument("--skip", action="append", default=[], help="also skip keys containing this (repeatable)")
    args = parser.parse_args(argv)
    skip = TIMING_KEYS + tuple(word.lower() for word in args.skip)
    with open(args.before) as f:
        old = dict(leaves(json.load(f), skip=skip))
    with open(args.after) as f:
        new = dict(leaves(json.load(f), skip=skip))
    absent = "<absent>"
    differ = [k for k in sorted(set(old) | set(new)) if old.get(k, absent) != new.get(k, absent)]
    for key in differ[: args.most]:
        print(f"{key}: {old.get(key, absent)!r} -> {new.get(key, absent)!r}")
    print(f"{len(old)} / {len(new)} non-timing values; {len(differ)} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
