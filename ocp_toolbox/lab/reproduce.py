"""``ocp-toolbox reproduce``: run a registered paper reproduction.

A problem package registers its paper's experiments as an ``ocp_toolbox.reproductions``
entry point: a function ``reproduce(out, retrain=False, iterations=None, seed=0,
progress=None) -> dict`` that writes figures, ``summary.md`` and ``numbers.json`` to ``out``
and returns the numbers (a ``"failures"`` entry lists the parts that could not be done;
the command then exits non-zero). :class:`Reproduction` is the bookkeeping such a function
builds on: figures, claim rows, numbers, notes, failures, and an output folder written
whole or not at all.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..contract import plugins
from ..errors import ConfigError, OCPToolboxError
from .files import atomic_folder

__all__ = ["Reproduction", "available_reproductions", "reproduction", "reproduce"]


class Reproduction:
    """A paper's experiments: each step adds figures, claim rows and numbers; a failed step is noted, not fatal.

    Subclasses define :meth:`steps` (``(label, callable)`` pairs) and :meth:`header` (the
    lines above the claim table of ``summary.md``); :meth:`run` does the rest.

    Attributes
    ----------
    figures : dict of file name -> matplotlib Figure
    claims : list of (paper's claim, paper's figure, measured here, figure file)
    numbers : dict
        Written to ``numbers.json``.
    notes, failures : list of str
        Notes end ``summary.md``; every failure is also a note.
    """

    def __init__(self) -> None:
        self.figures: dict[str, Any] = {}
        self.claims: list[tuple[str, str, str, str]] = []
        self.numbers: dict[str, Any] = {}
        self.notes: list[str] = []
        self.failures: list[str] = []

    def fail(self, what: str) -> None:
        """Record a part of the job that could not be done (a note in summary.md; the command exits non-zero)."""
        self.failures.append(what)
        self.notes.append(what)

    def steps(self) -> list[tuple[str, Callable[[], None]]]:
        """The experiments in order, as ``(label, callable)``."""
        raise NotImplementedError

    def header(self, seconds: float) -> list[str]:
        """Lines of ``summary.md`` above the claim table."""
        return ["# Reproduction", "", f"Measured in {seconds:.0f} s.", ""]

    def summary(self, seconds: float) -> str:
        """``summary.md``: the header, one row per claim beside what was measured, then the notes."""
        lines = self.header(seconds) + [
            "| paper's claim | paper's figure | measured here | figure |",
            "| --- | --- | --- | --- |",
        ]
        lines += [f"| {a} | {b} | {c} | [{d}]({d}) |" for a, b, c, d in self.claims]
        if self.notes:
            lines += ["", "Notes:", ""] + [f"- {n}" for n in self.notes]
        lines += ["", "All numbers are also in `numbers.json`.", ""]
        return "\n".join(lines)

    def run(self, out: str | Path, progress: bool | str | None = None) -> dict[str, Any]:
        """Run every step, then write the figures, ``summary.md`` and ``numbers.json`` to ``out`` (atomically).

        Parameters
        ----------
        out : path
            Output folder; replaced whole at the end.
        progress : bool, "auto" or None
            A bar over the steps: ``None``/``"auto"`` only on a terminal, ``True`` always, ``False`` never.

        Returns
        -------
        dict
            The numbers; a ``"failures"`` entry lists what could not be done.
        """
        from ..progress import progress_bar

        t0 = time.perf_counter()
        for label, step in progress_bar(self.steps(), desc="reproduce", unit="figure", progress=progress):
            try:
                step()
            except OCPToolboxError as exc:
                self.fail(f"{label} could not be made: {type(exc).__name__}: {exc}")
            except Exception as exc:  # report, go on with the other steps
                self.fail(f"{label} failed: {type(exc).__name__}: {exc} ({traceback.format_exc(limit=2)!r})")
        seconds = time.perf_counter() - t0
        if self.failures:
            self.numbers["failures"] = list(self.failures)

        def fill(folder: Path) -> None:
            for name, fig in self.figures.items():
                fig.savefig(folder / name, dpi=110)
            (folder / "numbers.json").write_text(json.dumps(self.numbers, indent=1))
            (folder / "summary.md").write_text(self.summary(seconds))

        atomic_folder(Path(out), fill)
        return self.numbers


def available_reproductions() -> list[str]:
    """Names of the registered reproductions (entry points ``ocp_toolbox.reproductions``), sorted."""
    return plugins.names(plugins.REPRODUCTIONS)


def reproduction(paper: str | None = None) -> Callable[..., dict[str, Any]]:
    """The ``reproduce`` function registered as ``paper`` (or a ``module:function``); the only one when ``None``.

    Raises
    ------
    ConfigError
        If none is registered, ``paper`` is unknown, or ``paper`` is ``None`` and several are.
    """
    names = available_reproductions()
    if paper is None:
        if len(names) != 1:
            raise ConfigError(
                f"{'no reproduction is registered' if not names else 'several reproductions are registered'} "
                f"(entry points {plugins.REPRODUCTIONS!r}: {', '.join(names) or 'none'}); "
                "choose one with --paper NAME, or install the package that provides one."
            )
        paper = names[0]
    fn = plugins.find(plugins.REPRODUCTIONS, paper, "reproduction", ConfigError)
    if not callable(fn):
        raise ConfigError(f"reproduction {paper!r} is a {type(fn).__name__}, not a function; register reproduce().")
    return fn


def reproduce(
    out: str | Path = "reproduce-out",
    paper: str | None = None,
    retrain: bool = False,
    iterations: int | None = None,
    seed: int = 0,
    progress: bool | str | None = None,
) -> dict[str, Any]:
    """Run the registered reproduction ``paper`` (the only one by default) into ``out``.

    Parameters
    ----------
    out : path
        Output folder, replaced whole at the end.
    paper : str, optional
        A name from :func:`available_reproductions` or ``module:function``.
    retrain : bool
        Train learned policies afresh instead of loading shipped checkpoints.
    iterations : int, optional
        Training iterations with ``retrain``.
    seed : int
        Seed of the simulated noise (and of training).
    progress : bool, "auto" or None
        A bar over the steps: ``None``/``"auto"`` only on a terminal.

    Returns
    -------
    dict
        The measured numbers; a ``"failures"`` entry lists the parts that could not be done.
    """
    return reproduction(paper)(out, retrain=retrain, iterations=iterations, seed=seed, progress=progress)
