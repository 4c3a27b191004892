"""The small surface every backend offers: ``Solver``, ``Solution`` and ``Controller``.

A backend subclasses :class:`Solver`, gives it a ``name``, checks in
:meth:`Solver.check_problem` that the OCP has the structure it needs, and implements
``_solve_one``; a backend that can follow a new parameter table at run time
(:meth:`Solver.set_parameter_values`) overrides the one hook ``_apply_parameter_values``.
Its feedback policy is a :class:`Controller`: ``ctrl.reset()`` before a rollout, then
``u = ctrl(x, k)`` with ``k`` the global sample index. Controllers that re-solve an OCP at
every call can use :class:`RecedingHorizonController`, which keeps a warm start per rollout
of a batch and never hands out a NaN control.
"""

from __future__ import annotations

import abc
import importlib.util
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .errors import InvalidInputError, SolverOptionError, UnsupportedProblemError
from .problem import OCP
from .status import Status

__all__ = [
    "Solution",
    "Solver",
    "Controller",
    "RowwiseController",
    "RecedingHorizonController",
    "check_options",
    "check_finite",
]


@dataclass
class Solution:
    """An open-loop plan.

    Attributes
    ----------
    x : ndarray, shape (H + 1, nx)
        Planned states (after the reset where a phase starts inside the horizon; the last
        one before any reset).
    u : ndarray, shape (H, nu)
        Planned controls.
    cost : float
        The OCP's cost of the plan (see :meth:`OCP.plan_cost`).
    status : Status
    solve_time : float
        Wall time of the solve in seconds.
    stats : dict
        Backend-specific figures (iterations, violation of softened constraints, ...).
    warm_start : object
        Opaque data a later solve can start from.

    For a batch of start states, ``x``, ``u`` and ``cost`` carry a leading batch axis,
    ``status`` is a tuple and ``success`` a boolean array.
    """

    x: np.ndarray
    u: np.ndarray
    cost: Any
    status: Any
    solve_time: float
    stats: dict[str, Any] = field(default_factory=dict)
    warm_start: Any = None
    start_sample: int = 0

    @property
    def success(self) -> Any:
        """Whether the plan can be used (see :attr:`Status.success`)."""
        if isinstance(self.status, tuple):
            return np.array([s.success for s in self.status])
        return self.status.success


class Controller(abc.ABC):
    """A feedback policy ``u = ctrl(x, k)``.

    ``x`` is ``(nx,)`` or a batch ``(B, nx)``; ``k`` is the global sample index (phase
    ``k // N``, sample ``k % N``). The answer has shape ``(nu,)`` or ``(B, nu)``. After a
    call, :attr:`last_status` holds one :class:`Status` per row.
    """

    ocp: OCP
    last_status: tuple[Status, ...] = ()

    def reset(self) -> None:  # noqa: B027 - stateless controllers need nothing
        """Forget any state kept between calls (warm starts, hidden states). Call before a rollout."""

    @abc.abstractmethod
    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for state(s) ``x`` at global sample ``k``."""


def check_finite(sol: Solution) -> Solution:
    """Downgrade a single-start :class:`Solution` reporting success with a non-finite plan or cost.

    A usable status (see :attr:`Status.success`) promises a plan that can be applied and
    priced, so a NaN or inf in ``x``, ``u`` or ``cost`` turns it into
    ``Status.NUMERICAL_ERROR``, with ``stats["note"]`` saying why and
    ``stats["reported_status"]`` keeping the backend's own status. Every solution that
    :meth:`Solver.solve` returns and that :class:`RecedingHorizonController` applies passes
    through here, so no backend has to repeat the check.

    Parameters
    ----------
    sol : Solution
        One start state's solution (modified in place).

    Returns
    -------
    Solution
        ``sol`` itself.
    """
    if not sol.status.success:
        return sol
    bad = [
        name
        for name, value in (("plan states", sol.x), ("plan controls", sol.u), ("cost", sol.cost))
        if not np.isfinite(np.asarray(value, dtype=float)).all()
    ]
    if bad:
        sol.stats["reported_status"] = sol.status.value
        sol.stats["note"] = f"the backend reported '{sol.status}' but its {' and '.join(bad)} are not finite"
        sol.status = Status.NUMERICAL_ERROR
    return sol


def safe_control(ocp: OCP) -> np.ndarray:
    """The documented fallback control when a solver fails: zero projected onto the control box."""
    return np.clip(np.zeros(ocp.nu), ocp.u_lb, ocp.u_ub)


class RowwiseController(Controller):
    """A controller that answers each row of a batch on its own (one solve per state).

    Subclasses implement :meth:`_row` (the control and status for one finite state, row
    ``b`` of the batch, so per-row warm starts survive between calls) and :meth:`_fallback`
    (the control for a row whose state is not finite, reported ``Status.INVALID_INPUT``).
    """

    def _row(self, x: np.ndarray, k: int, b: int) -> tuple[np.ndarray, Status]:
        raise NotImplementedError

    def _fallback(self, b: int, k: int) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` (``(nx,)`` or ``(B, nx)``) at global sample ``k``."""
        xs = np.asarray(x, dtype=float)
        k = int(k)
        nx = self.ocp.nx
        if xs.ndim == 1:
            if xs.shape[0] != nx:
                raise InvalidInputError(f"x must have shape ({nx},) or (B, {nx}); got {xs.shape}.")
            if not np.isfinite(xs).all():
                self.last_status = (Status.INVALID_INPUT,)
                return self._fallback(0, k)
            u, status = self._row(xs, k, 0)
            self.last_status = (status,)
            return u
        if xs.ndim != 2 or xs.shape[1] != nx:
            raise InvalidInputError(f"x must have shape ({nx},) or (B, {nx}); got {xs.shape}.")
        out = np.empty((xs.shape[0], self.ocp.nu))
        statuses = []
        for b, row in enumerate(xs):
            if not np.isfinite(row).all():
                out[b], status = self._fallback(b, k), Status.INVALID_INPUT
            else:
                out[b], status = self._row(row, k, b)
            statuses.append(status)
        self.last_status = tuple(statuses)
        return out


