"""One status table shared by every backend (in the spirit of acados and Drake's SolutionResult)."""

from __future__ import annotations

import enum

__all__ = ["Status"]


class Status(enum.Enum):
    """Outcome of a solve or of a controller call, the same for every backend.

    ``success`` is true only for outcomes whose answer can be used as it is:
    ``SOLVED``, ``SOLVED_INACCURATE`` (converged to a looser tolerance) and
    ``SOFT_FALLBACK`` (the hard problem was infeasible; the answer minimises an exact
    penalty of the constraint violation, which is reported beside it) and
    ``REAL_TIME_ITERATE`` (one QP solved about a plan that has not converged, the answer of a
    real-time iteration: usable, but not an optimum of the problem).
    """

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved-inaccurate"
    SOFT_FALLBACK = "soft-constraint fallback"
    INFEASIBLE = "infeasible"
    ITERATION_LIMIT = "iteration limit"
    TIME_LIMIT = "time limit"
    NUMERICAL_ERROR = "numerical error"
    INVALID_INPUT = "invalid input"
    SAFE_FALLBACK = "safe fallback"
    NOT_SOLVED = "not solved"
    # Appended last: codes are positions, and stored arrays of codes keep their meaning.
    REAL_TIME_ITERATE = "real-time iterate"

    success: bool  # whether the answer can be used as it is (set below)
    code: int  # a small integer, stable across runs, for compact arrays of statuses (set below)

    @classmethod
    def from_code(cls, code: int) -> Status:
        """Inverse of :attr:`code`."""
        return _BY_CODE[int(code)]

    def __str__(self) -> str:
        return self.value


_USABLE = frozenset({Status.SOLVED, Status.SOLVED_INACCURATE, Status.SOFT_FALLBACK, Status.REAL_TIME_ITERATE})
_BY_CODE = dict(enumerate(Status))
for _i, _status in _BY_CODE.items():
    # Plain attributes: read on every controller call of every rollout (a property hashing the
    # member into a set costs a Python-level Enum.__hash__ each time).
    _status.code = _i
    _status.success = _status in _USABLE
