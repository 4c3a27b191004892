"""The small surface every backend offers: ``Solver``, ``Solution`` and ``Controller``.

A backend subclasses :class:`Solver`, gives it a ``name`` and an ``Options`` dataclass (over
:class:`~ocp_toolbox.contract.options.SolverOptions`), checks in :meth:`Solver.check_problem` that the
OCP has the structure it needs, and implements the single-state solve ``_solve_one``; a
backend that can follow a new parameter table at run time (:meth:`Solver.set_parameter_values`)
overrides the one hook ``_apply_parameter_values``, and one that compiles something per phase
offset overrides :meth:`Solver.prepare`.

Its feedback policy is a :class:`Controller`: ``ctrl.reset()`` before a rollout, then
``u = ctrl(x, k)`` with ``k`` the global sample index. Controllers that re-solve an OCP at
every call can use :class:`RecedingHorizonController`, which keeps a warm start per rollout
of a batch, calls only the public :meth:`Solver.plan`, and never hands out a NaN control.

What every backend promises (checked for each registered one by ``tests/test_contract.py``):

- options are typed and documented (``type(solver).Options.describe()``), unknown ones refused
  with :class:`~ocp_toolbox.errors.SolverOptionError`;
- a problem it cannot take is refused at construction with
  :class:`~ocp_toolbox.errors.UnsupportedProblemError` saying why;
- :meth:`Solver.solve` returns a :class:`Solution` whose ``stats`` hold the keys of
  :data:`STATS_KEYS`; a success status comes with a finite plan and cost; a failed solve
  returns the safe plan (:func:`safe_solution`) with a non-success status and ``stats["note"]``;
- :meth:`Solver.prepare` sets up everything later calls need and returns the seconds spent;
- a controller answers ``(nx,)`` with ``(nu,)`` and ``(B, nx)`` with ``(B, nu)``, one status per
  row in ``last_status``, and never a NaN.

Logging goes to ``logging.getLogger("ocp_toolbox")`` and its children (quiet unless the
application configures logging): backends log at INFO what they build and how long it took,
controllers log the fallbacks they take (see :meth:`Controller.log_fallback`).
"""

from __future__ import annotations

import abc
import dataclasses
import importlib.util
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..errors import InvalidInputError, SolverOptionError, UnsupportedProblemError
from ..model.problem import OCP
from .options import SolverOptions
from .status import Status

__all__ = [
    "Solution",
    "Solver",
    "Controller",
    "RowwiseController",
    "RecedingHorizonController",
    "STATS_KEYS",
    "solver_stats",
    "safe_control",
    "safe_solution",
    "plan_violation",
    "check_finite",
]

logger = logging.getLogger(__name__)

#: The keys every backend's :attr:`Solution.stats` holds for a single start state, with their meaning.
#: Backend-specific keys (a soft re-solve's own figures, a retry's status, ...) sit beside them.
STATS_KEYS: dict[str, str] = {
    "iterations": "iterations of the underlying solver, over every solve this answer took (hard, soft, retry); "
    "0 where there is no iterative solver",
    "solver_status": "the underlying solver's own status of the solve whose answer is returned (the last one run), "
    "as a string; '' where there is no underlying solver",
    "solver_time": "seconds spent inside the underlying solver, over every solve this answer took",
    "violation": "largest path-constraint violation of the returned plan (0.0 without path constraints)",
}


