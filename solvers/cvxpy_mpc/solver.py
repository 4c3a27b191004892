"""The ``cvxpy-mpc`` solver: one compiled cvxpy problem per phase offset, re-solved through the plan pipeline."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocp_toolbox.contract.capabilities import LINEAR_QUADRATIC
from ocp_toolbox.contract.pipeline import Attempt, AttemptKind, PipelineSolver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.lq.tables import LinearQuadraticData, linear_quadratic_data
from ocp_toolbox.model.problem import OCP

from .clarabel_direct import ClarabelDirect, available, status_map
from .model import CompiledProblem, ProblemBuilder
from .options import CvxpyMPCOptions, solve_keywords
from .status import cvx_status

__all__ = ["CvxpyMPC"]

#: One solve of one compiled problem: (controls or None, status, cvxpy's status, iterations, seconds inside).
_Run = tuple["np.ndarray | None", Status, str, int, float]


class CvxpyMPC(PipelineSolver):
    """Linear MPC across phase resets in cvxpy: parameterised, vectorised, warm started, one problem per offset.

    Parameters
    ----------
    ocp : OCP
        Affine dynamics and reset, convex quadratic costs, path and terminal rows affine in the
        states and controls (hard or declared soft).
    horizon : int, optional
        Horizon in samples (default one phase).
    **options
        The fields of :class:`~solvers.cvxpy_mpc.options.CvxpyMPCOptions`
        (``CvxpyMPCOptions.describe()`` lists them): ``qp_solver``, ``retry_qp_solver``, ``eps``,
        ``max_iter``, ``warm_start``, ``direct_resolve``, ``soft_penalty``, ``soft_quadratic``,
        ``box_tolerance`` and ``solver_options`` (extra keywords of ``Problem.solve``).

    Attributes
    ----------
    qp_solver : str
        cvxpy's name of the solver (upper case).
    retry_qp_solver : str or None
        The solver of the retry (``None``: no retry, also where it is ``qp_solver`` itself).

    Notes
    -----
    ``eps`` defaults to ``1e-9``: an interior-point gap of ``1e-7`` leaves slack in a nearly
    active state constraint, and a position constraint reached through ``dt^2 / 2`` turns that
    slack into up to ``1e-3`` of acceleration (the point mass at rest against the wall); at
    ``1e-9`` CLARABEL's first control agrees with the exact optimum to ``3e-5`` there. The soft
    problem's relative duality gap is ``eps / soft_penalty`` (CLARABEL), because the penalty
    dominates its objective.

    Each attempt (hard or soft) solves with ``qp_solver`` and, unless that answer is usable or a
    certified infeasibility, again with ``retry_qp_solver``. cvxpy warm starts its solver from
    the last solve of the same problem itself, so the pipeline's warm start is not used.

    ``stats``: the shared keys (``iterations`` and ``solver_time`` summed over every solve the
    answer took, ``solver_status`` cvxpy's status of the last one, ``violation`` the plan's
    worst hard-row violation), ``soft_violation`` (on a problem with declared soft rows),
    ``qp_solver``, and cvxpy's status of each solve: ``cvx_status`` (the hard problem),
    ``retry_cvx_status`` with ``retry_qp_solver`` when a retry ran, and the same with a ``soft_``
    prefix for the soft problem; after a soft re-solve also the pipeline's ``hard_status``,
    ``hard_solver_status``, ``hard_iterations``, ``soft_solver_status`` and ``soft_iterations``.
    """

    name = "cvxpy-mpc"
    description = "the same linear MPC in cvxpy (parameterised, vectorised, warm started): the paper's CVX comparator"
    requires = ("cvxpy",)
    Options = CvxpyMPCOptions
    options: CvxpyMPCOptions
    capabilities = LINEAR_QUADRATIC  # the problems the linear-quadratic tables describe
    logger = logging.getLogger("ocp_toolbox.solvers.cvxpy_mpc")
    # Only an "optimal" answer is used, and cvxpy's solvers meet the rows to eps: the loop prices only soft rows.
    certifies_rows = True

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        import cvxpy as cp

        self._solver_error = cp.error.SolverError
        opts = self.options
        solver = opts.qp_solver.upper()
        retry = None if opts.retry_qp_solver is None else opts.retry_qp_solver.upper()
        self.qp_solver: str = solver
        # A retry with the solver itself would only repeat the answer.
        self.retry_qp_solver: str | None = retry if retry != solver else None
        self.box_tolerance = float(opts.box_tolerance)
        extra = dict(opts.solver_options or {})
        self._solve_kwargs = {
            (name, soft): {**solve_keywords(opts, name, soft), **(extra if name == solver else {})}
            for name in (solver, self.retry_qp_solver)
            if name is not None
            for soft in (False, True)
        }
        self._warm_start = bool(opts.warm_start)
        # Direct re-solves update the Clarabel object cvxpy's warm start keeps (without one cvxpy sets a new
        # one up at every call).
        direct = opts.direct_resolve and self._warm_start
        clarabel_kwargs = self._solve_kwargs.get(("CLARABEL", False), {})
        self._statuses = status_map() if direct and available(clarabel_kwargs) else {}
        self.builder = ProblemBuilder(ocp, self.horizon, linear_quadratic_data(ocp, self.name), opts, self.name)
        rows, terminal = ocp.path_rows, ocp.terminal_rows
        # Hard rows have a soft re-solve (the fallback); declared soft rows are priced in every problem.
        self._has_hard_rows = bool((~rows.soft).any() or (~terminal.soft).any())
        self._problems: dict[tuple[int, bool, str], CompiledProblem] = {}

    @property
    def data(self) -> LinearQuadraticData:
        """The linear-quadratic tables of the parameter table in effect."""
        return self.builder.data

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Assign the new reference to every compiled problem's parameters (rebuilt only if the structure moves)."""
        if not self.builder.set_data(linear_quadratic_data(self.ocp, self.name, table)):
            self._problems = {}  # the new table changes the model's structure, not only its numbers
            return
        for prob in self._problems.values():
            if prob.direct is not None:
                prob.direct.forget()  # b and q move: found again at the next solve
            self.builder.update(prob)

    def _get(self, i: int, soft: bool = False, solver: str | None = None) -> CompiledProblem:
        """The compiled problem of phase offset ``i`` (hard or soft) for ``solver`` (default ``qp_solver``)."""
        # One compiled copy per solver: cvxpy would recompile a problem whose solver changes between calls.
        key = (i, soft, solver or self.qp_solver)
        prob = self._problems.get(key)
        if prob is None:
            prob = self._problems[key] = self.builder.build(i, soft)
            self.build_count += 1
            if self._statuses and key[2] == "CLARABEL":
                prob.direct = ClarabelDirect(prob.problem, prob.x0, prob.U, self._statuses)
        return prob

    @property
    def direct_resolves(self) -> dict[tuple[int, bool, str], bool | None]:
        """Per compiled problem with direct re-solves on, keyed ``(phase offset, soft, solver)``: whether it uses them.

        ``True``: it re-solves directly; ``False``: the check keeps ``Problem.solve``; ``None``: not
        checked yet (before its first optimal solve under the current parameter table).
        """
        return {
            key: (prob.direct.data is not None) if prob.direct.checked else None
            for key, prob in self._problems.items()
            if prob.direct is not None
        }

    def problem(self, start_sample: int, soft: bool = False) -> Any:
        """The cvxpy problem (``cvxpy.Problem``) of ``start_sample``'s phase offset, hard or soft, for ``qp_solver``."""
        return self._get(self.ocp.horizon_offset(start_sample), soft).problem

    def _prepare(self, offsets: list[int]) -> str:
        """Build and canonicalise every problem a later call from ``offsets`` may need.

        The hard problem, the soft re-solve where there are hard constraint rows (path or
        terminal), and both again for ``retry_qp_solver`` where a retry is set; otherwise each is
        compiled at its first use, inside that call.
        """
        solvers = [self.qp_solver] + ([self.retry_qp_solver] if self.retry_qp_solver else [])
        for i in offsets:
            for soft in (False, True) if self._has_hard_rows else (False,):
                for solver in solvers:
                    prob = self._get(i, soft, solver)
                    if not prob.compiled:
                        self._solve(prob, solver, self.ocp.initial_state)
        return f"{len(self._problems)} problems"

    # ------------------------------------------------------------------ the pipeline's attempt
    def attempt(
        self, kind: AttemptKind, x0: NDArray, start: int, guess: Any, hard: Attempt | None = None, in_loop: bool = False
    ) -> Attempt:
        """The hard (or soft) problem with ``qp_solver``, then with ``retry_qp_solver`` unless certified infeasible."""
        soft = kind == "soft"
        prefix = "soft_" if soft else ""
        i = self.ocp.horizon_offset(start)
        U, status, raw, iterations, seconds = self._solve(self._get(i, soft), self.qp_solver, x0)
        stats: dict[str, Any] = {"soft_cvx_status": raw} if soft else {"qp_solver": self.qp_solver, "cvx_status": raw}
        # A certified infeasibility is not retried; an inaccurate one ("infeasible_inaccurate") is.
        if self.retry_qp_solver is not None and raw != "infeasible" and not self._usable(U):
            retry = self.retry_qp_solver
            U, status, raw, more, inside = self._solve(self._get(i, soft, retry), retry, x0)
            iterations, seconds = iterations + more, seconds + inside
            stats[prefix + "retry_cvx_status"] = raw
            stats[prefix + "retry_qp_solver"] = retry
        return Attempt(U, status, raw, iterations, seconds, stats=stats, note="the solve failed")

    def has_soft_problem(self, hard: Attempt) -> bool:
        """Whether the problem has hard rows (path or terminal): then a softened problem follows a failed hard one."""
        return self._has_hard_rows

    def _usable(self, U: np.ndarray | None) -> bool:
        """Whether a solve's controls are finite and in the control box within ``box_tolerance`` (else a retry)."""
        return U is not None and bool(np.abs(U - np.clip(U, self.ocp.u_lb, self.ocp.u_ub)).max() <= self.box_tolerance)

    def _solve(self, prob: CompiledProblem, solver: str, x0: np.ndarray) -> _Run:
        """Solve one compiled problem from ``x0`` with ``solver``: directly where it can, else by ``Problem.solve``.

        The controls only for a converged (``optimal``) answer: cvxpy's inaccurate statuses
        (``optimal_inaccurate``, ``user_limit``, ...) are unverified, so they are failures here (and
        a reason to retry), never a success.
        """
        prob.x0.value = x0
        direct = prob.direct
        outcome = direct.resolve() if direct is not None else None
        if outcome is None:
            t = time.perf_counter()
            try:
                outcome = self._through_cvxpy(prob, solver)
            except self._solver_error as exc:
                return None, Status.NUMERICAL_ERROR, f"SolverError: {exc}", 0, time.perf_counter() - t
            wall = time.perf_counter() - t
            if not prob.compiled:
                prob.compiled = True
                self.logger.info(
                    "%s: compiled the %s problem of phase offset %d for %s (first solve) in %.3f s",
                    self.name,
                    "soft" if prob.soft else "hard",
                    prob.layout.start_sample,
                    solver,
                    wall,
                )
            # The solver's own time where cvxpy states it, never more than the wall time around it.
            outcome = (*outcome[:3], wall if outcome[3] is None else min(outcome[3], wall))
            if direct is not None and not direct.checked and outcome[0] == "optimal":
                self._check_direct(prob)
        raw, U, iterations, seconds = outcome
        status = cvx_status(raw)
        if not status.success or U is None:
            return None, status if not status.success else Status.NUMERICAL_ERROR, raw, iterations, seconds
        return np.asarray(U, dtype=float), status, raw, iterations, seconds

    def _through_cvxpy(self, prob: CompiledProblem, solver: str) -> tuple[str, Any, int, float | None]:
        """``Problem.solve`` with ``solver``, through the direct re-solves' watch where ``prob`` has them."""
        if prob.direct is None:
            return self._problem_solve(prob, solver)
        return prob.direct.through_cvxpy(lambda: self._problem_solve(prob, solver))

    def _problem_solve(self, prob: CompiledProblem, solver: str) -> tuple[str, Any, int, float | None]:
        """``Problem.solve`` with ``solver``: (cvxpy's status, U, iterations, solve time or None).

        Raises cvxpy's ``SolverError`` where the solver fails.
        """
        prob.problem.solve(solver=solver, warm_start=self._warm_start, **self._solve_kwargs[solver, prob.soft])
        info = prob.problem.solver_stats
        iterations = int(info.num_iters or 0) if info is not None else 0
        inside = None if info is None or info.solve_time is None else float(info.solve_time)
        return prob.problem.status, prob.U.value, iterations, inside

    def _check_direct(self, prob: CompiledProblem) -> None:
        """Let ``prob`` re-solve directly from now on if that gives ``Problem.solve``'s answers to the bit."""
        why = prob.direct.check(lambda: self._problem_solve(prob, "CLARABEL"))
        if why:
            self.logger.debug(
                "%s: the %s problem of offset %d re-solves through Problem.solve (%s)",
                self.name,
                "soft" if prob.soft else "hard",
                prob.layout.start_sample,
                why,
            )
