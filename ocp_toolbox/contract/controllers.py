"""Feedback policies: the :class:`Controller` interface, and the one receding-horizon controller.

A controller is called as ``u = ctrl(x, k)``: ``x`` one state ``(nx,)`` or a batch ``(B, nx)``,
``k`` the global sample index; after each call :attr:`Controller.last_status` holds one
:class:`~ocp_toolbox.contract.status.Status` per row. :meth:`Controller.reset` starts a new
rollout. A learned policy offers the same call, so it drops in wherever a solver's controller
does.

:class:`RecedingHorizonController` is the controller of every backend that re-solves its problem
at every call. The backend supplies only how to plan from a state and a warm start
(:meth:`~ocp_toolbox.contract.solver.Solver.control_plan`); the controller keeps one warm start
and one plan per row of a batch and applies the one fallback rule: when a plan is not usable, the
last good plan's next control (clipped to the box) while that plan lasts, else the safe control,
reported ``Status.SAFE_FALLBACK``; it never hands out a NaN.
"""

from __future__ import annotations

import abc
import copy
import logging
import math
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from ..errors import InvalidInputError
from ..model.problem import OCP
from .options import SolverOptions
from .solution import safe_control
from .status import Status

__all__ = ["Controller", "RecedingHorizonController", "ControlPlan", "ConstantController"]

logger = logging.getLogger("ocp_toolbox")


class ControlPlan(NamedTuple):
    """One re-solve of a receding-horizon controller, from one state.

    A backend's :meth:`~ocp_toolbox.contract.solver.Solver.control_plan` returns one, or a plain
    tuple in the same field order (a hot path saves the named tuple's construction, ~0.2 us).

    Attributes
    ----------
    u : ndarray, shape (H, nu), or None
        The plan's controls from the current sample on, finite, when the plan is usable (its status
        a success); ``None`` otherwise: the controller then falls back, and never checks again.
    status : Status
        The solve's status (a soft answer is ``SOFT_FALLBACK``, a failed one not a success).
    stats : dict
        The shared keys of :data:`~ocp_toolbox.contract.solution.STATS_KEYS` and the backend's own.
    warm_start : object
        What the next call from this row starts from (handed back as ``warm_start``).
    """

    u: np.ndarray | None
    status: Status
    stats: dict[str, Any]
    warm_start: Any = None

    @classmethod
    def of(cls, sol: Any) -> ControlPlan:
        """The plan of a checked :class:`~ocp_toolbox.contract.solution.Solution`: its controls where it is usable."""
        usable = sol.status.success and sol.u.shape[0] > 0
        return cls(sol.u if usable else None, sol.status, sol.stats, sol.warm_start)


