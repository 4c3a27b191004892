"""Command-line options shared by the lab's commands and by backends' training commands."""

from __future__ import annotations

from typing import Any

__all__ = ["add_cluster_arguments"]


def add_cluster_arguments(parser: Any, what: str, prefix: str = "", otherwise: str = "serially") -> None:
    """Add the mutually exclusive ``--workers N`` (alias ``--jobs``) and ``--scheduler ADDRESS`` options.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    what : str
        What runs on the cluster, for the help texts (e.g. "the cells").
    prefix : str
        Text the help texts start with (e.g. "with --seeds: ").
    otherwise : str
        Where they run without either option, for the help text.
    """
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        "--jobs",
        dest="workers",
        type=int,
        default=None,
        metavar="N",
        help=f"{prefix}run {what} on a local Dask cluster of N worker processes (same results as a serial run; "
        "--jobs is the old name); needs the distributed extra",
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help=f"{prefix}run {what} on the running Dask cluster of this scheduler (tcp://host:port; started with "
        f"'dask scheduler' and joined by 'dask worker ADDRESS'); without --workers and --scheduler: {otherwise}",
    )
