"""The SQP driver of ``osqp-mpc`` for problems that are not affine-quadratic: solve, RTI, preparation.

:class:`SQPDriver` owns the compiled horizon model (:class:`~solvers.osqp_mpc.linearize.HorizonModel`,
one per solver), one :class:`~solvers.osqp_mpc.sqp.SQPWorkspace` per phase offset and one set-up QP
adapter per offset whose matrices are replaced at each iteration (``update_matrices``: no new
workspace). Each QP is solved by the solver's :class:`~solvers.osqp_mpc.qp_workspace.QPWorkspace`
(``solve_elastic``: a QP that fails takes the soft QP the linear MPC falls back to), and a plan leaves
only with finite controls in the box.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ocp_toolbox.contract.solution import guessed_plan, safe_control
from ocp_toolbox.contract.status import Status
from ocp_toolbox.contract.workspace import ProblemCache
from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.model.problem import OCP
from ocp_toolbox.model.targets import terminal_minimizer

from .linearize import HessianKind, HorizonModel, RowMultipliers, resolve_hessian, shift_rows
from .offsets import QPOffset
from .options import PLAIN_GUESSES, OSQPMPCOptions
from .qp_workspace import QPWorkspace
from .sparse_qp import SparseStageQP
from .sqp import Iterate, Linearization, SQPWorkspace
from .sqp_condense import HorizonRows

__all__ = ["SQPDriver"]

logger = logging.getLogger("ocp_toolbox.solvers.osqp_mpc")

#: The compiled horizon models of osqp-mpc, per problem, by (horizon, Hessian, jit): shared by its solvers.
HORIZON_MODELS: ProblemCache[HorizonModel] = ProblemCache("osqp-mpc")

# Line search: Armijo constant, smallest step, backtracking factor, the merit's relative round-off.
_ARMIJO, _MIN_STEP, _BACKTRACK, _ROUNDOFF = 1e-4, 1e-6, 0.5, 1e-13
_RHO_MIN = 1.0  # the merit's smallest penalty on defects and violations
_NONMONOTONE = 5  # iterates the line search's reference merit looks back over


class SQPDriver:
    """SQP to convergence, and the real-time iteration, on the condensed QPs of a problem's linearisations.

    Parameters
    ----------
    ocp : OCP
    horizon : int
    options : OSQPMPCOptions
        The solver's options (Hessian, tolerances, iteration limits, cold start, ``jit``).
    qp : QPWorkspace
        Sets up and solves the QPs (the solver's, shared with nothing else).
    name : str
        The backend's name, for messages and log lines.
    count_build : callable
        Called once for each compiled object (the solver's ``build_count``).
    """

    def __init__(
        self,
        ocp: OCP,
        horizon: int,
        options: OSQPMPCOptions,
        qp: QPWorkspace,
        name: str,
        count_build: Callable[[], None],
    ) -> None:
        self.ocp, self.H, self.name = ocp, int(horizon), name
        self.qp = qp
        self.initial_guess = options.initial_guess
        self.restart_from: str | None = options.restart_from
        self.restart_after = int(options.restart_after)
        self.soft_penalty = float(options.soft_penalty)  # the soft QP's L1 price: the merit's penalty on its steps
        self.guessers: dict[str, Any] = {}  # the backends whose plans start SQP, by name (built once)
        if isinstance(self.initial_guess, str) and self.initial_guess not in PLAIN_GUESSES:
            # Built here, so a backend that refuses the problem says so when this solver is built.
            self.guessers[self.initial_guess] = self._guesser(self.initial_guess)
        self.last_guess: dict[str, Any] = {}  # how that backend's last solve went, for the stats
        self.parameter_values: np.ndarray = ocp.parameter_values
        opts = options
        self.hessian: HessianKind = resolve_hessian(opts.hessian, ocp)
        running, terminal = ocp.least_squares_costs()
        # A Gauss-Newton model of residuals and a convex quadratic rest is positive semi-definite as it is.
        psd = self.hessian == "gauss-newton" and running.is_least_squares and terminal.is_least_squares
        self.pd_floor: float | None = None if psd else float(opts.hessian_floor)
        self.rows = HorizonRows.of(ocp)
        jit = bool(opts.jit)
        rows = self.rows
        has_rows = bool(rows.state.size or rows.mixed.size or rows.terminal.size)
        # The QP's duals are read where they enter the costates (the exact Hessian's).
        self.uses_multipliers = has_rows and self.hessian == "exact"
        qp.wants_duals = self.uses_multipliers  # before any adapter is set up: they are built on first use
        #: The stage-wise QP on HPIPM (qp_solver="hpipm"), one per offset; the condensed QP serves what it cannot.
        self.sparse = opts.stage_wise_qp
        self._sparse_qps: dict[int, SparseStageQP] = {}
        self._hpipm_settings = dict(opts.solver_options or {}) if self.sparse else {}

        def build() -> HorizonModel:
            t0 = time.perf_counter()
            try:
                model = HorizonModel(ocp, self.H, self.hessian, rows.state, rows.mixed, rows.terminal, jit=jit)
            except RuntimeError as exc:
                if not jit:
                    raise
                raise SolverOptionError(
                    f"osqp-mpc: jit=True could not compile the horizon model with gcc ({exc}); "
                    "put gcc on PATH, or use jit=False."
                ) from exc
            count_build()
            logger.info(
                "%s: compiled the horizon model of %r (H = %d, %s Hessian%s) in %.3f s",
                name,
                ocp.name,
                self.H,
                self.hessian,
                ", C code" if jit else "",
                time.perf_counter() - t0,
            )
            return model

        # Kept per problem by the backend: later solvers of the same horizon and Hessian reuse the compiled functions.
        self.model: HorizonModel = HORIZON_MODELS.get(ocp, (self.H, self.hessian, jit), build)
        self.kkt_tol = float(opts.kkt_tol)
        self.max_iter = int(opts.sqp_max_iter)
        self.per_call = int(opts.sqp_iterations_per_call)
        self._workspaces: dict[int, SQPWorkspace] = {}
        self._qps: dict[int, QPOffset] = {}
        self._table: np.ndarray | None = None
        self._safe = safe_control(ocp)
        self._targets: dict[int, np.ndarray | None] = {}  # terminal-cost minimisers per parameter row

    # ------------------------------------------------------------------ set-up
    def workspace(self, i: int) -> SQPWorkspace:
        """The workspace of phase offset ``i`` (built on first use)."""
        ws = self._workspaces.get(i)
        if ws is None:
            ws = SQPWorkspace(self.ocp, self.H, i, self.model, self.rows, self.hessian, self.pd_floor)
            ws.set_table(self._table)
            self._workspaces[i] = ws
        return ws

    def set_table(self, table: np.ndarray) -> None:
        """Follow a new parameter table (the workspaces read their rows from it; nothing is recompiled)."""
        self._table = table
        self.parameter_values = table
        self._targets = {}
        for ws in self._workspaces.values():
            ws.set_table(table)

    def _qp_offset(self, lin: Linearization) -> QPOffset:
        """The set-up QP adapter of the linearisation's offset, given the linearisation's matrices."""
        i, qp = lin.start_sample, lin.qp
        off = self._qps.get(i)
        if off is not None and off.loaded is lin:
            return off
        try:
            if off is not None and off.qp.n == qp.n and off.qp.m == qp.m:
                off.hard.update_matrices(qp.P, qp.C)
                off.qp, off.soft_stale = qp, True  # the soft QP takes these matrices where it is needed
            else:
                off = self.qp.setup(qp, self.ocp.initial_state, dense_pattern=True)
                self._qps[i] = off
        except SolverOptionError as exc:  # the QP solver refused these matrices: a failed QP, not an error
            self._qps.pop(i, None)
            lin.unusable = f"the QP solver refused the linearisation's matrices ({exc})"
            return None
        off.loaded = lin
        return off

    # ------------------------------------------------------------------ guesses and shifts
    def cold_start(self, x0: np.ndarray, start_sample: int) -> tuple[np.ndarray, np.ndarray]:
        """The cold-start plan ``(X, U)`` of the option ``initial_guess``."""
        ocp, H = self.ocp, self.H
        guess = self.initial_guess
        U = np.tile(self._safe, (H, 1))
        if isinstance(guess, str) and guess not in PLAIN_GUESSES:
            plan = self._backend_plan(guess, x0, start_sample)
            if plan is not None:
                return plan
            guess = "terminal"
        if callable(guess):
            Xg, Ug = guessed_plan(self.name, guess, ocp, x0, start_sample, H)
            return np.vstack([x0, Xg]), Ug
        if guess == "rollout":
            X, _ = ocp.plan_cost(x0, U, start_sample, self.parameter_values)
            if np.isfinite(X).all():
                return X, U
        if guess == "terminal":
            layout = ocp.horizon_layout(start_sample, H)
            row = layout.final_sample if layout.final_row >= 0 else int(layout.state_row[-1])
            target = self._targets.get(row, False)
            if target is False:
                target = self._targets[row] = terminal_minimizer(ocp, self.parameter_values[row])
            if target is not None:
                s = (np.arange(H + 1) / H)[:, None]
                return (1.0 - s) * x0 + s * target, U
        return np.tile(x0, (H + 1, 1)), U

    def _guesser(self, name: str) -> Any:
        """Backend ``name`` on this problem and horizon, with its defaults (through the registry: no backend imports
        another)."""
        from ocp_toolbox.contract.registry import make_solver

        return make_solver(name, self.ocp, horizon=self.H)

    def _backend_plan(self, name: str, x0: np.ndarray, start_sample: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The plan of backend ``name``'s ``solve()`` of this problem and horizon from ``x0``, ``None`` where it fails.

        A plan it reports as an answer of the hard problem (solved, solved inaccurately) and finite
        is taken; ``last_guess`` says how its solve went (for the stats) and, where no plan is
        taken, why.
        """
        solver = self.guessers.get(name)
        if solver is None:
            try:
                solver = self.guessers[name] = self._guesser(name)
            except Exception as exc:  # a backend that refuses the problem: no plan, and the reason
                self.last_guess = {"guess_solver": name, "note": f"{name} could not be built: {exc}"}
                return None
        if solver.parameter_values is not self.parameter_values:
            solver.set_parameter_values(self.parameter_values)
        t0 = time.perf_counter()
        sol = solver.solve(x0, start_sample)
        seconds = time.perf_counter() - t0
        answered = sol.status in (Status.SOLVED, Status.SOLVED_INACCURATE)  # not a softened problem's plan
        usable = answered and np.isfinite(sol.x).all() and np.isfinite(sol.u).all()
        self.last_guess = {"guess_solver": name, "guess_status": str(sol.status), "guess_time": seconds}
        if not usable:
            self.last_guess["note"] = f"the {name} plan ended {sol.status}: not taken"
            return None
        return np.asarray(sol.x, dtype=float), np.asarray(sol.u, dtype=float)

    def reaches(self, it: Iterate, k: int) -> bool:
        """Whether the iterate's plan covers global sample ``k`` (so that :meth:`shifted` can move it there)."""
        return 0 <= int(k) - it.sample < self.H

    def shifted(self, it: Iterate, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Any] | None:
        """The iterate moved to start at global sample ``k`` (its last node and control repeated), or ``None``.

        Returns ``(X, U, nu_y, lam_r, mu)``, the arguments :meth:`sqp` takes after ``x0, k``.
        """
        if not self.reaches(it, k):
            return None
        s = int(k) - it.sample
        if s == 0:
            return it.X, it.U, it.nu_y, it.lam_r, it.mu

        mu = None if it.mu is None else it.mu.shifted(s)
        return shift_rows(it.X, s), shift_rows(it.U, s), shift_rows(it.nu_y, s), shift_rows(it.lam_r, s), mu

    # ------------------------------------------------------------------ one QP about a plan
    def _sparse_qp(self, lin: Linearization) -> SparseStageQP:
        """The stage-wise QP of the linearisation's offset (built on first use)."""
        i = lin.start_sample
        sqp = self._sparse_qps.get(i)
        if sqp is None:
            sqp = SparseStageQP(self.ocp, self.H, self.workspace(i).layout, self.rows, self._hpipm_settings)
            self._sparse_qps[i] = sqp
        return sqp

    def _sparse_data(self, lin: Linearization) -> dict[str, Any]:
        """The stage-wise QP's data of ``lin`` (assembled once per linearisation)."""
        data = lin.extra.get("sparse")
        if data is None:
            data = self._sparse_qp(lin).assemble(lin.stages, lin.nodes, lin.X, lin.U)
            lin.extra["sparse"] = data
        return data

    def solve_qp(
        self, lin: Linearization, x0: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, Status, dict[str, Any], RowMultipliers | None]:
        """The QP of ``lin`` from ``x0``: its states and controls ``(X, U)`` (``None`` on failure), status, stats,
        and the rows' multipliers (``None`` where the QP solver gives no duals).

        The controls are clipped into the box (the QP holds it as rows, met to ``row_tolerance``).
        """
        note = ""
        if self.sparse and not lin.unusable:
            X, U, status, stats = self._sparse_qp(lin).solve(self._sparse_data(lin), x0)
            if U is not None:
                return X, U, status, stats, None  # no row duals through this interface (see sparse_qp)
            # What HPIPM did not solve (an infeasible linearisation, Riccati blocks not positive definite) goes to
            # the condensed QP, with its soft fallback and regularisation.
            note = f"HPIPM ended {status} ({stats['solver_status']}); solved condensed"
        if lin.qp is None and not lin.unusable:
            self.workspace(lin.start_sample).condense(lin)
        off = None if lin.unusable else self._qp_offset(lin)
        if off is None:
            stats = {"note": lin.unusable, "iterations": 0, "violation": np.inf}
            return None, None, Status.NUMERICAL_ERROR, stats, None
        V, status, stats, duals = self.qp.solve_elastic(off, x0)
        if note:
            stats["note"] = note
        if V is None:
            return None, None, status, stats, None
        qp = lin.qp
        w = qp.augmented(x0, V)
        U = np.maximum((qp.controls @ w).reshape(self.H, self.ocp.nu), self.ocp.u_lb)
        np.minimum(U, self.ocp.u_ub, out=U)  # into the box (np.clip's wrapper costs microseconds a call)
        X = (qp.states @ w).reshape(self.H + 1, self.ocp.nx)
        mu = self.workspace(lin.start_sample).row_multipliers(lin, duals) if self.uses_multipliers else None
        return X, U, status, stats, mu

    # ------------------------------------------------------------------ SQP
    def sqp(
        self,
        x0: np.ndarray,
        k: int,
        X: np.ndarray,
        U: np.ndarray,
        nu_y: np.ndarray,
        lam_r: np.ndarray,
        mu: RowMultipliers | None,
        max_iter: int,
    ) -> tuple[Iterate, Status, dict[str, Any]]:
        """SQP from the plan ``(X, U)`` with ``X[0]`` set to ``x0``, at most ``max_iter`` iterations.

        ``nu_y``, ``lam_r`` and ``mu`` are the multiplier estimates to start from (the costates, the
        rows'; ``mu=None``: zero). Returns the last iterate, ``SOLVED`` when its KKT residual is below
        ``kkt_tol`` (or a failed QP's status, or ``ITERATION_LIMIT``) and the stats
        (``sqp_iterations``, ``qp_iterations``, ``kkt_residual``, ``kkt_history`` (the residual of
        each iterate), ``line_search_steps``, ``merit_penalty``, times).
        """
        i = self.ocp.horizon_offset(k)
        ws = self.workspace(i)
        X = np.array(X, dtype=float)
        X[0] = x0
        U = np.array(U, dtype=float)
        rho = _RHO_MIN
        history: list[tuple[float, float, float]] = []  # (cost, defects, row violations) of the last iterates
        stats: dict[str, Any] = {"sqp_iterations": 0, "qp_iterations": 0, "line_search_steps": 0}
        kkt_history: list[float] = []
        t_lin = t_qp = 0.0
        status, kkt, soft = Status.ITERATION_LIMIT, np.inf, False
        lin = ws.linearize(X, U, nu_y, lam_r, condense=not self.sparse)
        for _ in range(max_iter):
            t_lin += lin.seconds
            t = time.perf_counter()
            Xq, Uq, qp_status, qp_stats, mu_qp = self.solve_qp(lin, x0)
            t_qp += time.perf_counter() - t
            stats["sqp_iterations"] += 1
            stats["qp_iterations"] += int(qp_stats.get("iterations", 0))
            stats["qp_status"] = str(qp_status)
            if Uq is None:
                status = qp_status if not qp_status.success else Status.NUMERICAL_ERROR
                break
            soft = qp_status is Status.SOFT_FALLBACK
            cost, defects, hard, defect_max, hard_max = lin.merit_parts
            model_change, stationarity = ws.step_model(lin, Xq, Uq)
            kkt = max(stationarity, defect_max, hard_max)
            kkt_history.append(float(kkt))
            if kkt <= self.kkt_tol and not soft:
                status = Status.SOLVED
                break
            # Merit: cost + rho (|defects|_1 + |hard rows|_1); raise rho so the QP step is a descent direction
            # (not for an infeasibility at round-off, where 2 model_change / infeas would be noise over noise).
            infeas = defects + hard
            roundoff = _ROUNDOFF * (1.0 + abs(cost))
            rho_dyn = rho_rows = rho  # the merit's penalties on the defects and on the hard rows' violations
            if soft:
                # S-l1-QP: the soft QP's step minimises the model of cost + soft_penalty |row violations|_1 with the
                # linearised dynamics exact, so the merit takes that penalty on the rows and one on the defects large
                # enough for the step to descend; the predicted reduction counts what the step leaves violated.
                if max(stationarity, defect_max, float(np.abs(Uq - U).max(initial=0.0))) <= self.kkt_tol:
                    status = Status.SOFT_FALLBACK  # the softened problem's stationary point: the rows stay violated
                    break
                rho = rho_dyn = rho_rows = max(rho, self.soft_penalty)
                remaining = ws.linearised_violation(lin, Xq, Uq)
                need = model_change + rho_rows * (remaining - hard)
                if defects > roundoff and need > 0:
                    rho_dyn = max(rho_rows, 2.0 * need / defects)
                predicted = -model_change + rho_rows * (hard - remaining) + rho_dyn * defects
            else:
                if infeas > roundoff and model_change > 0:
                    rho = rho_dyn = rho_rows = max(rho, 2.0 * model_change / infeas)
                predicted = -model_change + rho * infeas
            # Non-monotone Armijo (Grippo-Lampariello-Lucidi): against the worst merit of the last few iterates,
            # so a full step that raises the merit for a while (the Maratos effect of an exact penalty near a
            # curved constraint or defect) is still taken; convergence of the sequence is kept.
            history.append((cost, defects, hard))
            del history[:-_NONMONOTONE]
            phi0 = max(c + rho_dyn * d + rho_rows * h for c, d, h in history)
            alpha = 1.0
            dX, dU = Xq - X, Uq - U
            while True:
                c1, d1, h1, _, _ = ws.evaluate(X + alpha * dX, U + alpha * dU)
                phi = c1 + rho_dyn * d1 + rho_rows * h1
                # Armijo, with the merit's round-off allowed: a step whose decrease is below it is taken whole
                # (near the optimum the QP step still shrinks the KKT residual when the cost cannot tell).
                if np.isfinite(phi) and phi <= phi0 - _ARMIJO * alpha * max(predicted, 0.0) + roundoff:
                    break
                if alpha <= _MIN_STEP:
                    break
                alpha *= _BACKTRACK
                stats["line_search_steps"] += 1
            if logger.isEnabledFor(logging.DEBUG):
                logger.debug(
                    "%s SQP iteration %d: cost %.10g, KKT %.3g (stationarity %.3g, defect %.3g, rows %.3g), "
                    "step %.3g, rho %.3g",
                    self.name,
                    stats["sqp_iterations"],
                    cost,
                    kkt,
                    stationarity,
                    defect_max,
                    hard_max,
                    alpha,
                    rho,
                )
            X_new, U_new = X + alpha * dX, U + alpha * dU
            if self.hessian == "exact":
                nu_new, lam_new = ws.multipliers(lin, Xq, Uq, mu_qp)
                nu_y = nu_y + alpha * (nu_new - nu_y)
                lam_r = lam_r + alpha * (lam_new - lam_r)
            if mu_qp is not None:
                mu = mu_qp if mu is None else mu.toward(mu_qp, alpha)
            X, U = X_new, U_new
            lin = ws.linearize(X, U, nu_y, lam_r, condense=not self.sparse)
        stats.update(
            {
                "kkt_residual": float(kkt),
                "kkt_history": kkt_history,
                "merit_penalty": float(rho),
                "linearize_time": t_lin,
                "qp_time": t_qp,
                "hessian": self.hessian,
            }
        )
        if soft and status is Status.ITERATION_LIMIT:
            stats["note"] = "the last QPs needed the soft re-solve: the hard problem may be infeasible from x0"
        it = Iterate(int(k), X, U, nu_y, lam_r, mu)
        return it, status, stats

    def cold_iterate(self, x0: np.ndarray, k: int) -> tuple[Iterate, Status, dict[str, Any]]:
        """SQP to convergence from the cold-start plan."""
        self.last_guess = {}
        i = self.ocp.horizon_offset(k)
        X, U = self.cold_start(x0, i)
        zero = np.zeros((self.H, self.ocp.nx))
        restart = self.restart_from if self.restart_from != self.initial_guess else None
        first_budget = min(self.max_iter, self.restart_after) if restart is not None else self.max_iter
        it, status, stats = self.sqp(x0, k, X, U, zero, zero.copy(), None, first_budget)
        notes = [self.last_guess.pop("note")] if "note" in self.last_guess else []
        left = self.max_iter - stats["sqp_iterations"]
        if status is not Status.SOLVED and restart is not None and left > 0:
            # SQP has not converged from the cold start: once more from the restart backend's plan (an interior-point
            # solve finds the basin that the first plan missed, as acados users do by hand); where there is no such
            # plan, the first run goes on.
            first = f"SQP from the {self._guess_name()} guess ended {status} after {stats['sqp_iterations']} iterations"
            plan = self._backend_plan(restart, x0, i)
            if "note" in self.last_guess:
                notes.append(self.last_guess.pop("note"))
            if plan is not None:
                notes.append(f"{first}; restarted from the {restart} plan")
                stats["restarted_from"] = restart
                start = (*plan, zero, zero.copy(), None)
            else:
                notes.append(f"{first}; went on from its last iterate")
                start = (it.X, it.U, it.nu_y, it.lam_r, it.mu)
            counted = ("sqp_iterations", "qp_iterations", "line_search_steps", "linearize_time", "qp_time")
            done = {key: stats[key] for key in counted if key in stats}
            stats.pop("note", None)  # the first run's; the notes above say how it ended
            it, status, more = self.sqp(x0, k, *start, left)
            stats.update({key: value for key, value in more.items() if key != "kkt_history"})
            stats["kkt_history"] = stats.get("kkt_history", []) + more.get("kkt_history", [])
            for key, value in done.items():
                stats[key] += value
        stats.update(self.last_guess)
        if notes:
            stats["note"] = "; ".join(([stats["note"]] if "note" in stats else []) + notes)
        return it, status, stats

    def _guess_name(self) -> str:
        """The option ``initial_guess`` in words."""
        return repr(self.initial_guess) if isinstance(self.initial_guess, str) else "user's"

    # ------------------------------------------------------------------ the real-time iteration
    def prepare(self, it: Iterate, k: int) -> Iterate:
        """Preparation for global sample ``k``: linearise and condense about ``it`` shifted to ``k``."""
        if not self.reaches(it, k):
            it.prepared, it.prepared_for = None, -1
            return it
        t0 = time.perf_counter()
        if it.source is not None:
            # What the feedback left for later: the costates (exact Hessian) and the KKT residual of its plan.
            src = it.source
            ws_src = self.workspace(src.start_sample)
            _, stationarity = ws_src.step_model(src, it.X, it.U)
            it.kkt_residual = max(stationarity, src.merit_parts[3], src.merit_parts[4])
            if self.hessian == "exact":
                it.nu_y, it.lam_r = ws_src.multipliers(src, it.X, it.U, it.mu)
            it.source = None
        moved = self.shifted(it, k)
        assert moved is not None
        X, U, nu_y, lam_r, mu = moved
        ws = self.workspace(self.ocp.horizon_offset(k))
        lin = ws.linearize(X, U, nu_y, lam_r, condense=not self.sparse)
        if lin.unusable:
            pass
        elif self.sparse:
            self._sparse_data(lin)  # the stage-wise QP's matrices now, not in the feedback
        else:
            self._qp_offset(lin)  # the QP matrices go to the adapter now, not in the feedback
        lin.seconds = time.perf_counter() - t0  # the whole preparation: costates, linearisation, QP matrices loaded
        it.prepared = lin
        it.prepared_for = int(k)
        return it

    def feedback(self, x: np.ndarray, k: int, it: Iterate) -> tuple[Iterate | None, Status, dict[str, Any]]:
        """One QP with the measured ``x`` about the prepared linearisation (then more SQP iterations if asked)."""
        prepared_here = it.prepared is None or it.prepared_for != int(k)
        t0 = time.perf_counter()
        if prepared_here:
            self.prepare(it, k)
        lin = it.prepared
        t_prep = time.perf_counter() - t0 if prepared_here else 0.0
        if lin is None:
            return None, Status.NOT_SOLVED, {"note": "no plan to shift to this sample"}
        t1 = time.perf_counter()
        X, U, qp_status, stats, mu = self.solve_qp(lin, x)
        stats["feedback_time"] = time.perf_counter() - t1
        stats["preparation_time"] = t_prep if prepared_here else lin.seconds
        stats["prepared_in_call"] = prepared_here
        stats["kkt_residual_before"] = it.kkt_residual  # of the previous plan, found by this call's preparation
        it.prepared, it.prepared_for = None, -1
        if U is None or X is None:
            return None, qp_status, stats
        new = Iterate(int(k), X, U, it.nu_y, it.lam_r, mu if mu is not None else it.mu, source=lin)
        status = Status.REAL_TIME_ITERATE if qp_status is not Status.SOFT_FALLBACK else Status.SOFT_FALLBACK
        if self.per_call > 1:
            if self.hessian == "exact":
                new.nu_y, new.lam_r = self.workspace(lin.start_sample).multipliers(lin, X, U, new.mu)
            new.source = None
            more, sqp_status, sqp_stats = self.sqp(x, k, X, U, new.nu_y, new.lam_r, new.mu, self.per_call - 1)
            stats.update({f"sqp_{key}" if key in stats else key: v for key, v in sqp_stats.items()})
            if sqp_status is Status.SOLVED:
                status = Status.SOLVED
            elif not sqp_status.success and sqp_status is not Status.ITERATION_LIMIT:
                return new, status, stats  # the later QP failed: keep the first answer
            new = more
        return new, status, stats