class Controller(abc.ABC):
    """A feedback policy ``u = ctrl(x, k)``.

    ``x`` is ``(nx,)`` or a batch ``(B, nx)``; ``k`` is the global sample index (phase
    ``k // N``, sample ``k % N``). The answer has shape ``(nu,)`` or ``(B, nu)``. After a
    call, :attr:`last_status` holds one :class:`Status` per row.
    """

    ocp: OCP
    last_status: tuple[Status, ...] = ()
    #: Where :meth:`log_fallback` writes (a child of the ``ocp_toolbox`` logger).
    logger: ClassVar[logging.Logger] = logger

    def reset(self) -> None:  # noqa: B027 - stateless controllers need nothing
        """Forget any state kept between calls (warm starts, hidden states). Call before a rollout."""

    def fresh(self) -> Controller:
        """An independent controller of the same policy for another rollout, already :meth:`reset`.

        It shares the solver and the problem (``self.solver`` and ``self.ocp`` where the controller
        has them), so their compiled workspaces are built once; everything else is copied, so no
        state of one rollout reaches another (:func:`~ocp_toolbox.simulate` with ``batched=False``
        gives each rollout one). A deep copy, not a shallow one, is the default because a
        controller may keep its per-rollout state in objects of its own (a policy evaluator's
        buffers) that :meth:`reset` only rewinds; the solver and the problem are left out of it
        because they hold CasADi objects that cannot be copied. A controller that knows which of
        its attributes are per-rollout state overrides this with something cheaper.

        Returns
        -------
        Controller
            A controller of the same type, not yet called.

        Raises
        ------
        TypeError
            Where an attribute other than the solver and the problem cannot be copied; the
            message says to override :meth:`fresh`.
        """
        shared = (getattr(self, name, None) for name in ("solver", "ocp"))
        memo: dict[int, Any] = {id(obj): obj for obj in shared if obj is not None}
        try:
            twin = copy.deepcopy(self, memo)
        except TypeError as exc:  # a CasADi or other extension object held outside the solver and the problem
            raise TypeError(
                f"{type(self).__name__} cannot be copied for another rollout ({exc}); give it a fresh() method "
                "that builds an independent controller."
            ) from exc
        twin.reset()
        return twin

    @abc.abstractmethod
    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for state(s) ``x`` at global sample ``k``."""

    def _log(self) -> logging.Logger:
        return type(self).logger

    def log_fallback(self, taken: Status, cause: Any, k: int, detail: str = "") -> None:
        """Log that a call answered with a fallback instead of a solved plan.

        The first time per controller for each pair ``(taken, cause)`` the message goes out
        at WARNING for a safe fallback (``Status.SAFE_FALLBACK``, or a safe control for an
        invalid state) and at INFO for a soft-constraint fallback; later ones at DEBUG, so a
        closed loop that keeps falling back does not flood the log.

        Parameters
        ----------
        taken : Status
            What the call reported (``SOFT_FALLBACK``, ``SAFE_FALLBACK``, ``INVALID_INPUT``, ...).
        cause : Status or str
            Why (the failed solve's status, for instance).
        k : int
            Global sample index of the call.
        detail : str
            What was applied instead, or other context.
        """
        seen: set[tuple[Any, Any]] = self.__dict__.setdefault("_fallbacks_logged", set())
        key = (taken, cause)
        if key in seen:
            level = logging.DEBUG
        else:
            seen.add(key)
            level = logging.INFO if taken is Status.SOFT_FALLBACK else logging.WARNING
        log = self._log()
        if not log.isEnabledFor(level):
            return
        who = getattr(getattr(self, "solver", None), "name", type(self).__name__)
        more = "" if level == logging.DEBUG else " (later ones of this kind are logged at DEBUG)"
        log.log(level, "%s controller: %s at sample %d (%s)%s%s", who, taken, int(k), cause, detail, more)


class ReSolving(Protocol):
    """What :class:`RecedingHorizonController` needs of a solver (every :class:`~ocp_toolbox.Solver` has it)."""

    name: str
    ocp: OCP
    options: SolverOptions
    logger: logging.Logger

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ControlPlan:
        """Plan from one finite state at global sample ``k`` (a ControlPlan, or a tuple in its field order)."""


class RecedingHorizonController(Controller):
    """Receding-horizon feedback from any solver: re-solve from the measured state, apply the first control.

    Each row of a batch is answered on its own: the controller asks the solver for a
    :class:`ControlPlan` (:meth:`Solver.control_plan`) with the row's warm start from its previous
    call (none when the solver's option ``warm_start`` is off, or when that call failed). A usable
    plan (its controls given: a success status, finite) is applied and kept; otherwise the row
    gets the kept plan's next control, clipped to the control box, while the kept plan lasts,
    else :func:`~ocp_toolbox.contract.solution.safe_control`, reported ``Status.SAFE_FALLBACK``
    and logged (see :meth:`Controller.log_fallback`) on the solver's logger. A soft-constraint
    answer is applied, reported ``SOFT_FALLBACK`` and logged. A row whose state is not finite
    gets the same fallback, reported ``Status.INVALID_INPUT``.

    """

    def __init__(self, solver: ReSolving) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        self.keep_warm_start = bool(solver.options.warm_start)
        self._control_plan = solver.control_plan
        self._safe = safe_control(solver.ocp)
        self._lb, self._ub = solver.ocp.u_lb, solver.ocp.u_ub
        self.reset()

    def _log(self) -> logging.Logger:
        return self.solver.logger

    def reset(self) -> None:
        """Drop warm starts and kept plans."""
        self._kept: dict[int, tuple[int, np.ndarray, Any]] = {}  # row -> (sample, controls, warm start)
        self.last_status = ()
        self._last: list[tuple[Any, ...]] = []

    def fresh(self) -> RecedingHorizonController:
        """A controller of the same solver for another rollout: a shallow copy, then :meth:`reset`.

        Its per-rollout state (warm starts, kept plans, the last plans and statuses) is exactly
        what :meth:`reset` replaces with new containers, so a shallow copy shares nothing of a
        rollout's; it shares the solver, whose compiled workspaces (and CasADi objects, which
        cannot be copied) serve every rollout.

        Returns
        -------
        RecedingHorizonController
        """
        twin = copy.copy(self)
        if "_fallbacks_logged" in self.__dict__:  # the log's record of this controller, not shared with the twin
            twin._fallbacks_logged = set(self.__dict__["_fallbacks_logged"])
        twin.reset()
        return twin

    def prepare(self, k: int) -> None:
        """Between samples: do now the part of the next call at global sample ``k`` that needs no measurement.

        For each row with a kept warm start the solver's ``prepare_plan(warm_start, k)`` runs (the
        real-time iteration's preparation: linearise and condense about the shifted plan), so that
        ``ctrl(x, k)`` is the feedback alone. Solvers without a preparation phase do nothing here.
        """
        prepare_plan = getattr(self.solver, "prepare_plan", None)
        if prepare_plan is None or not self.keep_warm_start:
            return
        for b, (sample, controls, warm_start) in list(self._kept.items()):
            if warm_start is not None:
                self._kept[b] = (sample, controls, prepare_plan(warm_start, int(k)))

    @property
    def last_plans(self) -> list[ControlPlan]:
        """The plans of the last call, one per finite row."""
        return [ControlPlan(*plan) for plan in self._last]

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` (``(nx,)`` or ``(B, nx)``) at global sample ``k``."""
        xs = np.asarray(x, dtype=float)
        k = int(k)
        nx = self.ocp.nx
        self._last = []
        if xs.ndim == 1:
            if xs.shape[0] != nx:
                raise InvalidInputError(f"x must have shape ({nx},) or (B, {nx}); got {xs.shape}.")
            # all(map(isfinite)) on the row's floats: a third of np.isfinite(...).all()'s time for a short state.
            finite = all(map(math.isfinite, xs.tolist()))
            u, status = self._row(xs, k, 0) if finite else self._invalid(0, k)
            self.last_status = (status,)
            return u
        if xs.ndim != 2 or xs.shape[1] != nx:
            raise InvalidInputError(f"x must have shape ({nx},) or (B, {nx}); got {xs.shape}.")
        out = np.empty((xs.shape[0], self.ocp.nu))
        statuses = []
        for b, row in enumerate(xs):
            out[b], status = self._row(row, k, b) if np.isfinite(row).all() else self._invalid(b, k)
            statuses.append(status)
        self.last_status = tuple(statuses)
        return out

    def _row(self, x: np.ndarray, k: int, b: int) -> tuple[np.ndarray, Status]:
        kept = self._kept.get(b)
        plan = self._control_plan(x, k, kept[2] if kept is not None and self.keep_warm_start else None)
        self._last.append(plan)
        u, status, stats, warm_start = plan
        if u is not None:
            self._kept[b] = (k, u, warm_start)
            if status is Status.SOFT_FALLBACK:
                violation = stats.get("violation")
                detail = "" if violation is None else f"; violation {violation:.3g}"
                self.log_fallback(status, "the hard problem has no usable solution", k, detail)
            return u[0].copy(), status
        # No warm start from a failed call: the next one starts afresh (the kept controls stay for the fallback).
        if kept is not None:
            self._kept[b] = (kept[0], kept[1], None)
        fallback = self._fallback(b, k)
        what = "the safe control" if fallback is None else "the last good plan's next control"
        self.log_fallback(Status.SAFE_FALLBACK, status, k, f"; applying {what}")
        return (self._safe.copy() if fallback is None else fallback), Status.SAFE_FALLBACK

    def _invalid(self, b: int, k: int) -> tuple[np.ndarray, Status]:
        self.log_fallback(Status.INVALID_INPUT, "the state is not finite", k, "; applying the fallback control")
        fallback = self._fallback(b, k)
        return (self._safe.copy() if fallback is None else fallback), Status.INVALID_INPUT

    def _fallback(self, b: int, k: int) -> np.ndarray | None:
        """The kept plan's control for sample ``k`` (clipped to the box), or ``None`` when it has none."""
        kept = self._kept.get(b)
        if kept is None:
            return None
        j = int(k) - kept[0]
        return np.clip(kept[1][j], self._lb, self._ub) if 0 <= j < kept[1].shape[0] else None


class ConstantController(Controller):
    """Always the same control (default zero: for the LIPM, the CoP at the foot's centre, the open-loop nominal).

    Parameters
    ----------
    ocp : OCP
    u : array_like, shape (nu,), optional
        The control; zeros if omitted.
    """

    name = "constant"

    def __init__(self, ocp: OCP, u: Any = None) -> None:
        self.ocp = ocp
        value = np.zeros(ocp.nu) if u is None else np.asarray(u, dtype=float)
        if value.shape != (ocp.nu,) or not np.isfinite(value).all():
            raise InvalidInputError(f"u must be a finite vector of shape ({ocp.nu},); got {value!r}.")
        self.u = value

    def __call__(self, x: Any, k: int) -> np.ndarray:
        xs = np.asarray(x, dtype=float)
        rows = 1 if xs.ndim == 1 else xs.shape[0]
        self.last_status = (Status.SOLVED,) * rows
        return self.u.copy() if xs.ndim == 1 else np.tile(self.u, (rows, 1))
