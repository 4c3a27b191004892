"""Backend ``cvxpy-mpc``: the same linear MPC as ``osqp-mpc``, written as a careful cvxpy user would.

This is the seed paper's "CVX" comparator, made a fair one: the same horizon, costs,
constraints and phase resets as ``osqp-mpc``, but in cvxpy's modelling layer, with

- vectorised expressions (no Python loop over the horizon in the model);
- ``cp.Parameter``s for the measured state and for the reference (as it enters the cost's
  linear terms), so each problem is canonicalised once and re-solved with new parameter
  values (DPP compliant);
- one problem per phase offset (the reset rows move with the offset), built lazily;
- warm starts (``warm_start=True``: cvxpy hands OSQP only the changed vectors).

The formulation is the sparse one (states and controls as variables, dynamics as equality
constraints), which is what a cvxpy user writes; the condensed formulation lives in
``osqp-mpc``. On infeasible hard constraints a soft problem (slacks under the same exact L1
penalty as ``osqp-mpc``) is solved and the answer flagged ``Status.SOFT_FALLBACK``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.problem import OCP
from ocp_toolbox.solver import RowwiseController, Solution, Solver, check_options, safe_control
from ocp_toolbox.status import Status
from solvers.osqp_mpc.condense import LinearQuadraticData, linear_quadratic_data

__all__ = ["CvxpyMPC", "CvxpyMPCController"]

_OPTIONS: dict[str, Any] = {
    "cvx_solver": "OSQP",
    "eps": 1e-7,
    "max_iter": 10000,
    "warm_start": True,
    "soft_penalty": 1e3,
    "soft_quadratic": 1.0,
    "box_tolerance": 1e-6,
    "solver_options": None,
}

# Tolerance keywords of cvxpy's solver interfaces, so ``eps`` means the same for each.
_TOLERANCES = {
    "OSQP": {"eps_abs": None, "eps_rel": None},  # cvxpy turns polishing on itself
    "PROXQP": {"eps_abs": None},
    "PIQP": {"eps_abs": None, "eps_rel": None},
    "CLARABEL": {"tol_gap_abs": None, "tol_gap_rel": None, "tol_feas": None},
    "SCS": {"eps_abs": None, "eps_rel": None},
}
_ITERATIONS = {"OSQP": "max_iter", "PROXQP": "max_iter", "PIQP": "max_iter", "CLARABEL": "max_iter", "SCS": "max_iters"}


def _factor(H: np.ndarray) -> np.ndarray:
    """``L`` with ``L L^T = H`` for a symmetric positive semi-definite ``H`` (columns of zero weight dropped)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = w > 1e-12 * max(1.0, float(np.abs(w).max(initial=0.0)))
    return V[:, keep] * np.sqrt(w[keep])


@dataclass
class _Problem:
    """One compiled cvxpy problem (one phase offset, hard or soft)."""

    problem: Any
    x0: Any
    X: Any
    U: Any
    soft: bool