class RecedingHorizonController(RowwiseController):
    """Receding-horizon feedback from any :class:`Solver`: re-solve from the measured state, apply the first control.

    One warm start is kept per row of a batch. Each solution passes :func:`check_finite`
    first. When a solve fails (status not usable, or a non-finite control) the controller
    applies the next control of the last good plan if there is one, else
    :func:`safe_control`, and reports ``Status.SAFE_FALLBACK``.
    """

    def __init__(self, solver: Solver) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        self.reset()

    def reset(self) -> None:
        """Drop warm starts and stored plans."""
        self._warm: dict[int, Any] = {}
        self._plans: dict[int, tuple[int, np.ndarray]] = {}
        self.last_status = ()
        self.last_solutions: list[Solution] = []

    def __call__(self, x: Any, k: int) -> np.ndarray:
        self.last_solutions = []
        return super().__call__(x, k)

    def _row(self, x: np.ndarray, k: int, b: int) -> tuple[np.ndarray, Status]:
        sol = check_finite(self.solver._solve_one(x, k % self.ocp.N, self._warm.get(b)))
        self.last_solutions.append(sol)
        u0 = sol.u[0] if sol.u.shape[0] else safe_control(self.ocp)
        if sol.status.success and np.isfinite(u0).all():
            self._warm[b] = sol.warm_start
            self._plans[b] = (k, sol.u)
            return np.array(u0, dtype=float), sol.status
        self._warm.pop(b, None)
        return self._fallback(b, k), Status.SAFE_FALLBACK

    def _fallback(self, b: int, k: int) -> np.ndarray:
        plan = self._plans.get(b)
        if plan is not None:
            k_plan, u = plan
            j = int(k) - k_plan
            if 0 <= j < u.shape[0]:
                return np.clip(u[j], self.ocp.u_lb, self.ocp.u_ub)
        return safe_control(self.ocp)


