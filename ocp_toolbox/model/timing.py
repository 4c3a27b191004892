"""The time part of a problem: its sample grid, its phases (or none), its parameter table and the index maps.

A problem's time comes in one of two structures (see :mod:`ocp_toolbox.model.problem`): *phased*,
with phases of ``N`` samples, a reset between them and a parameter table of one row per phase
sample ``0..N`` (row ``N`` the phase end); or *time-invariant*, with no phases and a table of one
row or of one row per global sample (a *parameter trajectory*). :class:`TimeLayout` holds that
structure and answers, once per concept, the index questions every layer asks:

- where a plan posed at global sample ``k`` starts (:meth:`TimeLayout.plan_start`);
- which of the problem's distinct horizon rules it gets (:meth:`TimeLayout.horizon_offset`);
- which parameter row global sample ``k`` reads (:meth:`TimeLayout.sample_row`).

A *phase sample* ``i`` counts ``0..N`` inside one phase, ``N`` being the phase end before the
reset, and is the row ``i`` of a phased problem's table itself; a *global sample* ``k`` counts
from the start of a closed loop, so the global sample ``N`` is sample ``0`` of the next phase
(row ``0``), not the phase end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InvalidInputError, ProblemDefinitionError
from .layout import HorizonLayout, horizon_layout
from .validation import finite_array, parameter_table

__all__ = ["TimeGrid", "TimeLayout", "time_grid", "whole_samples", "in_samples"]


def whole_samples(seconds: float, dt: float) -> int | None:
    """The number of samples of ``dt`` in ``seconds``, or ``None`` where it is not a whole number (to 1e-9)."""
    samples = float(seconds) / float(dt)
    n = int(round(samples))
    return n if abs(samples - n) <= 1e-9 * max(1.0, abs(samples)) else None


def in_samples(seconds: float, dt: float) -> str:
    """How ``seconds`` reads in samples of ``dt``, for messages: ``"2 s is 40 samples at dt 0.05 s"``."""
    n = whole_samples(seconds, dt)
    count = f"{n} samples" if n is not None else f"{float(seconds) / float(dt):.6g} samples (not a whole number)"
    return f"{float(seconds):g} s is {count} at dt {float(dt):g} s"


@dataclass(frozen=True)
class TimeGrid:
    """The checked sample grid: ``dt``, the sample count ``N`` and which structure it is."""

    dt: float
    N: int
    time_invariant: bool
    duration: float


def time_grid(dt: Any, phase_duration: Any, horizon: Any) -> TimeGrid:
    """Check ``OCP``'s ``dt``, ``phase_duration`` and ``horizon`` keywords; return the grid they define.

    Raises
    ------
    ProblemDefinitionError
        On a non-positive ``dt``, both or neither of ``phase_duration`` and ``horizon``, or a
        duration that is not a whole number of samples.
    """
    step = float(finite_array(dt, "dt"))
    if not step > 0:
        raise ProblemDefinitionError(f"dt must be positive; got {dt}.")
    if phase_duration is None and horizon is None:
        raise ProblemDefinitionError(
            "give phase_duration= (seconds per phase, for a problem with phases and resets such as walking) "
            "or, for a time-invariant problem, phase_duration=None and horizon= (its default horizon in seconds)."
        )
    if phase_duration is not None and horizon is not None:
        raise ProblemDefinitionError(
            "horizon= is for time-invariant problems (phase_duration=None); a phased problem's default horizon is "
            "one phase. Drop horizon= and give the solver horizon= in samples, or set phase_duration=None."
        )
    time_invariant = phase_duration is None
    what = "horizon" if time_invariant else "phase_duration"
    duration = float(finite_array(horizon if time_invariant else phase_duration, what))
    samples = duration / step
    N = whole_samples(duration, step) or 0
    if N < 1:
        raise ProblemDefinitionError(
            f"{what} {duration} s is not a whole number of samples of dt = {step} s "
            f"({samples:.6g} samples); choose dt so that {what} / dt is an integer, "
            f"e.g. dt = {duration / max(1, round(samples)):.6g}."
        )
    return TimeGrid(step, N, time_invariant, duration)


@dataclass(frozen=True)
class TimeLayout:
    """A problem's time structure and parameter table, and the index maps on them.

    Parameters
    ----------
    grid : TimeGrid
        The checked sample grid (:func:`time_grid`).
    n_params : int
        Number of parameter symbols.
    table : array_like or None
        The ``parameter_values`` the problem was given (ignored without parameters).
    name : str
        The problem's name, for messages.

    Raises
    ------
    ProblemDefinitionError
        On a table of the wrong shape or with non-finite entries.
    """

    grid: TimeGrid
    n_params: int
    table: Any = field(repr=False)
    name: str = "ocp"

    def __post_init__(self) -> None:
        # One row per phase sample 0..N with phases; a time-invariant table's rows are set by the table itself.
        rows = None if self.grid.time_invariant else self.grid.N + 1
        given = None if self.n_params == 0 else self.table
        error = ProblemDefinitionError
        checked = parameter_table(given, rows, self.n_params, self.grid.time_invariant, self.name, error)
        object.__setattr__(self, "table", checked)
        # The index maps run at every controller call: their rule is fixed here (the layout never changes).
        trajectory = self.grid.time_invariant and checked.shape[0] > 1
        object.__setattr__(self, "_last_row", int(checked.shape[0]) - 1 if trajectory else -1)
        object.__setattr__(self, "_offsets", 1 if self.grid.time_invariant else self.grid.N)

    # ------------------------------------------------------------------ the structure
    @property
    def parameter_values(self) -> np.ndarray:
        """The read-only ``(n_rows, np)`` parameter table."""
        return self.table

    @property
    def n_rows(self) -> int:
        """Rows of the parameter table (``N + 1`` with phases; one or the trajectory's ``K`` without)."""
        return int(self.table.shape[0])

    @property
    def end_row(self) -> int:
        """Parameter row of the terminal cost and reset at a phase end (``N``; ``0`` for a time-invariant problem)."""
        return 0 if self.grid.time_invariant else self.grid.N

    @property
    def parameter_trajectory(self) -> bool:
        """A time-invariant table of more than one row: row ``k`` is global sample ``k``'s (the last held past it)."""
        return self.grid.time_invariant and self.n_rows > 1

    @property
    def n_offsets(self) -> int:
        """Distinct horizon rules (:meth:`horizon_offset`): ``N`` with phases, else one, or one per trajectory row."""
        if self.parameter_trajectory:
            return self.n_rows
        return 1 if self.grid.time_invariant else self.grid.N

    # ------------------------------------------------------------------ the index maps
    def plan_start(self, k: int) -> int:
        """The start sample of a plan posed at global sample ``k`` (what ``Solution.start_sample`` holds).

        ``k % N`` (the phase sample) for a phased problem and for a time-invariant one with one
        parameter row (its horizon rule ignores it, but a warm start is shifted by it);
        ``min(k, K - 1)`` with a parameter trajectory of ``K`` rows.
        """
        if self._last_row >= 0:
            return min(int(k), self._last_row)
        return int(k) % self.grid.N

    def horizon_offset(self, k: int) -> int:
        """Which of the :attr:`n_offsets` horizon rules a plan from global sample ``k`` gets, ``0..n_offsets - 1``.

        ``k % N`` for a phased problem (where its phase ends and resets fall); ``0`` for a
        time-invariant one with one parameter row (every horizon is alike); ``min(k, K - 1)``
        with a parameter trajectory of ``K`` rows (the rows a horizon reads move with ``k``).
        Backends that keep one set-up solver per rule key it by this; it is also the
        :attr:`~ocp_toolbox.model.layout.HorizonLayout.start_sample` of the rule.
        """
        if self._last_row >= 0:
            return min(int(k), self._last_row)
        return int(k) % self._offsets

    def sample_row(self, k: int) -> int:
        """The parameter row global sample ``k`` reads (its state, after any reset, and its step).

        ``k % N`` with phases (a global sample ``N`` is sample ``0`` of the next phase, row ``0``;
        the phase end's row ``N`` is :attr:`end_row`); ``min(k, K - 1)`` for a time-invariant
        problem with ``K`` rows (``0`` with one).
        """
        if self.grid.time_invariant:
            return min(int(k), self.n_rows - 1)
        return int(k) % self.grid.N

    def parameter(self, sample: int) -> np.ndarray:
        """The parameter vector at a phase sample ``0..N`` (``N`` the phase end), or a time-invariant global sample."""
        return self.table[self.sample_row(sample) if self.grid.time_invariant else int(sample)]

    def horizon_layout(self, start_sample: int, horizon: int) -> HorizonLayout:
        """The horizon rule of ``horizon`` steps from global sample ``start_sample`` (computed, not cached)."""
        rows = self.n_rows if self.parameter_trajectory else 1
        start = self.horizon_offset(start_sample)
        return horizon_layout(self.grid.N, self.grid.time_invariant, start, int(horizon), rows)

    # ------------------------------------------------------------------ other tables
    def check(self, table: Any = None) -> np.ndarray:
        """Validate a parameter table for this problem (see :meth:`ocp_toolbox.OCP.check_parameter_values`).

        Raises
        ------
        InvalidInputError
            On a wrong shape or non-finite entries, saying which shape is expected.
        """
        if table is None:
            return self.table
        if (
            isinstance(table, np.ndarray)
            and not table.flags.writeable
            and table.dtype == np.float64
            and table.shape == self.table.shape
            and np.isfinite(table).all()
        ):
            return table
        rows = self.n_rows
        return parameter_table(table, rows, self.n_params, self.grid.time_invariant, self.name, InvalidInputError)
