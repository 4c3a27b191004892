"""The plan pipeline: one template that every re-solving backend runs, around one backend method.

A re-solving backend (one that solves its problem again at every call: ``osqp-mpc``,
``ipopt-ms``, ``cvxpy-mpc``, a user's own) subclasses :class:`PipelineSolver` and implements
:meth:`PipelineSolver.attempt`: solve the hard problem (or, asked for it, the softened one)
from a state and translate the answer into an :class:`Attempt`. Everything else is the
template's, written once here:

1. the warm start: a backend declares its type (:attr:`PipelineSolver.WarmStart`); anything
   else, or any warm start with the option ``warm_start`` off, is dropped before the backend
   sees it;
2. the hard attempt;
3. its acceptance: finite controls, clipped into the control box within
   :attr:`PipelineSolver.box_tolerance`, the hard rows met within
   :attr:`PipelineSolver.row_tolerance` (as the backend measured them, :attr:`Attempt.violations`,
   where it has a cheap check, else on the priced plan);
4. the soft attempt where the hard answer is not usable and the backend has a softened problem
   (:meth:`PipelineSolver.has_soft_problem`); its answer is ``SOFT_FALLBACK``, or
   ``SOLVED_INACCURATE`` where it meets the hard rows after all (the exact penalty's answer is
   then the hard optimum, reached the long way round);
5. the shared statistics (:data:`~ocp_toolbox.contract.solution.STATS_KEYS`, summed over the
   attempts) and the violations of the plan returned;
6. the safe plan (:func:`~ocp_toolbox.contract.solution.safe_solution`) when nothing is usable.

:meth:`PipelineSolver.solve` (through ``_solve_one``) and the receding-horizon controller's
:meth:`PipelineSolver.control_plan` run the same steps; the controller's path prices the plan
only where a check needs it. The backend owns its workspace (compiled solvers, set-up QPs,
canonicalised problems) as attributes of the solver, or in a
:class:`~ocp_toolbox.contract.workspace.ProblemCache` where solvers of one problem share it.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np

from ..model.problem import OCP
from .controllers import ControlPlan
from .solution import Solution, plan_violations, safe_solution
from .solver import Solver
from .status import Status

__all__ = ["Attempt", "AttemptKind", "PipelineSolver", "PricedPlan", "WarmStart", "clip_into_box", "soft_answer_status"]

#: Which problem an attempt solves: the hard one, or the one with every hard row relaxed by a priced slack.
AttemptKind = Literal["hard", "soft"]

_largest = np.maximum.reduce  # NaN-propagating, as ndarray.max, without its wrapper's microsecond


class WarmStart:
    """Base class of a backend's warm start: what a later solve from a nearby state starts from.

    A backend declares its own as a dataclass deriving from this one (its plan, multipliers, the
    sample it was made at) and names it in :attr:`PipelineSolver.WarmStart`; the template hands
    :meth:`PipelineSolver.attempt` only a warm start of that type, and only with the option
    ``warm_start`` on.
    """

    __slots__ = ()


@dataclass(slots=True)
class Attempt:
    """One solve of the hard or of the softened problem, translated by the backend; no judgement yet.

    Attributes
    ----------
    U : ndarray, shape (H, nu), or None
        The controls the solver answered (``None``: it gave none). The template clips them into
        the box and checks them.
    status : Status
        The backend's status map applied to ``raw_status`` (``SOLVED`` for a converged answer).
    raw_status : str
        The underlying solver's own status.
    iterations : int
        Iterations of the underlying solver.
    seconds : float
        Seconds spent inside the underlying solver.
    warm_start : WarmStart or None
        What a later solve can start from (the answer with its multipliers, say).
    stats : dict
        The backend's own figures of this attempt (merged into the solution's ``stats``).
    note : str
        Why there is no usable answer, in words, where the backend knows better than the status.
    soften : bool
        False where the hard solve's failure is not one a softened problem can mend (an invalid
        option, an interrupt): then the template goes straight to the safe plan.
    resumable : bool
        Whether a failed answer's ``warm_start`` is still worth starting from (an SQP iterate).
    in_box : bool
        Whether ``U`` is already finite and inside the control box (the backend clipped it), so the
        template's own clipping is skipped.
    violations : (float, float) or None
        The largest hard and soft row violations of ``U`` where the backend measured them cheaply
        (the linear MPC, in its condensed QP; only with ``in_box``: they are those of the controls
        returned). ``None``: the template measures them on the priced plan where it must.
    context : object
        The backend's own data of this attempt, for its :meth:`~PipelineSolver.price` and soft
        attempt (the layout solved, the set-up QP, ...).
    """

    U: np.ndarray | None
    status: Status
    raw_status: str = ""
    iterations: int = 0
    seconds: float = 0.0
    warm_start: WarmStart | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    note: str = ""
    soften: bool = True
    resumable: bool = False
    context: Any = None
    in_box: bool = False
    violations: tuple[float, float] | None = None


@dataclass
class PricedPlan:
    """A plan's states, cost and violations, as :meth:`PipelineSolver.price` states them.

    Attributes
    ----------
    X : ndarray, shape (H + 1, nx)
    cost : float
        The OCP's cost of the plan (:meth:`~ocp_toolbox.model.problem.OCP.plan_cost`; with the
        declared soft rows' prices).
    violation : float
        Largest violation of a hard row.
    soft_violation : float
        Largest violation of a declared soft row.
    stats : dict
        Figures of this plan (e.g. the defect against the solver's own states); kept only when
        the plan is returned.
    """

    X: np.ndarray
    cost: float
    violation: float
    soft_violation: float
    stats: dict[str, Any] = field(default_factory=dict)


def clip_into_box(U: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, float]:
    """``U`` clipped into ``[lb, ub]`` (same shapes), and the largest distance it was moved.

    The distance is NaN or infinite where ``U`` has a NaN or an infinite entry, so one comparison
    with a tolerance refuses those too; callers decide what distance is acceptable.
    """
    V = np.maximum(U, lb)
    np.minimum(V, ub, out=V)
    gap = U - V
    if gap.ndim != 1:
        gap = gap.reshape(-1)
    # The sum of squares is 0 exactly where nothing moved (the common case) and NaN or infinite where U has such
    # entries; a dot product is a third of a reduction's time on a short plan. (Moves below 1e-154 square to 0.)
    if gap.dot(gap) == 0.0:
        return V, 0.0
    np.absolute(gap, out=gap)
    return V, float(_largest(gap))


def soft_answer_status(violation: float, tolerance: float) -> Status:
    """The status of a usable answer of a softened problem: hard rows met after all, or relaxed.

    ``SOLVED_INACCURATE`` where the answer meets every hard row within ``tolerance`` (the hard
    solve failed although the rows can be met: the exact penalty's answer is the hard optimum),
    ``SOFT_FALLBACK`` otherwise.
    """
    return Status.SOLVED_INACCURATE if violation <= tolerance else Status.SOFT_FALLBACK


class _Verdict(NamedTuple):
    """The pipeline's conclusion: the controls to use (or none), their status and figures."""

    U: np.ndarray | None
    status: Status
    stats: dict[str, Any]
    final: Attempt
    priced: PricedPlan | None
    note: str


class PipelineSolver(Solver):
    """A solver that re-solves its problem at every call, through the one plan pipeline.

    Subclasses implement :meth:`attempt` (and declare :attr:`WarmStart`); they may override
    :meth:`has_soft_problem` and :meth:`price` where they know a cheaper or more precise way,
    and set :attr:`box_tolerance`, :attr:`row_tolerance` and
    :attr:`certifies_rows` in their constructor. See the module notes for the steps.
    """

    #: The type of the warm starts :meth:`attempt` takes (others are dropped before it is called); a
    #: backend with two kinds of plan may set it per solver.
    WarmStart: type = WarmStart
    #: How far outside the control box an answer may lie and still be clipped into it (else unusable).
    box_tolerance: float = math.inf
    #: How far a usable answer may break a hard row (IPOPT, OSQP relax their rows by about their tolerance).
    row_tolerance: float = 1e-6
    #: Whether a converged answer is taken to meet the hard rows without a check in the closed loop
    #: (where the attempt brings no :attr:`Attempt.violations`); :meth:`solve` always checks.
    certifies_rows: ClassVar[bool] = False

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        rows = bool(self.ocp.path_rows.n or self.ocp.terminal_rows.n)
        # Whether the problem declares soft rows (then every answer reports ``soft_violation``), and whether an
        # answer in the loop is priced to check its rows: no cheap check, and not certified, or soft rows to report.
        self._declares_soft_rows = bool(self.ocp.path_rows.any_soft or self.ocp.terminal_rows.any_soft)
        self._loop_prices = rows and (self._declares_soft_rows or not self.certifies_rows)
        self._box_tiles: tuple[np.ndarray, np.ndarray] | None = None
        self._plan_start = ocp.timing.plan_start  # the controller's hot path: one call, not the OCP's two

    @abc.abstractmethod
    def attempt(
        self,
        kind: AttemptKind,
        x0: np.ndarray,
        start: int,
        guess: Any,
        hard: Attempt | None = None,
        sample: int | None = None,
    ) -> Attempt:
        """Solve the hard (``kind="hard"``) or the softened problem from ``x0`` at plan start ``start``.

        Parameters
        ----------
        kind : {"hard", "soft"}
        x0 : ndarray, shape (nx,)
            A finite state.
        start : int
            The plan start (:meth:`~ocp_toolbox.model.problem.OCP.plan_start` of the sample).
        guess : WarmStart or None
            The declared warm start to start from (``None``: cold).
        hard : Attempt, optional
            For the soft attempt: the hard attempt it follows (its ``context`` holds what the
            backend set up for it).
        sample : int, optional
            The global sample index where the receding-horizon controller asks (``None`` for an
            open-loop :meth:`solve`); a backend with a real-time iteration answers with one step
            there, shifting its last plan by the samples gone by.

        Returns
        -------
        Attempt
        """

    def has_soft_problem(self, hard: Attempt) -> bool:
        """Whether a softened problem can follow the failed ``hard`` attempt (default: none)."""
        return False

    def price(self, x0: np.ndarray, start: int, U: np.ndarray, attempt: Attempt) -> PricedPlan:
        """States, cost and violations of the plan of ``U`` from ``x0`` (default: the OCP's own pricing)."""
        X, cost = self.ocp.plan_cost(x0, U, start, self.parameter_values)
        violation, soft = plan_violations(self.ocp, X, U, start, self.parameter_values)
        return PricedPlan(X, float(cost), violation, soft)

    # ------------------------------------------------------------------ the template
    def _box_of(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The control box's bounds tiled to ``shape`` (kept: a ufunc that broadcasts costs microseconds a call)."""
        ocp = self.ocp
        box = self._box_tiles = (
            np.ascontiguousarray(np.broadcast_to(ocp.u_lb, shape)),
            np.ascontiguousarray(np.broadcast_to(ocp.u_ub, shape)),
        )
        return box

    def _judge(
        self, x0: np.ndarray, start: int, att: Attempt, must_price: bool, relaxed: bool = False
    ) -> tuple[np.ndarray | None, Status, float, float, PricedPlan | None, str]:
        """Accept one attempt: ``(U, status, violation, soft_violation, priced plan, why not usable)``.

        ``relaxed``: the attempt solved the softened problem, so a broken hard row is what it reports,
        not a reason to refuse it.
        """
        U = att.U
        if U is None or not att.status.success:
            status = att.status if not att.status.success else Status.NUMERICAL_ERROR
            return None, status, math.inf, math.inf, None, att.note
        checked = None
        if att.in_box:
            checked = att.violations
        else:  # into the box (the controls as the solver answered may lie outside it by its tolerance)
            if type(U) is not np.ndarray or U.dtype != np.float64:
                U = np.asarray(U, dtype=float)
            box = self._box_tiles
            lb, ub = box if box is not None and box[0].shape == U.shape else self._box_of(U.shape)
            U, distance = clip_into_box(U, lb, ub)
            if not math.isfinite(distance):  # NaN or infinite entries: refused even with no tolerance
                return None, Status.NUMERICAL_ERROR, math.inf, math.inf, None, "the answer is not finite"
            if distance > self.box_tolerance:
                why = f"the answer lies outside the control box by {distance:.3g}"
                return None, Status.NUMERICAL_ERROR, math.inf, math.inf, None, why
        priced = None
        if checked is None and (must_price or self._loop_prices):
            priced = self.price(x0, start, U, att)
            if not (math.isfinite(priced.cost) and np.isfinite(priced.X).all()):
                why = "the plan's states or cost are not finite"
                return None, Status.NUMERICAL_ERROR, math.inf, math.inf, None, why
            checked = priced.violation, priced.soft_violation
        violation, soft = checked if checked is not None else (0.0, 0.0)
        if violation > self.row_tolerance and not relaxed:
            reported = att.raw_status or att.status
            why = f"the solver reported {reported} but the plan breaks a hard row by {violation:.3g}"
            return None, Status.NUMERICAL_ERROR, violation, soft, priced, why
        return U, att.status, violation, soft, priced, ""

    def _usable_guess(self, warm_start: Any) -> Any:
        """Step 1: ``warm_start`` where it is of the declared type and warm starts are on, else ``None`` (cold)."""
        if warm_start is not None and self.options.warm_start and isinstance(warm_start, self.WarmStart):
            return warm_start
        return None

    def _run(self, x0: np.ndarray, start: int, warm_start: Any, sample: int | None) -> _Verdict:
        """Steps 1-5 of the pipeline (see the module notes); ``sample`` is the controller's (``None``: solve)."""
        guess = self._usable_guess(warm_start)
        return self._conclude(x0, start, guess, self.attempt("hard", x0, start, guess, None, sample), sample)

    @staticmethod
    def _hard_stats(hard: Attempt) -> dict[str, Any]:
        """The hard attempt's own figures with its shared keys (``iterations``, ``solver_status``, ``solver_time``)."""
        stats = hard.stats
        stats["iterations"] = hard.iterations
        stats["solver_status"] = hard.raw_status
        stats["solver_time"] = hard.seconds
        return stats

    def _conclude(self, x0: np.ndarray, start: int, guess: Any, hard: Attempt, sample: int | None) -> _Verdict:
        """Steps 3-5 after the hard attempt: its acceptance, else the soft attempt."""
        stats = self._hard_stats(hard)
        # A hard attempt that answers SOFT_FALLBACK relaxed its rows itself (an SQP of soft subproblems): judged so.
        relaxed = hard.status is Status.SOFT_FALLBACK
        U, status, violation, soft_violation, priced, why = self._judge(x0, start, hard, sample is None, relaxed)
        if U is None and hard.soften and self.has_soft_problem(hard):
            soft = self.attempt("soft", x0, start, guess, hard, sample)
            stats.update(soft.stats)
            stats.update(
                iterations=hard.iterations + soft.iterations,
                solver_status=soft.raw_status,
                solver_time=hard.seconds + soft.seconds,
                hard_status=status.value,
                hard_solver_status=hard.raw_status,
                hard_iterations=hard.iterations,
                soft_solver_status=soft.raw_status,
                soft_iterations=soft.iterations,
            )
            return self._soft_verdict(x0, start, soft, stats, why)
        stats["violation"] = violation if U is not None else math.inf
        if U is not None and self._declares_soft_rows:
            stats["soft_violation"] = soft_violation
        return _Verdict(U, status, stats, hard, priced, why)

    def _soft_verdict(self, x0: np.ndarray, start: int, soft: Attempt, stats: dict[str, Any], why: str) -> _Verdict:
        """Step 4's conclusion: the soft attempt judged (always priced or checked: its violation names its status)."""
        U, status, violation, soft_violation, priced, soft_why = self._judge(x0, start, soft, True, True)
        if U is not None:
            status = soft_answer_status(violation, self.row_tolerance)
            if self._declares_soft_rows:
                stats["soft_violation"] = soft_violation
        stats["violation"] = violation if U is not None else math.inf
        return _Verdict(U, status, stats, soft, priced, soft_why or why)

    def _failed(self, x0: np.ndarray, start: int, verdict: _Verdict, t0: float) -> Solution:
        """The safe plan, with the attempts' solver figures (and the safe plan's own violations)."""
        why = verdict.note or f"the solve ended {verdict.status}"
        sol = safe_solution(self, x0, start, verdict.status, why, verdict.stats, t0)
        if self._declares_soft_rows:
            sol.stats["soft_violation"] = plan_violations(self.ocp, sol.x, sol.u, start, self.parameter_values)[1]
        if verdict.final.resumable:
            sol.warm_start = verdict.final.warm_start
        return sol

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        return self._solution(x0, start_sample, self._run(x0, start_sample, warm_start, None), t0)

    def _solution(self, x0: np.ndarray, start: int, verdict: _Verdict, t0: float) -> Solution:
        """Step 6 and the plan of a solve: the priced plan of the accepted controls, or the safe plan."""
        if verdict.U is None:
            return self._failed(x0, start, verdict, t0)
        priced = verdict.priced or self.price(x0, start, verdict.U, verdict.final)
        stats = verdict.stats
        stats.update(priced.stats)
        return Solution(
            priced.X,
            verdict.U,
            priced.cost,
            verdict.status,
            time.perf_counter() - t0,
            stats=stats,
            warm_start=verdict.final.warm_start,
            start_sample=start,
        )

    def solve_softened(self, x0: np.ndarray, start: int, hard: Attempt) -> Solution:
        """The softened problem alone, after the backend's own set-up in ``hard`` (for a backend's ``solve_soft``)."""
        t0 = time.perf_counter()
        soft = self.attempt("soft", x0, start, None, hard, None)
        stats = soft.stats
        stats.update(iterations=soft.iterations, solver_status=soft.raw_status, solver_time=soft.seconds)
        return self._solution(x0, start, self._soft_verdict(x0, start, soft, stats, ""), t0)

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ControlPlan:
        """The receding-horizon controller's call: the pipeline from ``x`` at global sample ``k``, without pricing.

        The controls are those :meth:`solve` would plan from ``x`` (in the box, finite, the hard
        rows checked as the module notes say), or ``None`` when nothing is usable.
        """
        start = self._plan_start(k)
        guess = self._usable_guess(warm_start)
        hard = self.attempt("hard", x, start, guess, None, k)
        checked = hard.violations
        if checked is not None and hard.in_box and hard.status.success and checked[0] <= self.row_tolerance:
            # Step 3 in short, the common case of the closed loop: a converged answer in the box whose rows the
            # backend measured (the linear MPC): _judge would take it as it is; here without its calls.
            stats = self._hard_stats(hard)
            stats["violation"] = checked[0]
            if self._declares_soft_rows:
                stats["soft_violation"] = checked[1]
            # tuple.__new__: the named tuple without its Python-level __new__ (a quarter microsecond a call).
            return tuple.__new__(ControlPlan, (hard.U, hard.status, stats, hard.warm_start))
        verdict = self._conclude(x, start, guess, hard, k)
        if verdict.U is None:
            return ControlPlan(None, verdict.status, verdict.stats, None)
        return ControlPlan(verdict.U, verdict.status, verdict.stats, verdict.final.warm_start)