def check_options(who: str, given: Mapping[str, Any], known: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``given`` options into the ``known`` defaults, refusing unknown names.

    Raises
    ------
    SolverOptionError
        Naming the unknown option, the closest known one and the full list.
    """
    import difflib

    unknown = [k for k in given if k not in known]
    if unknown:
        name = unknown[0]
        close = difflib.get_close_matches(name, list(known), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise SolverOptionError(f"{who} has no option {name!r}.{hint} Its options are: {', '.join(sorted(known))}.")
    merged = dict(known)
    merged.update(given)
    return merged


class Solver(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name`, may set :attr:`requires` (importable module names of
    optional dependencies), override :meth:`check_problem` and implement
    :meth:`_solve_one`. Backends read the parameter table from :attr:`parameter_values`
    (not from the OCP), and those that can change it without a rebuild override
    :meth:`_apply_parameter_values`.

    Parameters
    ----------
    ocp : OCP
        The problem.
    horizon : int, optional
        Planning horizon in samples; default :attr:`OCP.default_horizon` (one phase, or the
        ``horizon`` of a time-invariant OCP).

    Attributes
    ----------
    parameter_values : ndarray
        The parameter table in effect (the OCP's own until :meth:`set_parameter_values`).
    parameter_version : int
        How many times the table was changed (controllers compare it to refresh what they precomputed).
    build_count : int
        How many problem objects the backend has compiled (QP solver set-ups for ``osqp-mpc``,
        ``nlpsol`` instances for ``ipopt-ms``, cvxpy problems for ``cvxpy-mpc``; ``0`` for
        backends that compile none). :meth:`set_parameter_values` compiles nothing, except where
        the new table changes a problem's structure (a path Jacobian that depends on the
        parameters), which the backend's notes say.
    """

    name: ClassVar[str] = "solver"
    requires: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""

    def __init__(self, ocp: OCP, horizon: int | None = None) -> None:
        if not isinstance(ocp, OCP):
            raise SolverOptionError(
                f"{self.name} takes an ocp_toolbox.OCP as its problem; got {type(ocp).__name__}. "
                "Build one with e.g. problems.lipm.walking_ocp()."
            )
        self.check_problem(ocp)
        self.ocp = ocp
        self.parameter_values: np.ndarray = ocp.parameter_values
        self.parameter_version = 0
        self.build_count = 0
        if horizon is None:
            horizon = ocp.default_horizon
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise SolverOptionError(f"horizon must be a positive integer number of samples; got {horizon!r}.")
        self.horizon = int(horizon)

    @classmethod
    def is_available(cls) -> bool:
        """Whether the optional dependencies of this backend are installed."""
        return all(importlib.util.find_spec(mod) is not None for mod in cls.requires)

    @classmethod
    def check_problem(cls, ocp: OCP) -> None:
        """Raise :class:`UnsupportedProblemError` if this backend cannot take ``ocp``."""

    @abc.abstractmethod
    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """Plan from one validated start state at phase sample ``start_sample``."""

    # ------------------------------------------------------------------ parameters at run time
    def set_parameter_values(self, table: Any) -> None:
        """Change the parameter table (e.g. the reference) of later solves and of this solver's controllers.

        The shapes are those of ``OCP(parameter_values=...)`` (see
        :meth:`OCP.check_parameter_values`). Nothing is rebuilt: backends that support it
        (``lqr``, ``ipopt-ms``, ``osqp-mpc``, ``cvxpy-mpc``) only update the parameter
        vectors of their compiled problems (``lqr`` recomputes its Riccati gains), and the
        answers are those of a solver built on ``OCP(..., parameter_values=table)``.
        Controllers made earlier follow the new table from their next call. The OCP itself
        is not changed (its :meth:`~OCP.fingerprint` still names its own table), and
        :meth:`OCP.plan_cost` and :func:`ocp_toolbox.evaluate` price with the OCP's table
        unless given this one.

        Raises
        ------
        InvalidInputError
            If the table has the wrong shape or non-finite entries.
        UnsupportedProblemError
            If the backend cannot change its table at run time (saying what to do instead).
        """
        new = self.ocp.check_parameter_values(table)
        old = self.parameter_values
        self.parameter_values = new
        try:
            self._apply_parameter_values(new)
        except BaseException:
            self.parameter_values = old
            raise
        self.parameter_version += 1

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Hook: bring what the backend precomputed from the parameters up to date with ``table``.

        Called by :meth:`set_parameter_values` after validation, with :attr:`parameter_values`
        already set to ``table``. The default refuses, so a backend that does not override it
        never answers with a stale reference.
        """
        raise UnsupportedProblemError(
            f"{self.name} cannot change its parameter table at run time; build a new solver on "
            "OCP(..., parameter_values=table) instead."
        )

    @property
    def parameters_changed(self) -> bool:
        """Whether the table in effect differs from the OCP's own (then ``ocp.fingerprint()`` does not describe it)."""
        own = self.ocp.parameter_values
        return self.parameter_values is not own and not np.array_equal(self.parameter_values, own)

    def solve(self, x0: Any, start_sample: int = 0, warm_start: Any = None) -> Solution:
        """Plan open loop over the horizon from ``x0`` at phase sample ``start_sample``.

        Parameters
        ----------
        x0 : array_like, shape (nx,) or (B, nx)
        start_sample : int
            Phase sample index of ``x0`` (0 = phase start); irrelevant for a time-invariant OCP.
        warm_start : object, optional
            ``warm_start`` of an earlier :class:`Solution` (single start states only).

        Returns
        -------
        Solution
            A success status always comes with a finite plan and cost (see :func:`check_finite`).
        """
        x0 = self.ocp.check_state(x0, batch=True)
        if x0.ndim == 1:
            return check_finite(self._solve_one(x0, int(start_sample) % self.ocp.N, warm_start))
        t0 = time.perf_counter()
        sols = [check_finite(self._solve_one(row, int(start_sample) % self.ocp.N)) for row in x0]
        return Solution(
            x=np.stack([s.x for s in sols]),
            u=np.stack([s.u for s in sols]),
            cost=np.array([s.cost for s in sols]),
            status=tuple(s.status for s in sols),
            solve_time=time.perf_counter() - t0,
            stats={"per_start": [s.stats for s in sols]},
            start_sample=int(start_sample) % self.ocp.N,
        )

    def controller(self) -> Controller:
        """Receding-horizon feedback: re-solve at every call, apply the first control."""
        return RecedingHorizonController(self)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} on {self.ocp.name!r}, horizon {self.horizon}>"
