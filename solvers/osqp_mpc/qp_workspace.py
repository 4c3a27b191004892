"""The set-up QPs of ``osqp-mpc`` and how one is solved: hard, soft, and both in turn for SQP's subproblems.

:class:`QPWorkspace` owns the QP solver adapters of one solver (a hard and, on first need, a
soft one per set-up QP) and the vectors they are updated with per call. The linear MPC poses
the hard and the soft QP as the two attempts of the plan pipeline
(:mod:`ocp_toolbox.contract.pipeline`); SQP solves each of its subproblems with
:meth:`QPWorkspace.solve_elastic`, the soft QP following a hard one that gives no usable answer
(an elastic mode of the subproblem, not of the plan).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ocp_toolbox.contract.pipeline import clip_into_box, soft_answer_status
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

from .backends import backend_class, make_backend, qp_solver_names, takes_guess
from .condense import CondensedQP
from .offsets import MinimiserForm, QPOffset
from .options import OSQPMPCOptions, resolved_qp_solver
from .qp_base import QPBackend, QPData, QPResult, QPSettings

#: NaN-propagating maximum without ``np.max``'s wrapper (microseconds on the controller's path).
_largest = np.maximum.reduce

__all__ = ["QPWorkspace"]

logger = logging.getLogger("ocp_toolbox.solvers.osqp_mpc")


#: One QP solve: the controls of the solver's primal answer (``None`` if none), its result and seconds (a plain
#: tuple: a dataclass's construction was a fifth of the Python time of the linear MPC's controller call).
QPAnswer = tuple[np.ndarray | None, QPResult, float]


class QPWorkspace:
    """QP solver adapters set up once per condensed QP, updated with vectors per call.

    Parameters
    ----------
    options : OSQPMPCOptions
        The solver's options (QP solvers, tolerances, soft prices, the QP solver's own settings).
    name : str
        The backend's name, for log lines.
    count_build : callable
        Called once per adapter set up (the solver's ``build_count``).
    nonlinear : bool
        Whether the QPs are SQP's subproblems (what ``qp_solver="auto"`` picks by).
    """

    def __init__(
        self, options: OSQPMPCOptions, name: str, count_build: Callable[[], None], nonlinear: bool = False
    ) -> None:
        qp_solver = resolved_qp_solver(options.qp_solver, nonlinear)
        soft = options.soft_qp_solver
        if soft == "auto":
            # OSQP's ADMM needs thousands of iterations (or fails) on the exact-penalty QP, whose slack
            # costs make it nearly an LP; an active-set solver settles it in a few, so prefer DAQP there.
            soft = "daqp" if qp_solver == "osqp" and "daqp" in qp_solver_names() else qp_solver
        self.options = options
        self.name = name
        self.qp_solver: str = qp_solver
        self.soft_qp_solver: str = soft
        self.interface: str = options.interface
        self.takes_guess: bool = takes_guess(self.qp_solver, self.interface)
        self.row_tolerance = float(options.row_tolerance)
        # With qp_solver="hpipm" the settings are HPIPM's; the condensed companion runs on its own defaults.
        self._solver_options: dict[str, Any] = {} if options.stage_wise_qp else dict(options.solver_options or {})
        self._count_build = count_build
        #: Whether the adapters return their rows' multipliers (set by the SQP driver where its costates read them).
        self.wants_duals = False

    # ------------------------------------------------------------------ set-up
    def _adapter(self, data: QPData, solver: str | None = None, dense_pattern: bool = False) -> QPBackend:
        """A set-up adapter of ``solver`` (the hard QP's by default) for ``data``, counted as a build."""
        solver = solver or self.qp_solver
        self._count_build()
        options = dict(self._solver_options) if solver == self.qp_solver else {}
        if solver == "osqp" and self.interface == "direct" and not self.options.warm_start:
            options.setdefault("warm_starting", False)
        settings = QPSettings(self.options.eps, self.options.max_iter, options, dense_pattern, self.wants_duals)
        return make_backend(solver, self.interface, data, settings)

    def setup(self, qp: CondensedQP, x0: np.ndarray, dense_pattern: bool = False) -> QPOffset:
        """A set-up QP adapter and work buffers for ``qp`` (``dense_pattern``: its matrices may be replaced)."""
        q = qp.linear_term(x0)
        l, u = qp.row_bounds(x0)
        form = None if dense_pattern else self._minimiser_form(qp)
        if form is None:
            hard = self._adapter(QPData(qp.P, q, qp.lb, qp.ub, qp.C, l, u), dense_pattern=dense_pattern)
        else:
            form.place(x0)
            n = qp.n
            lower, upper = form.lower, form.upper
            hard = self._adapter(QPData(qp.P, None, lower[:n], upper[:n], qp.C, lower[n:], upper[n:]))
        return QPOffset(qp, hard, q, l, u, np.empty(qp.m), minimiser=form)

    def minimiser_form(self, off: QPOffset) -> None:
        """Pose ``off`` again about its QP's unconstrained minimiser, where it was (after a new condensed QP)."""
        if off.minimiser is not None:
            off.minimiser = self._minimiser_form(off.qp)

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

    def soft_adapter(self, off: QPOffset) -> QPBackend:
        """The soft QP of ``off``: a slack ``t >= 0`` per hard row, ``l - t <= C z``, ``C z - t <= u``.

        ``t`` costs ``soft_penalty * sum(t) + soft_quadratic / 2 * |t|^2``; the declared soft rows
        keep their own slacks and prices (the rows after the hard ones, unchanged), so they are
        priced as the problem declares them here too. Where the hard QP's matrices changed since the
        soft adapter was set up (:attr:`QPOffset.soft_stale`: SQP's next linearisation), the adapter
        takes the new ones in place (a set-up costs DAQP ~10x an update at 120 decisions).
        """
        if off.soft is not None and off.soft_stale:
            t0 = time.perf_counter()
            off.soft_stale = False
            P, C = self._soft_matrices(off.qp)
            try:
                off.soft.update_matrices(P, C)
                off.stats["soft_setup_time"] = time.perf_counter() - t0
                return off.soft
            except SolverOptionError:  # refused in place (e.g. DAQP): set up afresh below
                off.soft = None
        if off.soft is None:
            t0 = time.perf_counter()
            off.soft_stale = False
            qp = off.qp
            f = qp.fixed_rows
            mh = qp.m_hard - f  # the relaxed rows: the hard ones after the fixed ones
            hard = slice(f, f + mh)
            P, C = self._soft_matrices(qp)
            off.soft_q = np.concatenate([off.q, np.full(mh, float(self.options.soft_penalty))])
            off.soft_l = np.concatenate([off.l[:f], off.l[hard], np.full(mh, -np.inf), off.l[f + mh :]])
            off.soft_u = np.concatenate([off.u[:f], np.full(mh, np.inf), off.u[hard], off.u[f + mh :]])
            lb = np.concatenate([qp.lb, np.zeros(mh)])
            ub = np.concatenate([qp.ub, np.full(mh, np.inf)])
            data = QPData(P, off.soft_q, lb, ub, C, off.soft_l, off.soft_u)
            off.soft = self._adapter(data, self.soft_qp_solver, dense_pattern=off.hard.dense_pattern)
            off.stats["soft_setup_time"] = time.perf_counter() - t0
            logger.info(
                "%s: set up the soft %s QP of phase offset %d in %.3f s",
                self.name,
                self.soft_qp_solver,
                qp.start_sample,
                off.stats["soft_setup_time"],
            )
        return off.soft

    def _soft_matrices(self, qp: CondensedQP) -> tuple[np.ndarray, np.ndarray]:
        """The soft QP's ``P`` and ``C`` (see :meth:`soft_adapter`): ``qp``'s, a slack per relaxed hard row."""
        n, m, f = qp.n, qp.m, qp.fixed_rows
        mh = qp.m_hard - f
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
        return P, C

    # ------------------------------------------------------------------ the hot path
    @staticmethod
    def update_linear(off: QPOffset, x0: np.ndarray) -> None:
        """``q = F x0 + q0`` into the offset's buffer."""
        off.qp.F.dot(x0, out=off.q)
        off.q += off.qp.q0

    @staticmethod
    def update_rows(off: QPOffset, x0: np.ndarray) -> None:
        """The rows' bounds ``l0 - Lx x0``, ``u0 - Lx x0`` into the offset's buffers."""
        qp = off.qp
        if qp.m:
            qp.Lx.dot(x0, out=off.shift)  # ndarray.dot: np.matmul's numbers, without its microsecond
            np.subtract(qp.l0, off.shift, out=off.l)
            np.subtract(qp.u0, off.shift, out=off.u)

    def solve_hard(self, off: QPOffset, x0: np.ndarray, guess: np.ndarray | None) -> QPAnswer:
        """The hard QP of ``off`` from ``x0`` (its vectors updated), warm started from ``guess`` where it takes one."""
        qp = off.qp
        form = off.minimiser
        if form is None:
            qp.F.dot(x0, out=off.q)
            off.q += qp.q0
            self.update_rows(off, x0)
            if guess is not None and qp.n_slacks:
                guess = np.concatenate([guess, np.zeros(qp.n_slacks)])  # the controls' guess; slacks from zero
            t = time.perf_counter()
            res = off.hard.solve(off.q, off.l, off.u, guess)
            t = time.perf_counter() - t
        else:
            self.update_rows(off, x0)
            form.place(x0)
            t = time.perf_counter()
            res = off.hard.solve_bounds(form.lower, form.upper)
            t = time.perf_counter() - t
            if res.z is not None:
                res.z += form.zc
        return None if res.z is None else res.z[: qp.n_controls], res, t

    def solve_soft(self, off: QPOffset, x0: np.ndarray, guess: np.ndarray | None) -> QPAnswer:
        """The soft QP of ``off`` after :meth:`solve_hard` from the same ``x0`` (its row bounds are set)."""
        qp = off.qp
        soft = self.soft_adapter(off)
        f = qp.fixed_rows
        mh = qp.m_hard - f
        if off.minimiser is not None:  # the hard solve skipped the linear term
            self.update_linear(off, x0)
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
        t = time.perf_counter()
        res = soft.solve(off.soft_q, off.soft_l, off.soft_u, sguess)
        t = time.perf_counter() - t
        return None if res.z is None else res.z[: qp.n_controls], res, t

    @staticmethod
    def has_soft(off: QPOffset) -> bool:
        """Whether the QP has hard rows a soft QP can relax (the fixed rows, the box as rows, stay hard)."""
        return off.qp.m_hard > off.qp.fixed_rows

    @staticmethod
    def row_violations(off: QPOffset, U: np.ndarray) -> tuple[float, float]:
        """Largest hard and soft row violations of the controls ``U`` (flat, in the box) under the updated rows."""
        qp = off.qp
        if not qp.m:
            return 0.0, 0.0
        r = qp.C_controls @ U
        mh = qp.m_hard
        if mh == qp.m:
            return max(0.0, float(_largest(off.l - r)), float(_largest(r - off.u))), 0.0
        viol = max(0.0, float(_largest(off.l[:mh] - r[:mh], initial=0.0)))
        viol = max(viol, float(_largest(r[:mh] - off.u[:mh], initial=0.0)))
        # Each soft row bounds one side of its place (the other is infinite): what its slack must cover.
        soft = max(0.0, float(_largest(off.l[mh:] - r[mh:])), float(_largest(r[mh:] - off.u[mh:])))
        return viol, soft

    def accepted(self, off: QPOffset, z: np.ndarray | None) -> tuple[np.ndarray | None, float, float]:
        """The controls ``z`` clipped into the box, with their largest hard and soft row violations.

        ``(None, inf, inf)`` where ``z`` is none, not finite, or further than ``box_tolerance`` from the box.
        """
        if z is None:
            return None, math.inf, math.inf
        qp = off.qp
        if qp.box_free:  # nothing to clip: refuse only what is not finite
            if not math.isfinite(_largest(np.absolute(z), axis=None)):
                return None, math.inf, math.inf
            U = z
        else:
            lb, ub = qp.control_box
            U, distance = clip_into_box(z, lb, ub)
            if not distance <= self.options.box_tolerance:  # NaN compares False: refused
                return None, math.inf, math.inf
        return (U, *self.row_violations(off, U))

    def solve_elastic(
        self, off: QPOffset, x0: np.ndarray
    ) -> tuple[np.ndarray | None, Status, dict[str, Any], np.ndarray | None]:
        """An SQP subproblem: the hard QP, else its soft QP; ``(controls in the box or None, status, stats, duals)``.

        The statuses are the plan pipeline's (:func:`~ocp_toolbox.contract.pipeline.soft_answer_status`);
        ``duals`` are the multipliers of the hard QP's rows (the soft QP's mapped back onto them), or
        ``None`` where the QP solver gives none.
        """
        hard_z, hard, hard_seconds = self.solve_hard(off, x0, None)
        U, viol, _ = self.accepted(off, hard_z if hard.status.success else None)
        stats: dict[str, Any] = {
            "iterations": hard.iterations,
            "solver_status": hard.raw_status,
            "solver_time": hard_seconds,
            "violation": viol,
        }
        if U is not None and viol <= self.row_tolerance:
            return U, hard.status, stats, hard.duals
        status = hard.status if not hard.status.success else Status.NUMERICAL_ERROR
        if not self.has_soft(off):
            return None, status, stats, None
        soft_z, soft, soft_seconds = self.solve_soft(off, x0, None)
        U, viol, _ = self.accepted(off, soft_z if soft.status.success else None)
        stats.update(
            iterations=hard.iterations + soft.iterations,
            solver_status=soft.raw_status,
            solver_time=hard_seconds + soft_seconds,
            violation=viol,
            hard_status=status.value,
        )
        if U is None:
            return None, soft.status if not soft.status.success else Status.NUMERICAL_ERROR, stats, None
        return U, soft_answer_status(viol, self.row_tolerance), stats, self.soft_duals(off, soft.duals)

    @staticmethod
    def soft_duals(off: QPOffset, y: np.ndarray | None) -> np.ndarray | None:
        """The soft QP's row multipliers on the hard QP's rows (each relaxed row is two rows there, one per side)."""
        if y is None:
            return None
        f, mh = off.qp.fixed_rows, off.qp.m_hard - off.qp.fixed_rows
        return np.concatenate([y[:f], y[f : f + mh] + y[f + mh : f + 2 * mh], y[f + 2 * mh :]])