class CvxpyMPC(Solver):
    """Linear MPC across phase resets in cvxpy: parameterised, vectorised, warm started, one problem per offset.

    Parameters
    ----------
    ocp : OCP
        Affine dynamics and reset, convex quadratic costs, path constraints affine in the state.
    horizon : int, optional
        Horizon in samples (default one phase).
    cvx_solver : str
        cvxpy solver name (default ``"OSQP"``, the paper's comparison; ``"CLARABEL"``,
        ``"PIQP"``, ``"PROXQP"``, ... where installed).
    eps : float
        Solver tolerance (mapped onto the solver's own keywords).
    max_iter : int
        Iteration limit.
    warm_start : bool
        cvxpy's ``warm_start`` (re-use the solver's set-up and last solution).
    soft_penalty, soft_quadratic : float
        Exact L1 penalty and small quadratic weight of the slacks of the soft re-solve.
    box_tolerance : float
        Answers further outside the control box are refused; closer ones are clipped into it.
    solver_options : dict, optional
        Extra keywords for ``Problem.solve``.
    """

    name = "cvxpy-mpc"
    description = "the same linear MPC in cvxpy (parameterised, vectorised, warm started): the paper's CVX comparator"
    requires = ("cvxpy",)

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon)
        import cvxpy as cp

        self._cp = cp
        opts = check_options(self.name, options, _OPTIONS)
        solver = str(opts["cvx_solver"]).upper()
        if solver not in cp.installed_solvers():
            raise SolverOptionError(
                f"{self.name}: cvx_solver {opts['cvx_solver']!r} is not installed for cvxpy; choose one of "
                f"{', '.join(cp.installed_solvers())}."
            )
        for key in ("eps", "soft_penalty", "soft_quadratic", "box_tolerance"):
            value = opts[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise SolverOptionError(f"{self.name}: {key} must be a positive finite number; got {value!r}.")
        extra = opts["solver_options"]
        if extra is not None and not isinstance(extra, dict):
            raise SolverOptionError(f"{self.name}: solver_options must be a dict of keywords; got {extra!r}.")
        self.options = opts
        self.cvx_solver = solver
        kwargs: dict[str, Any] = {}
        for key, value in _TOLERANCES.get(solver, {}).items():
            kwargs[key] = float(opts["eps"]) if value is None else value
        if solver in _ITERATIONS:
            kwargs[_ITERATIONS[solver]] = int(opts["max_iter"])
        kwargs.update(extra or {})
        self._solve_kwargs = kwargs
        self.data: LinearQuadraticData = linear_quadratic_data(ocp, self.name)
        self._Lr = _factor(ocp.dt * self.data.running.hessian)
        self._Ln = _factor(self.data.terminal.hessian)
        self._problems: dict[tuple[int, bool], _Problem] = {}

    @classmethod
    def check_problem(cls, ocp: OCP) -> None:
        """Raise :class:`UnsupportedProblemError` unless ``ocp`` is affine with convex quadratic costs."""
        linear_quadratic_data(ocp, cls.name)

    # ------------------------------------------------------------------ model
    def _build(self, i: int, soft: bool) -> _Problem:
        cp, ocp, data, H = self._cp, self.ocp, self.data, self.horizon
        nx, nu, N, dt = ocp.nx, ocp.nu, ocp.N, ocp.dt
        layout = ocp.horizon_layout(i, H)
        A, B, c = data.dynamics.A, data.dynamics.B, data.dynamics.c
        S, s = data.reset.A, data.reset.c

        X = cp.Variable((H + 1, nx), name="x")
        U = cp.Variable((H, nu), name="u")
        x0 = cp.Parameter(nx, name="x0")
        # The reference, as it enters the cost: linear terms of the running cost per step and of
        # the terminal cost per terminal state (each a function of the reference row).
        ref_run = cp.Parameter((H, nx + nu), name="reference_running")
        ref_run.value = dt * data.running_linear[layout.sample]
        term_rows = np.flatnonzero(layout.phase_end)
        term_samples = [N] * len(term_rows)
        Y = X[:-1] @ A.T + U @ B.T + np.broadcast_to(c, (H, nx))  # next states before any reset
        terminal_states = [Y[term_rows]] if len(term_rows) else []
        if not layout.ends_on_phase_end:
            terminal_states.append(X[H : H + 1])
            term_samples.append(layout.final_sample)
        T = cp.vstack(terminal_states) if len(terminal_states) > 1 else terminal_states[0]
        ref_term = cp.Parameter((len(term_samples), nx), name="reference_terminal")
        ref_term.value = data.terminal_linear[term_samples]

        reset_rows = term_rows[term_rows < H - 1]
        plain_rows = np.setdiff1d(np.arange(H), reset_rows)
        constraints = [X[0] == x0, X[1:][plain_rows] == Y[plain_rows]]
        if len(reset_rows):
            constraints.append(X[1:][reset_rows] == Y[reset_rows] @ S.T + np.broadcast_to(s, (len(reset_rows), nx)))
        for lo, hi, cols in ((ocp.u_lb, None, np.isfinite(ocp.u_lb)), (None, ocp.u_ub, np.isfinite(ocp.u_ub))):
            if cols.any():
                idx = np.flatnonzero(cols)
                if lo is not None:
                    constraints.append(U[:, idx] >= np.broadcast_to(lo[idx], (H, len(idx))))
                else:
                    constraints.append(U[:, idx] <= np.broadcast_to(hi[idx], (H, len(idx))))

        Z = cp.hstack([X[:-1], U])
        objective = 0.5 * cp.sum_squares(Z @ self._Lr) + cp.sum(cp.multiply(ref_run, Z))
        objective += 0.5 * cp.sum_squares(T @ self._Ln) + cp.sum(cp.multiply(ref_term, T))

        if ocp.nh:
            samples = np.array([*layout.sample[1:], layout.final_sample])
            J = data.path_jacobian[samples]
            h0 = data.path_offset[samples]
            slack = cp.Variable((H, ocp.nh), nonneg=True, name="slack") if soft else None
            if np.allclose(J, J[:1]):
                Hx = X[1:] @ J[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per sample
                Hx = cp.vstack([X[j + 1] @ J[j].T for j in range(H)]) + h0
            for bound, sign in ((ocp.h_lb, 1.0), (ocp.h_ub, -1.0)):
                cols = np.flatnonzero(np.isfinite(bound))
                if not len(cols):
                    continue
                lhs = sign * (Hx[:, cols] - np.broadcast_to(bound[cols], (H, len(cols))))
                constraints.append(lhs >= (-slack[:, cols] if soft else 0))
            if soft:
                objective += self.options["soft_penalty"] * cp.sum(slack)
                objective += 0.5 * self.options["soft_quadratic"] * cp.sum_squares(slack)
        problem = cp.Problem(cp.Minimize(objective), constraints)
        if not problem.is_dcp(dpp=True):  # pragma: no cover - guards the model against edits
            raise SolverOptionError(f"{self.name}: the model is not DPP; it would be recompiled at every call.")
        return _Problem(problem, x0, X, U, soft)

    def _get(self, i: int, soft: bool = False) -> _Problem:
        key = (i, soft)
        prob = self._problems.get(key)
        if prob is None:
            prob = self._problems[key] = self._build(i, soft)
        return prob

    def prepare(self, offsets: Any = None) -> float:
        """Build and canonicalise the problems of ``offsets`` (default all ``N``) now; returns seconds spent."""
        t0 = time.perf_counter()
        for i in range(self.ocp.N) if offsets is None else offsets:
            prob = self._get(int(i) % self.ocp.N)
            prob.x0.value = self.ocp.initial_state
            self._run(prob)
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ solving
    def _run(self, prob: _Problem) -> tuple[np.ndarray | None, Status, str]:
        cp = self._cp
        try:
            prob.problem.solve(
                solver=self.cvx_solver, warm_start=bool(self.options["warm_start"]), **self._solve_kwargs
            )
        except cp.error.SolverError as exc:
            return None, Status.NUMERICAL_ERROR, f"SolverError: {exc}"
        status = prob.problem.status
        if status == cp.OPTIMAL:
            result = Status.SOLVED
        elif status == cp.OPTIMAL_INACCURATE:
            result = Status.SOLVED_INACCURATE
        elif status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            result = Status.INFEASIBLE
        elif status == cp.USER_LIMIT:
            result = Status.ITERATION_LIMIT
        else:
            result = Status.NUMERICAL_ERROR
        if not result.success or prob.U.value is None:
            return None, result if not result.success else Status.NUMERICAL_ERROR, str(status)
        U = np.asarray(prob.U.value, dtype=float)
        V = np.clip(U, self.ocp.u_lb, self.ocp.u_ub)
        if not np.abs(U - V).max() <= self.options["box_tolerance"]:
            return None, Status.NUMERICAL_ERROR, f"{status} (answer outside the control box)"
        return V, result, str(status)

    def _solve_u(self, x0: np.ndarray, i: int) -> tuple[np.ndarray | None, Status, dict[str, Any]]:
        """Controls ``(H, nu)`` from ``x0`` at phase offset ``i``: the hard problem, else the soft one."""
        prob = self._get(i)
        prob.x0.value = x0
        U, status, raw = self._run(prob)
        stats: dict[str, Any] = {"cvx_status": raw}
        if U is not None:
            stats["violation"] = 0.0
            return U, status, stats
        if not self.ocp.nh:
            return None, status, stats
        soft = self._get(i, soft=True)
        soft.x0.value = x0
        U, sstatus, sraw = self._run(soft)
        stats.update({"hard_status": status.value, "soft_cvx_status": sraw})
        if U is None:
            return None, sstatus, stats
        X, _ = self.ocp.plan_cost(x0, U, i)
        stats["violation"] = self._violation(X, i)
        return U, Status.SOFT_FALLBACK, stats

    def _violation(self, X: np.ndarray, i: int) -> float:
        ocp = self.ocp
        layout = ocp.horizon_layout(i, self.horizon)
        samples = [*layout.sample[1:], layout.final_sample]
        worst = 0.0
        for j, smp in enumerate(samples):
            h = np.array(ocp.path_constraints(X[j + 1], ocp.parameter(smp))).reshape(-1)
            worst = max(worst, float(np.max(ocp.h_lb - h, initial=0.0)), float(np.max(h - ocp.h_ub, initial=0.0)))
        return worst

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        i = int(start_sample) % self.ocp.N
        U, status, stats = self._solve_u(x0, i)
        stats["cvx_solver"] = self.cvx_solver
        if U is None:
            U = np.tile(safe_control(self.ocp), (self.horizon, 1))
            stats["note"] = "the solve failed; the plan holds the safe control (zero projected onto the box)"
        X, cost = self.ocp.plan_cost(x0, U, i)
        return Solution(X, U, cost, status, time.perf_counter() - t0, stats=stats, start_sample=i)

    def controller(self) -> CvxpyMPCController:
        """Receding-horizon feedback: set the state parameter, re-solve, apply the first control."""
        return CvxpyMPCController(self)


class CvxpyMPCController(RowwiseController):
    """Receding-horizon control on the compiled cvxpy problems (no plan pricing inside a call).

    A failed solve applies the next control of the row's last good plan, else the safe
    control, and reports ``Status.SAFE_FALLBACK``.
    """

    def __init__(self, solver: CvxpyMPC) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        self.reset()

    def reset(self) -> None:
        """Forget the stored plans."""
        self._plans: dict[int, tuple[int, np.ndarray]] = {}
        self.last_status = ()

    def _row(self, x: np.ndarray, k: int, b: int) -> tuple[np.ndarray, Status]:
        U, status, _ = self.solver._solve_u(x, k % self.ocp.N)
        if U is not None:
            self._plans[b] = (k, U)
            return U[0].copy(), status
        return self._fallback(b, k), Status.SAFE_FALLBACK

    def _fallback(self, b: int, k: int) -> np.ndarray:
        plan = self._plans.get(b)
        if plan is not None and 0 <= k - plan[0] < self.solver.horizon:
            return plan[1][k - plan[0]].copy()
        return safe_control(self.ocp)
