"""The ``osqp-mpc`` solver: a set-up QP per phase offset, vector updates and warm starts per call, soft fallback."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ocp_toolbox.contract.capabilities import LINEAR_QUADRATIC, Capabilities
from ocp_toolbox.contract.controllers import ControlPlan
from ocp_toolbox.contract.solution import Solution, plan_violations, safe_solution
from ocp_toolbox.contract.solver import Solver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import UnsupportedProblemError
from ocp_toolbox.lq.tables import LinearQuadraticData, linear_quadratic_data
from ocp_toolbox.model.problem import OCP

from .backends import QPBackend, QPResult, backend_class, make_backend, qp_solver_names, takes_guess
from .condense import CondensedQP, condense
from .nonlinear import SQPDriver
from .offsets import MinimiserForm, QPOffset
from .options import OSQPMPCOptions
from .sqp import Iterate

__all__ = ["CondensedMPC"]

_largest = np.maximum.reduce  # NaN-propagating, as ndarray.max


#: What osqp-mpc takes: every problem whose expressions are twice differentiable (affine-quadratic ones
#: by the exact condensed QP, the others by SQP and the real-time iteration on the same QPs).
SMOOTH_PROBLEMS = Capabilities(
    needs=("smooth",),
    hints={"smooth": "SQP linearises every expression; write a kink as a smooth function or use a soft row"},
)


class CondensedMPC(Solver):
    """Condensed MPC across phase resets: the exact QP of affine-quadratic problems, SQP and RTI for the others.

    Parameters
    ----------
    ocp : OCP
        A problem whose dynamics, reset, costs and constraints are twice differentiable. One with
        affine dynamics and reset that do not use the parameters, convex quadratic costs and
        affine rows is solved by one condensed QP per call (the linear MPC); any other goes
        through SQP on condensed QPs of its linearisation (:mod:`solvers.osqp_mpc.sqp`): ``solve``
        to the KKT tolerance, the controller by the real-time iteration. A problem with a kink
        (``fabs``, ``fmax``, ``if_else``...) raises :class:`~ocp_toolbox.UnsupportedProblemError`.
    horizon : int, optional
        Horizon in samples (default one phase); it may cross phase ends.
    **options
        The fields of :class:`OSQPMPCOptions` (``OSQPMPCOptions.describe()`` lists them):
        ``qp_solver``, ``interface``, ``eps``, ``max_iter``, ``warm_start``,
        ``soft_penalty``, ``soft_quadratic``, ``soft_qp_solver``, ``box_tolerance``,
        ``row_tolerance`` and ``solver_options`` (the QP solver's own settings); for nonlinear
        problems also ``hessian``, ``kkt_tol``, ``sqp_max_iter``, ``sqp_iterations_per_call``,
        ``hessian_floor``, ``jit`` and ``initial_guess``.

    Attributes
    ----------
    qp_solver, soft_qp_solver : str
        The QP solvers of the hard and of the soft QP (``"auto"`` resolved).
    takes_guess : bool
        Whether the QP solver uses a primal guess (the others warm start from their own last solve).

    nonlinear : bool
        Whether the problem goes through SQP (it is not affine-quadratic).

    Notes
    -----
    Nonlinear problems: ``solve`` runs SQP to ``kkt_tol`` (``stats``: ``sqp_iterations``,
    ``qp_iterations``, ``kkt_residual``, ``line_search_steps``, ``merit_penalty``, ``hessian``;
    ``SOLVED`` only at the tolerance, ``ITERATION_LIMIT`` otherwise, with the safe plan). The
    controller's first call from a row runs SQP to convergence from ``initial_guess``; each later
    call is one real-time iteration (``sqp_iterations_per_call`` = 1) about the row's previous
    plan shifted by one sample, answered ``Status.REAL_TIME_ITERATE`` (``stats``:
    ``preparation_time`` (linearising, condensing and loading the QP's matrices), ``feedback_time``
    and ``kkt_residual_before``, the KKT residual of the plan the previous call answered with,
    under its own linearisation, NaN where none is known). A QP that fails about the shifted plan
    is followed, in the same call, by SQP to convergence from that plan (``stats["rti_qp_status"]``
    says why); only when that fails too does the controller fall back. ``ctrl.prepare(k)``
    between samples does the preparation ahead, so that ``ctrl(x, k)`` is the feedback alone.

    ``stats``: the shared keys (``iterations`` and ``solver_time`` summed over the hard and
    soft QP, ``solver_status`` the raw status of the last QP solved, ``violation`` the plan's
    largest violation of a hard row) and ``qp_solver``; for a problem with declared soft rows
    ``soft_violation``, the plan's largest violation of a soft row (its largest slack); after a
    soft re-solve also ``hard_status`` (the
    toolbox status of the hard QP), ``hard_qp_status``, ``hard_iterations``, ``soft_qp_status``,
    ``soft_iterations`` and ``soft_qp_solver``.
    """

    name = "osqp-mpc"
    description = (
        "condensed MPC across phase resets: the exact QP of linear-quadratic problems, SQP and the real-time "
        "iteration for smooth nonlinear ones (OSQP, DAQP, or any QP solver by name via qpsolvers)"
    )
    Options = OSQPMPCOptions
    options: OSQPMPCOptions
    capabilities = SMOOTH_PROBLEMS
    logger = logging.getLogger("ocp_toolbox.solvers.osqp_mpc")

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        opts = self.options
        soft = opts.soft_qp_solver
        if soft == "auto":
            # OSQP's ADMM needs thousands of iterations (or fails) on the exact-penalty QP, whose slack
            # costs make it nearly an LP; an active-set solver settles it in a few, so prefer DAQP there.
            soft = "daqp" if opts.qp_solver == "osqp" and "daqp" in qp_solver_names() else opts.qp_solver
        self.soft_qp_solver: str = soft
        self.qp_solver: str = opts.qp_solver
        self.interface: str = opts.interface
        self.takes_guess: bool = takes_guess(self.qp_solver, self.interface)
        self._guess = bool(opts.warm_start) and self.takes_guess  # the controller's shifted-plan guess
        self._solver_options: dict[str, Any] = dict(opts.solver_options or {})
        # Read on every call: plain attributes.
        self._box_tolerance = float(opts.box_tolerance)
        self._row_tolerance = float(opts.row_tolerance)
        self._period = ocp.n_offsets
        self._by_sample = bool(ocp.parameter_trajectory)  # starts are global samples, held at the last row
        self._offsets: dict[int, QPOffset] = {}
        self.nonlinear: bool = LINEAR_QUADRATIC.refusal(self.name, ocp.features) is not None
        self._sqp: SQPDriver | None = None
        if self.nonlinear:
            self.data: LinearQuadraticData | None = None
            self._sqp = SQPDriver(self)
        else:
            self.data = linear_quadratic_data(ocp, self.name)

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Re-condense the prepared offsets on ``table``; their QP solvers stay (only vectors change).

        Where a path or terminal row's Jacobian depends on the parameters the QP matrices change
        with the table, so the offsets are set up again (on first use, or by :meth:`prepare`).
        """
        if self._sqp is not None:
            self._sqp.set_table(table)  # the linearisations read their parameter rows from the table
            return
        data = linear_quadratic_data(self.ocp, self.name, table)
        if data.constraint_matrices_vary:
            self._offsets = {}  # the constraint matrix moves with the parameters: set the offsets up again
        else:
            for i, off in self._offsets.items():
                off.qp = condense(self.ocp, data, i, self.horizon)
                if off.minimiser is not None:  # its map holds the rows' bounds and the linear term
                    off.minimiser = self._minimiser_form(off.qp)
        self.data = data

    # ------------------------------------------------------------------ set-up per offset
    def qp(self, start_sample: int) -> CondensedQP:
        """The condensed QP of phase offset ``start_sample`` (prepared on first use).

        For a nonlinear problem: the QP of its linearisation about the cold-start plan from the
        OCP's initial state (every SQP iteration and control call poses its own).
        """
        i = self.ocp.phase_sample(start_sample)
        if self._sqp is not None:
            x0 = self.ocp.initial_state
            X, U = self._sqp.cold_start(x0, i)
            zero = np.zeros((self.horizon, self.ocp.nx))
            return self._sqp.workspace(i).linearize(X, U, zero, zero).qp
        return self._offset(i).qp

    def _prepare(self, offsets: list[int]) -> str:
        """Set up the QP solvers (hard and soft) of ``offsets``; otherwise each offset is set up on first use."""
        if self._sqp is not None:
            for i in offsets:
                self._sqp.workspace(i)
            return f"{len(offsets)} phase offsets of the horizon model"
        for i in offsets:
            off = self._offset(i)
            if off.qp.m_hard:
                self._soft_backend(off)
        return f"{len(self._offsets)} phase offsets"

    def _backend(
        self, P: np.ndarray, q, lb, ub, C, l, u, solver: str | None = None, dense_pattern: bool = False
    ) -> QPBackend:
        solver = solver or self.qp_solver
        self.build_count += 1
        options = dict(self._solver_options) if solver == self.qp_solver else {}
        if solver == "osqp" and self.interface == "direct" and not self.options.warm_start:
            options.setdefault("warm_starting", False)
        return make_backend(
            solver,
            self.interface,
            P,
            q,
            lb,
            ub,
            C,
            l,
            u,
            self.options.eps,
            self.options.max_iter,
            options,
            dense_pattern=dense_pattern,
        )

    def setup_qp(self, qp: CondensedQP, dense_pattern: bool = False) -> QPOffset:
        """A set-up QP adapter and work buffers for ``qp`` (``dense_pattern``: its matrices may be replaced).

        The SQP driver sets one up per phase offset and replaces its matrices at each iteration.
        """
        x0 = self.ocp.initial_state
        q = qp.linear_term(x0)
        l, u = qp.row_bounds(x0)
        form = None if dense_pattern else self._minimiser_form(qp)
        if form is None:
            hard = self._backend(qp.P, q, qp.lb, qp.ub, qp.C, l, u, dense_pattern=dense_pattern)
        else:
            form.place(x0)
            n = qp.n
            hard = self._backend(qp.P, None, form.lower[:n], form.upper[:n], qp.C, form.lower[n:], form.upper[n:])
        return QPOffset(qp, hard, q, l, u, np.empty(qp.m), minimiser=form)

    def _minimiser_form(self, qp: CondensedQP) -> MinimiserForm | None:
        """``qp`` about its unconstrained minimiser, where the QP solver updates bounds cheaper than the linear term.

        Not for QPs with slacks (a slack priced by ``l1`` alone has no curvature, so no minimiser).
        """
        if qp.n_slacks or not backend_class(self.qp_solver, self.interface).bounds_form:
            return None
        try:
            factor = np.linalg.cholesky(qp.P)
        except np.linalg.LinAlgError:
            return None

        def solve(b: np.ndarray) -> np.ndarray:
            return np.linalg.solve(factor.T, np.linalg.solve(factor, b))

        return MinimiserForm(-solve(qp.F), -solve(qp.q0), qp.lb, qp.ub, qp.C, qp.Lx, qp.l0, qp.u0)

    def _offset(self, i: int) -> QPOffset:
        off = self._offsets.get(i)
        if off is not None:
            return off
        t0 = time.perf_counter()
        qp = condense(self.ocp, self.data, i, self.horizon)
        nc = qp.n_controls
        eig = np.linalg.eigvalsh(qp.P[:nc, :nc])  # the controls' block (a slack priced by l1 alone has none)
        if eig[0] <= 1e-12 * max(1.0, eig[-1]):
            raise UnsupportedProblemError(
                f"{self.name}: the condensed Hessian of {self.ocp.name!r} is not positive definite (smallest "
                f"eigenvalue {eig[0]:.3g}); the running cost needs a positive-definite control weight u^T R u."
            )
        off = self.setup_qp(qp)
        off.stats["setup_time"] = time.perf_counter() - t0
        self._offsets[i] = off
        self.logger.info(
            "%s: set up the %s QP of phase offset %d (%d variables, %d rows) in %.3f s",
            self.name,
            self.qp_solver,
            i,
            qp.n,
            qp.m,
            off.stats["setup_time"],
        )
        return off

    def _soft_backend(self, off: QPOffset) -> QPBackend:
        """The fallback QP of an offset: a slack ``t >= 0`` per hard row, ``l - t <= C z``, ``C z - t <= u``.

        ``t`` costs ``soft_penalty * sum(t) + soft_quadratic / 2 * |t|^2``; the declared soft rows
        keep their own slacks and prices (the rows after the hard ones, unchanged), so they are
        priced as the problem declares them here too.
        """
        if off.soft is None:
            t0 = time.perf_counter()
            qp = off.qp
            n, m, f = qp.n, qp.m, qp.fixed_rows
            mh = qp.m_hard - f  # the relaxed rows: the hard ones after the fixed ones
            hard = slice(f, f + mh)
            P = np.zeros((n + mh, n + mh))
            P[:n, :n] = qp.P
            P[n:, n:] = self.options.soft_quadratic * np.eye(mh)
            eye = np.eye(mh)
            C = np.vstack([np.hstack([qp.C[hard], eye]), np.hstack([qp.C[hard], -eye])])
            if f:
                C = np.vstack([np.hstack([qp.C[:f], np.zeros((f, mh))]), C])
            if m > f + mh:
                C = np.vstack([C, np.hstack([qp.C[f + mh :], np.zeros((m - f - mh, mh))])])
            off.soft_q = np.concatenate([off.q, np.full(mh, float(self.options.soft_penalty))])
            off.soft_l = np.concatenate([off.l[:f], off.l[hard], np.full(mh, -np.inf), off.l[f + mh :]])
            off.soft_u = np.concatenate([off.u[:f], np.full(mh, np.inf), off.u[hard], off.u[f + mh :]])
            lb = np.concatenate([qp.lb, np.zeros(mh)])
            ub = np.concatenate([qp.ub, np.full(mh, np.inf)])
            off.soft = self._backend(P, off.soft_q, lb, ub, C, off.soft_l, off.soft_u, self.soft_qp_solver)
            off.stats["soft_setup_time"] = time.perf_counter() - t0
            self.logger.info(
                "%s: set up the soft %s QP of phase offset %d in %.3f s",
                self.name,
                self.soft_qp_solver,
                qp.start_sample,
                off.stats["soft_setup_time"],
            )
        return off.soft

    # ------------------------------------------------------------------ the hot path
    def _update_vectors(self, off: QPOffset, x0: np.ndarray) -> None:
        self._update_linear(off, x0)
        self._update_rows(off, x0)

    @staticmethod
    def _update_linear(off: QPOffset, x0: np.ndarray) -> None:
        np.matmul(off.qp.F, x0, out=off.q)
        off.q += off.qp.q0

    @staticmethod
    def _update_rows(off: QPOffset, x0: np.ndarray) -> None:
        qp = off.qp
        if qp.m:
            np.matmul(qp.Lx, x0, out=off.shift)
            np.subtract(qp.l0, off.shift, out=off.l)
            np.subtract(qp.u0, off.shift, out=off.u)

    def _accept(self, off: QPOffset, z: np.ndarray | None) -> tuple[np.ndarray | None, float, float]:
        """Controls of a QP answer clipped into the box and its largest hard and soft row violations.

        The controls are ``None`` when the answer is unusable (none, not finite, outside the box).
        """
        qp = off.qp
        if z is None:
            return None, np.inf, np.inf
        U = np.asarray(z[: qp.n_controls], dtype=float)
        lb, ub = qp.control_box
        # Clip into the box; the clipping distance is NaN for NaN or infinite entries, so one test covers all.
        V = np.maximum(U, lb)
        np.minimum(V, ub, out=V)
        gap = U - V
        np.absolute(gap, out=gap)
        if not _largest(gap) <= self._box_tolerance:  # the ufunc's reduce: ndarray.max's wrapper costs a microsecond
            return None, np.inf, np.inf
        U = V
        viol = soft = 0.0
        if qp.m:
            r = qp.C_controls @ U
            mh = qp.m_hard
            if mh == qp.m:
                viol = max(0.0, float(np.max(off.l - r)), float(np.max(r - off.u)))
            else:
                viol = max(0.0, float(np.max(off.l[:mh] - r[:mh], initial=0.0)))
                viol = max(viol, float(np.max(r[:mh] - off.u[:mh], initial=0.0)))
                # Each soft row bounds one side of its place (the other is infinite): what its slack must cover.
                soft = max(0.0, float(np.max(off.l[mh:] - r[mh:])), float(np.max(r[mh:] - off.u[mh:])))
        return U, viol, soft

    def solve_offset(
        self, off: QPOffset, x0: np.ndarray, guess: np.ndarray | None
    ) -> tuple[np.ndarray | None, Status, dict[str, Any]]:
        """Solve the hard QP of an offset from ``x0``; on failure the soft QP. Returns ``(U, status, stats)``."""
        qp = off.qp
        form = off.minimiser
        if form is None:
            self._update_vectors(off, x0)
            if guess is not None and qp.n_slacks:
                guess = np.concatenate([guess, np.zeros(qp.n_slacks)])  # the controls' guess; slacks from zero
            t = time.perf_counter()
            res: QPResult = off.hard.solve(off.q, off.l, off.u, guess)
            t = time.perf_counter() - t
        else:
            self._update_rows(off, x0)
            form.place(x0)
            t = time.perf_counter()
            res = off.hard.solve_bounds(form.lower, form.upper)
            t = time.perf_counter() - t
            if res.z is not None:
                res.z += form.zc
        U, viol, soft_viol = self._accept(off, res.z)
        stats: dict[str, Any] = {
            "iterations": res.iterations,
            "solver_status": res.raw_status,
            "solver_time": t,
            "violation": viol,
        }
        if qp.n_slacks:
            stats["soft_violation"] = soft_viol
        if U is not None and viol <= self._row_tolerance:
            return U, res.status, stats
        f = qp.fixed_rows
        mh = qp.m_hard - f
        if not mh:
            stats["violation"] = 0.0 if not f else stats["violation"]
            return None, res.status if not res.status.success else Status.NUMERICAL_ERROR, stats
        soft = self._soft_backend(off)
        if form is not None:  # the hard solve skipped the linear term
            self._update_linear(off, x0)
        off.soft_q[: qp.n] = off.q
        if f:  # rows the soft QP keeps hard (the control box as rows)
            off.soft_l[:f] = off.l[:f]
            off.soft_u[:f] = off.u[:f]
        off.soft_l[f : f + mh] = off.l[f : f + mh]
        off.soft_u[f + mh : f + 2 * mh] = off.u[f : f + mh]
        if qp.m > f + mh:  # the declared soft rows, after the relaxed hard ones
            off.soft_l[f + 2 * mh :] = off.l[f + mh :]
            off.soft_u[f + 2 * mh :] = off.u[f + mh :]
        sguess = None if guess is None or not soft.takes_guess else np.concatenate([guess, np.zeros(mh)])
        ts = time.perf_counter()
        sres = soft.solve(off.soft_q, off.soft_l, off.soft_u, sguess)
        ts = time.perf_counter() - ts
        U, viol, soft_viol = self._accept(off, sres.z)
        if qp.n_slacks:
            stats["soft_violation"] = soft_viol
        stats.update(
            {
                "iterations": res.iterations + sres.iterations,
                "solver_status": sres.raw_status,
                "solver_time": t + ts,
                "violation": viol,
                "hard_status": res.status.value,
                "hard_qp_status": res.raw_status,
                "hard_iterations": res.iterations,
                "soft_iterations": sres.iterations,
                "soft_qp_status": sres.raw_status,
                "soft_qp_solver": self.soft_qp_solver,
            }
        )
        if U is None:
            return None, sres.status if not sres.status.success else Status.NUMERICAL_ERROR, stats
        if viol <= self._row_tolerance:
            # The hard solve failed although the constraints can be met: the exact penalty's answer
            # is the hard optimum, but reached the long way round.
            return U, Status.SOLVED_INACCURATE, stats
        return U, Status.SOFT_FALLBACK, stats

    # ------------------------------------------------------------------ Solver API
    def _shifted_guess(self, warm_start: Any, start_sample: int) -> np.ndarray | None:
        if not self.options.warm_start or not isinstance(warm_start, dict) or "u" not in warm_start:
            return None
        U = np.asarray(warm_start["u"], dtype=float).reshape(-1)
        if U.shape != (self.horizon * self.ocp.nu,) or not np.isfinite(U).all():
            return None
        shift = int(start_sample) - int(warm_start.get("start_sample", start_sample))
        if not self._by_sample:
            shift %= self.ocp.N
        if not 0 <= shift < self.horizon:
            return None
        nu = self.ocp.nu
        if shift == 0:
            return U
        return np.concatenate([U[shift * nu :], np.tile(U[-nu:], shift)])

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        if self._sqp is not None:
            return self._solve_sqp(x0, start_sample, warm_start)
        t0 = time.perf_counter()
        i = self.ocp.phase_sample(start_sample)
        off = self._offset(i)
        guess = self._shifted_guess(warm_start, i) if self.takes_guess else None
        U, status, stats = self.solve_offset(off, x0, guess)
        stats["qp_solver"] = self.qp_solver
        if U is None:
            sol = safe_solution(self, x0, i, status, "the QP solve failed", stats, t0)
            if off.qp.n_slacks:
                sol.stats["soft_violation"] = plan_violations(self.ocp, sol.x, sol.u, i, self.parameter_values)[1]
            return sol
        X, cost = off.qp.plan(x0, U)
        return Solution(
            X,
            U.reshape(self.horizon, self.ocp.nu),
            cost,
            status,
            time.perf_counter() - t0,
            stats=stats,
            warm_start={"u": U, "start_sample": i},
            start_sample=i,
        )

    def _solve_sqp(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """SQP to ``kkt_tol`` from the cold-start plan, or from a previous solution's ``warm_start`` shifted."""
        t0 = time.perf_counter()
        sqp = self._sqp
        assert sqp is not None
        moved = sqp.shifted(warm_start, start_sample) if isinstance(warm_start, Iterate) else None
        if moved is None:
            it, status, stats = sqp.cold_iterate(x0, start_sample)
        else:
            it, status, stats = sqp.sqp(x0, start_sample, *moved, sqp.max_iter)
        stats["qp_solver"] = self.qp_solver
        i = self.ocp.phase_sample(start_sample)
        if not status.success or not (np.isfinite(it.X).all() and np.isfinite(it.U).all()):
            why = (
                f"SQP stopped after {stats['sqp_iterations']} iterations with KKT residual "
                f"{stats.get('kkt_residual', np.inf):.3g} > kkt_tol {sqp.kkt_tol:g}"
                if status is Status.ITERATION_LIMIT
                else f"the QP of SQP iteration {stats['sqp_iterations']} failed ({status})"
            )
            sol = safe_solution(self, x0, start_sample, status, why, stats, t0)
            sol.warm_start = it  # a later solve may go on from the last iterate
            return sol
        # The plan as every backend states it: the model's own trajectory under the controls, and its cost
        # (the iterate's nodes differ from it by the defects, below kkt_tol).
        X, cost = self.ocp.plan_cost(x0, it.U, i, self.parameter_values)
        violation, soft_violation = plan_violations(self.ocp, X, it.U, i, self.parameter_values)
        stats["violation"] = violation
        if self.ocp.path_rows.any_soft or self.ocp.terminal_rows.any_soft:
            stats["soft_violation"] = soft_violation
        self._shared_stats(stats)
        stats["defect"] = float(np.abs(X - it.X).max())
        return Solution(
            X,
            it.U.copy(),
            cost,
            status,
            time.perf_counter() - t0,
            stats=stats,
            warm_start=it,
            start_sample=i,
        )

    def prepare_plan(self, warm_start: Any, k: int) -> Any:
        """The real-time iteration's preparation for global sample ``k`` (nonlinear problems; see the class notes)."""
        if self._sqp is not None and isinstance(warm_start, Iterate):
            return self._sqp.prepare(warm_start, k)
        return warm_start

    def _control_plan_sqp(self, x: np.ndarray, k: int, warm_start: Any) -> tuple[Any, ...]:
        sqp = self._sqp
        assert sqp is not None
        it = None
        if isinstance(warm_start, Iterate) and 0 <= int(k) - warm_start.sample < self.horizon:
            it, status, stats = sqp.feedback(x, k, warm_start)
            if it is None:
                # The QP about the shifted plan failed: rather than the fallback, SQP to convergence now, from
                # that plan (or, where it is not finite, from the cold start, as the first call of a loop does).
                failed = {"rti_qp_status": str(status), "rti_feedback_time": stats.get("feedback_time")}
                moved = sqp.shifted(warm_start, k)
                if moved is not None and all(np.isfinite(a).all() for a in moved):
                    it, status, stats = sqp.sqp(x, k, *moved, sqp.max_iter)
                    self._shared_stats(stats)
                else:
                    it, status, stats = self._cold_control_plan(x, k)
                stats.update(failed)
        else:
            it, status, stats = self._cold_control_plan(x, k)
        if it is None or not status.success or not np.isfinite(it.U).all():
            return None, status, stats, None
        return it.U, status, stats, it

    def _cold_control_plan(self, x: np.ndarray, k: int) -> tuple[Iterate, Status, dict[str, Any]]:
        sqp = self._sqp
        assert sqp is not None
        it, status, stats = sqp.cold_iterate(x, k)
        self._shared_stats(stats)
        return it, status, stats

    @staticmethod
    def _shared_stats(stats: dict[str, Any]) -> None:
        """The shared keys of an SQP run's stats (a controller call's plan reports them too)."""
        stats.setdefault("iterations", stats["qp_iterations"])
        stats.setdefault("solver_status", stats.get("qp_status", ""))
        stats.setdefault("solver_time", stats["qp_time"])
        stats.setdefault("violation", 0.0)

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ControlPlan | tuple[Any, ...]:
        """The controller's hot path: the controls of the plan from ``x`` at global sample ``k``, nothing else.

        Updates the vectors of the set-up QP of ``k``'s phase offset and solves it (its soft QP
        where the hard one gives no usable answer); no plan states, no pricing. ``warm_start`` is
        this row's previous plan: where it was made at the previous sample and the QP solver takes
        a guess, its controls shifted by one step are the guess (the direct adapters warm start
        from their own last solve anyway). The controls are in the box and finite, or ``None``.
        """
        if self._sqp is not None:
            return self._control_plan_sqp(x, k, warm_start)
        i = min(int(k), self._period - 1) if self._by_sample else int(k) % self._period
        off = self._offsets.get(i)
        if off is None:
            off = self._offset(i)
        guess = None
        if self._guess and warm_start is not None and warm_start[0] == k - 1:
            U = warm_start[1]
            guess = np.concatenate([U[1:], U[-1:]]).reshape(-1)
        U, status, stats = self.solve_offset(off, x, guess)
        if U is None:
            return None, status, stats, None  # a ControlPlan as a plain tuple: this is the hot path
        U = U.reshape(self.horizon, -1)
        return U, status, stats, (k, U)