def solver_stats(
    iterations: int = 0, solver_status: str = "", solver_time: float = 0.0, violation: float = 0.0, **extra: Any
) -> dict[str, Any]:
    """A ``stats`` dict with the shared keys of :data:`STATS_KEYS` first, then ``extra``."""
    return {
        "iterations": int(iterations),
        "solver_status": str(solver_status),
        "solver_time": float(solver_time),
        "violation": float(violation),
        **extra,
    }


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
        The shared keys of :data:`STATS_KEYS` (``iterations``, ``solver_status``,
        ``solver_time``, ``violation``), then backend-specific figures; ``note`` says why a
        failed solve's plan is the safe plan.
    warm_start : object
        Opaque data a later solve can start from.

    For a batch of start states, ``x``, ``u`` and ``cost`` carry a leading batch axis,
    ``status`` is a tuple, ``success`` a boolean array and ``stats["per_start"]`` the list of
    each start's stats.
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
    #: Where :meth:`log_fallback` writes (a child of the ``ocp_toolbox`` logger).
    logger: ClassVar[logging.Logger] = logger

    def reset(self) -> None:  # noqa: B027 - stateless controllers need nothing
        """Forget any state kept between calls (warm starts, hidden states). Call before a rollout."""

    @abc.abstractmethod
    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for state(s) ``x`` at global sample ``k``."""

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
        log = type(self).logger
        if not log.isEnabledFor(level):
            return
        who = getattr(getattr(self, "solver", None), "name", type(self).__name__)
        more = "" if level == logging.DEBUG else " (later ones of this kind are logged at DEBUG)"
        log.log(level, "%s controller: %s at sample %d (%s)%s%s", who, taken, int(k), cause, detail, more)


def check_finite(sol: Solution, solver: Solver | None = None, x0: np.ndarray | None = None) -> Solution:
    """Downgrade a single-start :class:`Solution` reporting success with a non-finite plan or cost.

    A usable status (see :attr:`Status.success`) promises a plan that can be applied and
    priced, so a NaN or inf in ``x``, ``u`` or ``cost`` turns it into
    ``Status.NUMERICAL_ERROR``, with ``stats["note"]`` saying why and
    ``stats["reported_status"]`` keeping the backend's own status. Given the ``solver`` and
    the start state ``x0``, a failed solution whose plan or cost is not finite gets the safe
    plan instead (see :func:`safe_solution`). Every solution that :meth:`Solver.solve` and
    :meth:`Solver.plan` return passes through here, so no backend has to repeat the check.

    Parameters
    ----------
    sol : Solution
        One start state's solution (modified in place).
    solver : Solver, optional
        The solver that made it (for the safe plan).
    x0 : ndarray, shape (nx,), optional
        The start state of the solve (for the safe plan).

    Returns
    -------
    Solution
        ``sol`` itself.
    """
    bad = [
        name
        for name, value in (("plan states", sol.x), ("plan controls", sol.u), ("cost", sol.cost))
        if not np.isfinite(np.asarray(value, dtype=float)).all()
    ]
    if not bad:
        return sol
    if sol.status.success:
        sol.stats["reported_status"] = sol.status.value
        sol.stats["note"] = f"the backend reported '{sol.status}' but its {' and '.join(bad)} are not finite"
        sol.status = Status.NUMERICAL_ERROR
    if solver is not None and x0 is not None:
        note = sol.stats.get("note", f"the backend's {' and '.join(bad)} are not finite")
        safe = safe_solution(solver, x0, sol.start_sample, sol.status, note, sol.stats)
        sol.x, sol.u, sol.cost, sol.stats, sol.warm_start = safe.x, safe.u, safe.cost, safe.stats, None
    return sol


def safe_control(ocp: OCP) -> np.ndarray:
    """The documented fallback control when a solver fails: zero projected onto the control box."""
    return np.clip(np.zeros(ocp.nu), ocp.u_lb, ocp.u_ub)


def plan_violation(ocp: OCP, x: np.ndarray, start_sample: int, parameter_values: Any = None) -> float:
    """Largest path-constraint violation of the planned states ``x_1..x_H`` of ``x`` (``(H + 1, nx)``).

    Each state is checked with its own parameter row (``HorizonLayout.state_row``); ``0.0``
    when the OCP has no path constraints; ``inf`` when a state is not finite.
    """
    if not ocp.nh:
        return 0.0
    x = np.asarray(x, dtype=float)
    if not np.isfinite(x).all():
        return float("inf")
    table = ocp.check_parameter_values(parameter_values)
    if x.shape[0] < 2:
        return 0.0
    rows = ocp.horizon_layout(start_sample, x.shape[0] - 1).state_row[1:]
    # One mapped call over the H states (a Python loop of CasADi calls costs ~40 us a state).
    h = np.array(ocp.path_constraints.map(x.shape[0] - 1)(x[1:].T, table[rows].T)).T
    return float(max(np.max(ocp.h_lb - h, initial=0.0), np.max(h - ocp.h_ub, initial=0.0)))


def safe_solution(
    solver: Solver,
    x0: np.ndarray,
    start_sample: int,
    status: Status,
    why: str,
    stats: Mapping[str, Any] | None = None,
    t0: float | None = None,
) -> Solution:
    """The answer of a failed solve: the safe plan, the same kind in every backend.

    The plan holds :func:`safe_control` over the horizon; its states and cost are those of
    :meth:`OCP.plan_cost` (with the solver's parameter table), so they are finite wherever the
    model is; ``stats`` gets the shared keys of :data:`STATS_KEYS` (``violation`` that of the
    safe plan) and ``note`` saying why.

    Parameters
    ----------
    solver : Solver
    x0 : ndarray, shape (nx,)
    start_sample : int
    status : Status
        A non-success status (what went wrong).
    why : str
        The reason, for ``stats["note"]``.
    stats : mapping, optional
        The backend's figures of the failed attempt (kept, the shared keys filled in where missing).
    t0 : float, optional
        ``time.perf_counter()`` at the start of the solve, for ``solve_time``.
    """
    ocp = solver.ocp
    U = np.tile(safe_control(ocp), (solver.horizon, 1))
    X, cost = ocp.plan_cost(x0, U, start_sample, solver.parameter_values)
    out = solver_stats(**(stats or {}))
    out["violation"] = plan_violation(ocp, X, start_sample, solver.parameter_values)
    out["note"] = f"{why}; the plan holds the safe control (zero projected onto the box)"
    elapsed = 0.0 if t0 is None else time.perf_counter() - t0
    return Solution(X, U, cost, status, elapsed, out, None, int(start_sample))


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

    def _invalid(self, b: int, k: int) -> np.ndarray:
        self.log_fallback(Status.INVALID_INPUT, "the state is not finite", k, "; applying the fallback control")
        return self._fallback(b, k)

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
                return self._invalid(0, k)
            u, status = self._row(xs, k, 0)
            self.last_status = (status,)
            return u
        if xs.ndim != 2 or xs.shape[1] != nx:
            raise InvalidInputError(f"x must have shape ({nx},) or (B, {nx}); got {xs.shape}.")
        out = np.empty((xs.shape[0], self.ocp.nu))
        statuses = []
        for b, row in enumerate(xs):
            if not np.isfinite(row).all():
                out[b], status = self._invalid(b, k), Status.INVALID_INPUT
            else:
                out[b], status = self._row(row, k, b)
            statuses.append(status)
        self.last_status = tuple(statuses)
        return out


class RecedingHorizonController(RowwiseController):
    """Receding-horizon feedback from any :class:`Solver`: re-solve from the measured state, apply the first control.

    Each call goes through :meth:`Solver.plan` (so each solution has passed
    :func:`check_finite`). One warm start is kept per row of a batch (unless the solver's
    option ``warm_start`` is off). When a solve fails (status not usable, or a non-finite
    control) the controller applies the next control of the last good plan if there is one,
    else :func:`safe_control`, reports ``Status.SAFE_FALLBACK`` and logs it (see
    :meth:`Controller.log_fallback`).

    Attributes
    ----------
    last_solutions : list of Solution
        The solutions of the last call, one per finite row.
    """

    def __init__(self, solver: Solver) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        # A backend whose options are not (yet) a SolverOptions keeps warm starts.
        self.keep_warm_start = bool(getattr(solver.options, "warm_start", True))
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
        sol = self.solver.plan(x, k, self._warm.get(b))
        self.last_solutions.append(sol)
        u0 = sol.u[0] if sol.u.shape[0] else safe_control(self.ocp)
        if sol.status.success and np.isfinite(u0).all():
            if self.keep_warm_start:
                self._warm[b] = sol.warm_start
            self._plans[b] = (k, sol.u)
            if sol.status is Status.SOFT_FALLBACK:
                self.log_fallback(sol.status, "the hard problem has no usable solution", k)
            return np.array(u0, dtype=float), sol.status
        self._warm.pop(b, None)
        u = self._fallback(b, k)
        self.log_fallback(Status.SAFE_FALLBACK, sol.status, k, self._fallback_text(b, k))
        return u, Status.SAFE_FALLBACK

    def _fallback_text(self, b: int, k: int) -> str:
        plan = self._plans.get(b)
        if plan is not None and 0 <= int(k) - plan[0] < plan[1].shape[0]:
            return "; applying the last good plan's next control"
        return "; applying the safe control"

    def _fallback(self, b: int, k: int) -> np.ndarray:
        plan = self._plans.get(b)
        if plan is not None:
            k_plan, u = plan
            j = int(k) - k_plan
            if 0 <= j < u.shape[0]:
                return np.clip(u[j], self.ocp.u_lb, self.ocp.u_ub)
        return safe_control(self.ocp)


class Solver(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name` and :attr:`Options`, may set :attr:`requires` (importable
    module names of optional dependencies), override :meth:`check_problem` and implement
    :meth:`_solve_one`. Backends read their options from :attr:`options` and the parameter
    table from :attr:`parameter_values` (not from the OCP); those that can change the table
    without a rebuild override :meth:`_apply_parameter_values`, those that compile something
    per phase offset override :meth:`prepare`.

    Parameters
    ----------
    ocp : OCP
        The problem.
    horizon : int, optional
        Planning horizon in samples (the option ``horizon``); default
        :attr:`OCP.default_horizon` (one phase, or the ``horizon`` of a time-invariant OCP).
    **options
        The backend's options: the fields of its :attr:`Options` (see
        ``type(solver).Options.describe()``).

    Raises
    ------
    UnsupportedProblemError
        If the backend cannot take ``ocp`` (the message says why and what can).
    SolverOptionError
        For an unknown option or a bad value (the message says what to give instead).

    Attributes
    ----------
    options : SolverOptions
        The options in effect (an instance of :attr:`Options`).
    horizon : int
        The planning horizon in samples.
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
    #: The backend's options dataclass (its fields are the keywords the constructor takes).
    Options: ClassVar[type[SolverOptions]] = SolverOptions
    #: Constructor keywords beyond the options (e.g. a checkpoint to load), each with what it means.
    extra_keywords: ClassVar[dict[str, str]] = {}

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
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
        given = dict(options)
        if horizon is not None:
            given["horizon"] = horizon
        self.options = self._parse_options(given)
        horizon = getattr(self.options, "horizon", None)
        self.horizon = int(ocp.default_horizon if horizon is None else horizon)

    def _parse_options(self, given: dict[str, Any]) -> SolverOptions:
        """Hook: build :attr:`options` from the constructor's keywords (default :meth:`SolverOptions.from_kwargs`).

        A backend overrides it to start from other defaults (e.g. a checkpoint's options) or
        to give a more specific message for some unknown names.
        """
        return type(self).Options.from_kwargs(self.name, given)

    @classmethod
    def keywords(cls) -> tuple[frozenset[str], dict[str, str]]:
        """The keywords ``make_solver`` takes for this backend, and the base options it refuses (with the reason).

        Read from the declarations (the fields of :attr:`Options` and :attr:`extra_keywords`),
        never from a signature, so configs can be checked without building a solver.

        Returns
        -------
        accepted : frozenset of str
        refused : dict
            Base option name -> why this backend does not use it.
        """
        refused = dict(cls.Options.unsupported)
        names = {f.name for f in dataclasses.fields(cls.Options)} | set(cls.extra_keywords)
        return frozenset(names - set(refused)), refused

    @classmethod
    def is_available(cls) -> bool:
        """Whether the optional dependencies of this backend are installed."""
        return all(importlib.util.find_spec(mod) is not None for mod in cls.requires)

    @classmethod
    def check_problem(cls, ocp: OCP) -> None:
        """Raise :class:`UnsupportedProblemError` if this backend cannot take ``ocp``."""

    @abc.abstractmethod
    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """Plan from one validated start state at phase sample ``start_sample`` (``0..N-1``).

        Return a :class:`Solution` with the shared stats (:func:`solver_stats`); on failure the
        safe plan (:func:`safe_solution`).
        """

    def prepare(self) -> float:
        """Set up now everything later calls need, so that no solve or controller call pays for set-up.

        Backends that compile per phase offset (NLPs, QP solver workspaces, cvxpy problems)
        build them all here, and log each build at INFO with its time; otherwise they build
        them on first use, inside a (timed) call. The base class has nothing to set up.

        Returns
        -------
        float
            Wall time spent, in seconds.
        """
        return 0.0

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

    def plan(self, x: Any, start_sample: int = 0, warm_start: Any = None) -> Solution:
        """Plan from one start state: what a receding-horizon controller calls at every sample.

        :meth:`solve` without the batch handling: ``x`` must be one state ``(nx,)``.

        Parameters
        ----------
        x : array_like, shape (nx,)
        start_sample : int
            Sample index of ``x``: a global index is fine, only ``start_sample % N`` counts.
        warm_start : object, optional
            ``warm_start`` of an earlier :class:`Solution` (ignored when the option ``warm_start`` is off).

        Returns
        -------
        Solution
            Passed through :func:`check_finite`.

        Raises
        ------
        InvalidInputError
            If ``x`` is not one finite state (use :meth:`solve` for a batch).
        """
        x = self.ocp.check_state(x)
        return check_finite(self._solve_one(x, int(start_sample) % self.ocp.N, warm_start), self, x)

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
            A success status always comes with a finite plan and cost (see :func:`check_finite`);
            a failure with the safe plan.
        """
        x0 = self.ocp.check_state(x0, batch=True)
        sample = int(start_sample) % self.ocp.N
        if x0.ndim == 1:
            return check_finite(self._solve_one(x0, sample, warm_start), self, x0)
        t0 = time.perf_counter()
        sols = [check_finite(self._solve_one(row, sample), self, row) for row in x0]
        return Solution(
            x=np.stack([s.x for s in sols]),
            u=np.stack([s.u for s in sols]),
            cost=np.array([s.cost for s in sols]),
            status=tuple(s.status for s in sols),
            solve_time=time.perf_counter() - t0,
            stats={"per_start": [s.stats for s in sols]},
            start_sample=sample,
        )

    def controller(self) -> Controller:
        """Receding-horizon feedback: re-solve at every call, apply the first control."""
        return RecedingHorizonController(self)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} on {self.ocp.name!r}, horizon {self.horizon}>"
