"""SQP and the real-time iteration of ``osqp-mpc`` on problems that are not affine-quadratic.

An iterate is a multiple-shooting plan ``(X, U)``: states ``x_0..x_H`` and controls
``u_0..u_{H-1}`` that need not match the model yet (the *defects* ``R(F(x_j, u_j)) - x_{j+1}``).
One SQP iteration:

1. **Linearise** the whole horizon about the iterate (:class:`~solvers.osqp_mpc.linearize.HorizonModel`:
   two mapped CasADi calls): the step, the reset, the rows; a Hessian model of the costs (Gauss-Newton
   on the residuals the problem layer finds, or the exact Hessian of the Lagrangian, made positive
   definite block by block).
2. **Condense** (:func:`~solvers.osqp_mpc.sqp_condense.condense_model`): the linearised model in
   absolute coordinates, ``x_{j+1} = A_j x_j + B_j u_j + c_j`` with ``c_j`` carrying the defect, pre-stabilised by the
   Riccati gains of the model (``u_j = K_j x_j + v_j``), gives every state and control as an
   affine map of ``w = [x0; v; 1]``; the QP in ``v`` has the block-diagonal Hessian of the Riccati
   recursion (well conditioned where the model is unstable), the control box and the linearised
   rows as its rows, and the form of the linear MPC's
   :class:`~solvers.osqp_mpc.condense.CondensedQP` (so the same QP adapters and soft fallback
   serve it; the box rows are never relaxed). The start ``x0`` enters only its vectors.
3. **Solve** the QP and take a step along it, globalised by a backtracking line search on the
   exact L1 merit function ``cost + rho (|defects|_1 + |hard row violations|_1)`` (``rho`` raised
   as the step needs, Nocedal & Wright eq. 18.36).

Convergence is judged on the KKT residual of the iterate: the largest of the stationarity
residual ``|H d|_inf`` (``d`` the QP step in the lifted coordinates, ``H`` the stage and terminal
Hessian blocks: at the QP's optimum ``H d = -(grad L)``, the gradient of the Lagrangian at the
iterate with the QP's multipliers) and the primal infeasibility (largest defect, largest hard
row violation). ``SOLVED`` only when it is below ``kkt_tol``; the iteration
limit is ``ITERATION_LIMIT``.

The real-time iteration (RTI) is one such iteration per control call with the full step: the
*preparation* (linearise and condense about the previous plan shifted by one sample) needs no
measurement, the *feedback* (the QP's vectors for the measured state, one QP solve) is what a
real-time loop waits for; its answer is ``Status.REAL_TIME_ITERATE`` (a QP about a plan that has
not converged is not an SQP optimum).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocp_toolbox.contract.pipeline import WarmStart
from ocp_toolbox.model.problem import OCP

from .condense import CondensedQP
from .linearize import HessianKind, HorizonModel, NodeValues, RowMultipliers, StageValues, positive_definite
from .sqp_condense import HorizonRows, condense_model
from .sqp_condense import batched_matvec as _bmv

__all__ = ["Iterate", "Linearization", "SQPWorkspace"]


@dataclass
class Iterate(WarmStart):
    """An SQP iterate and its multiplier estimates; also the controller's warm start between calls.

    Attributes
    ----------
    sample : int
        The global sample its start ``X[0]`` belongs to.
    X : ndarray, shape (H + 1, nx)
    U : ndarray, shape (H, nu)
    nu_y : ndarray, shape (H, nx)
        Multipliers of the steps' values ``y_j = F(x_j, u_j)`` (exact Hessian only; zeros otherwise).
    lam_r : ndarray, shape (H, nx)
        Multipliers of ``x_{j+1} = R(y_j)`` where a reset follows step ``j`` (exact Hessian only).
    mu : RowMultipliers or None
        Multipliers of the rows (the last QP's duals); ``None``: zero (a cold start).
    prepared : Linearization or None
        The linearisation about this plan shifted to ``prepared_for`` (the RTI's preparation).
    """

    sample: int
    X: np.ndarray
    U: np.ndarray
    nu_y: np.ndarray
    lam_r: np.ndarray
    mu: RowMultipliers | None = None
    prepared: Linearization | None = None
    prepared_for: int = -1
    #: The linearisation whose QP gave this plan (the real-time iteration's; for the next preparation).
    source: Linearization | None = None
    #: KKT residual of the previous plan under its own linearisation (found by the preparation that follows it).
    kkt_residual: float = float("nan")


@dataclass
class Linearization:
    """One linearisation of a horizon: the condensed QP about a plan and what the step needs."""

    start_sample: int
    X: np.ndarray
    U: np.ndarray
    stages: StageValues
    nodes: NodeValues
    #: The condensed QP (``None`` until :meth:`SQPWorkspace.condense`, where the stage-wise QP serves instead).
    qp: CondensedQP | None
    seconds: float = 0.0
    #: Why its QP cannot be posed (a Riccati block not positive definite, numbers not finite), or "".
    unusable: str = ""
    #: Cost (soft prices in), L1 norms of the defects and of the hard rows' violations, and their largest entries.
    merit_parts: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    extra: dict[str, Any] = field(default_factory=dict)


def _unusable(qp: CondensedQP) -> str:
    """Why the QP of a linearisation cannot be solved as posed (``""`` when it can).

    Far from any plan (a state thrown off by a large disturbance, a diverged iterate) the model's
    numbers can overflow and the Riccati blocks lose definiteness; a QP solver would then fail or,
    worse, answer. Checked here once, on the blocks: the caller treats it as a failed QP.
    """
    nu = qp.nu
    blocks = qp.P[: qp.n_controls, : qp.n_controls]
    if not (np.isfinite(blocks).all() and np.isfinite(qp.q0).all() and np.isfinite(qp.C).all()):
        return "the linearisation has numbers that are not finite"
    if not np.isfinite(qp.states).all():
        return "the linearised model's state maps overflow"
    diag = blocks.reshape(qp.horizon, nu, qp.horizon, nu)[np.arange(qp.horizon), :, np.arange(qp.horizon), :]
    w = np.linalg.eigvalsh(diag) if nu > 1 else diag.reshape(-1, 1)
    scale = max(1.0, float(np.abs(w).max()))
    if w.min() <= 1e-12 * scale:
        return f"a Riccati block of the QP is not positive definite (eigenvalue {w.min():.3g})"
    return ""


class SQPWorkspace:
    """The horizon model of one phase offset and the parameter rows it reads (built once, reused).

    Parameters
    ----------
    ocp : OCP
    horizon : int
    start_sample : int
        Phase sample (or start row of a parameter trajectory) of the offset.
    model : HorizonModel
        Shared by every offset (one compiled pair of mapped functions per solver).
    rows : HorizonRows
    hessian : {"gauss-newton", "exact"}
    pd_floor : float or None
    """

    def __init__(
        self,
        ocp: OCP,
        horizon: int,
        start_sample: int,
        model: HorizonModel,
        rows: HorizonRows,
        hessian: HessianKind,
        pd_floor: float | None,
    ) -> None:
        self.ocp, self.H, self.model, self.rows = ocp, int(horizon), model, rows
        self.layout = ocp.horizon_layout(start_sample, self.H)
        self.hessian, self.pd_floor = hessian, pd_floor
        self.zero_mu = model.zero_multipliers()  # the layout of the rows' multipliers
        self._static: dict[str, Any] = {}  # what condense_model derives from the layout alone
        self.set_table(None)

    def set_table(self, table: np.ndarray | None) -> None:
        """Take the parameter rows of each step and node from ``table`` (the OCP's own when ``None``)."""
        lay = self.layout
        tab = self.ocp.parameter_values if table is None else table
        self.params = (
            np.ascontiguousarray(tab[lay.stage_row]),
            np.ascontiguousarray(tab[np.maximum(lay.terminal_row, 0)]),
            np.ascontiguousarray(tab[lay.state_row]),
            np.ascontiguousarray(tab[max(lay.final_row, 0)][None]),
        )

    def linearize(
        self, X: np.ndarray, U: np.ndarray, nu_y: np.ndarray, lam_r: np.ndarray, condense: bool = True
    ) -> Linearization:
        """Linearise about the plan ``(X, U)`` (multipliers used by the exact Hessian only), and condense.

        ``condense=False`` leaves the condensing to a later :meth:`condense` (the stage-wise QP of
        ``qp_solver="hpipm"`` needs none); :attr:`Linearization.unusable` then says only whether the
        model's numbers are finite.
        """
        t0 = time.perf_counter()
        st, nd = self.model.linearize(X, U, self.params, nu_y, lam_r)
        lin = Linearization(int(self.layout.start_sample), X, U, st, nd, None)
        lin.merit_parts = self.merit_parts(st.cost, st.term, st.y, st.reset, st.mixed, st.term_rows, nd, X)
        if condense:
            self.condense(lin)
        elif not all(np.isfinite(a).all() for a in (st.y, st.jac, st.cost_grad, st.cost_hess, nd.term_hess)):
            lin.unusable = "the linearisation has numbers that are not finite"
        lin.seconds = time.perf_counter() - t0
        return lin

    def condense(self, lin: Linearization) -> CondensedQP:
        """The condensed QP of ``lin`` (set on it, with :attr:`Linearization.unusable`); once per linearisation."""
        if lin.qp is not None:
            return lin.qp
        st, nd, X, U = lin.stages, lin.nodes, lin.X, lin.U
        riccati_floor = 1e-10 if self.pd_floor is None else self.pd_floor

        def condensed() -> CondensedQP:
            return condense_model(
                self.ocp, self.layout, self.rows, st, nd, X, U, self.model, riccati_floor, self._static
            )

        qp = condensed()
        why = _unusable(qp)
        if self.pd_floor is not None and why:
            # The Hessian blocks as they are give a QP that is not convex in v (a Riccati block not positive
            # definite): make each block positive definite and condense again. Blocks that are indefinite on
            # their own but give positive Riccati blocks are kept exact (near a solution: Newton's rate).
            floor, lay = self.pd_floor, self.layout
            st.cost_hess = positive_definite(st.cost_hess, floor)
            charged = np.flatnonzero(lay.terminal_row >= 0)
            if charged.size:
                st.term_hess[charged] = positive_definite(st.term_hess[charged], floor)
            if lay.final_row >= 0:
                nd.term_hess[self.H] = positive_definite(nd.term_hess[self.H], floor)
            qp = condensed()
            why = _unusable(qp)
        lin.qp, lin.unusable = qp, why
        return qp

    def row_multipliers(self, lin: Linearization, duals: np.ndarray | None) -> RowMultipliers | None:
        """The QP's row duals placed by row (``None`` where the QP solver gives none).

        The condensed rows are, in this order before the hard rows are put first: the control box
        (linear in ``v``: no curvature, dropped), the mixed rows per step, the state rows on
        ``x_1..x_H``, the terminal rows on each charged step's value and on ``x_H`` where the end
        charges them (:func:`~solvers.osqp_mpc.sqp_condense.condense_model`).
        """
        if duals is None or duals.shape[0] != lin.qp.m or not np.isfinite(duals).all():
            return None
        *_, order, fixed = self._static["rows"]  # as condense_model unpacks it: lb, ub, soft, l1, l2, order, fixed
        y = duals
        if order is not None:
            y = np.empty_like(duals)
            y[order] = duals
        H, lay, m = self.H, self.layout, self.model
        nm, ns, nt = m.n_mixed, m.n_state, m.n_term
        mu = RowMultipliers(*(np.zeros_like(a) for a in self.zero_mu.values()))
        at = fixed
        if self.rows.mixed.size:
            mu.mixed[:] = y[at : at + H * nm].reshape(H, nm)
            at += H * nm
        if self.rows.state.size:
            mu.state[1:] = y[at : at + H * ns].reshape(H, ns)
            at += H * ns
        if self.rows.terminal.size:
            charged = np.flatnonzero(lay.terminal_row >= 0)
            mu.term[charged] = y[at : at + charged.size * nt].reshape(charged.size, nt)
            at += charged.size * nt
            if lay.final_row >= 0:
                mu.final[H] = y[at : at + nt]
        return mu

    def merit_parts(
        self,
        cost: np.ndarray,
        term: np.ndarray,
        y: np.ndarray,
        reset: np.ndarray,
        mixed: np.ndarray,
        term_rows: np.ndarray,
        nd: Any,
        X: np.ndarray,
    ) -> tuple[float, float, float, float, float]:
        """A plan's cost (soft prices in), L1 norms of its defects and hard row violations, and their maxima.

        ``nd`` holds the node values (a :class:`NodeValues` or the ``n_*`` entries of
        :meth:`HorizonModel.values`).
        """
        lay, H = self.layout, self.H
        get = (lambda k: nd[f"n_{k}"]) if isinstance(nd, dict) else (lambda k: getattr(nd, k))  # noqa: E731
        n_term, n_state, n_term_rows = get("term"), get("state"), get("term_rows")
        charged = lay.terminal_row >= 0
        total = float(cost.sum()) + float(term[charged].sum())
        if lay.final_row >= 0:
            total += float(n_term[H])
        nxt = np.where(lay.reset[:, None], reset, y)
        gaps = np.abs(nxt - X[1:])
        defects, defect_max = float(gaps.sum()), float(gaps.max(initial=0.0))
        final = n_term_rows[H:] if lay.final_row >= 0 else n_term_rows[:0]
        hard, hard_max, soft_price = self._row_violations(mixed, n_state[1:], term_rows[charged], final)
        return total + soft_price, defects, hard, defect_max, hard_max

    def _row_violations(
        self, mixed: np.ndarray, state: np.ndarray, charged: np.ndarray, final: np.ndarray
    ) -> tuple[float, float, float]:
        """L1 norm and largest entry of the hard rows' violations, and the soft rows' price, of the rows' values.

        The values by place: the mixed rows per step, the state rows on ``x_1..x_H``, the terminal rows
        on each charged step's value and (``final``, zero or one row) on ``x_H``.
        """
        hard = hard_max = soft_price = 0.0
        path, trows = self.ocp.path_rows, self.ocp.terminal_rows
        for values, rows, idx in (
            (mixed, path, self.rows.mixed),
            (state, path, self.rows.state),
            (charged, trows, self.rows.terminal),
            (final, trows, self.rows.terminal),
        ):
            if not idx.size or not values.size:
                continue
            v = np.maximum(np.maximum(rows.lb[idx] - values, values - rows.ub[idx]), 0.0)
            s = rows.soft[idx]
            hard += float(v[:, ~s].sum())
            hard_max = max(hard_max, float(v[:, ~s].max(initial=0.0)))
            if s.any():
                vs = v[:, s]
                soft_price += float((vs * rows.l1[idx][s]).sum() + (vs * vs * rows.l2[idx][s]).sum())
        return hard, hard_max, soft_price

    def linearised_violation(self, lin: Linearization, X_new: np.ndarray, U_new: np.ndarray) -> float:
        """L1 norm of the hard rows' violations at a QP answer, on the rows as ``lin`` linearises them.

        What a soft QP's answer leaves violated by its own model: the merit's predicted reduction
        along it (the linearised dynamics hold exactly at any QP answer; the rows need not).
        """
        st, nd, lay, H = lin.stages, lin.nodes, self.layout, self.H
        dz = np.concatenate([X_new[:H] - lin.X[:H], U_new - lin.U], axis=1)
        charged = np.flatnonzero(lay.terminal_row >= 0)
        mixed = st.mixed + _bmv(st.mixed_jac, dz) if self.rows.mixed.size else st.mixed
        state = nd.state[1:] + _bmv(nd.state_jac[1:], X_new[1:] - lin.X[1:]) if self.rows.state.size else nd.state[1:]
        term = st.term_rows[charged]
        final = nd.term_rows[H:] if lay.final_row >= 0 else nd.term_rows[:0]
        if self.rows.terminal.size:
            if charged.size:
                term = term + _bmv(st.term_rows_jac[charged], _bmv(st.jac[charged], dz[charged]))
            if lay.final_row >= 0:
                final = final + (nd.term_rows_jac[H] @ (X_new[H] - lin.X[H]))[None]
        return self._row_violations(mixed, state, term, final)[0]

    def evaluate(self, X: np.ndarray, U: np.ndarray) -> tuple[float, float, float, float, float]:
        """:meth:`merit_parts` of a plan (one evaluation of the horizon's values; used by the line search)."""
        v = self.model.values(X, U, self.params)
        return self.merit_parts(v["cost"], v["term"], v["y"], v["reset"], v["mixed"], v["term_rows"], v, X)

    def step_model(self, lin: Linearization, X_new: np.ndarray, U_new: np.ndarray) -> tuple[float, float]:
        """The quadratic model's change of the cost along a QP step, and the stationarity residual of the iterate.

        Both in the lifted coordinates of the iterate (``d_j = (x_j, u_j)`` of the QP's answer minus
        the iterate's), where the linearised model is well conditioned even when the condensed
        QP is not: the model change is ``sum_j g_j^T d_j + 1/2 d_j^T H_j d_j`` over the stages and
        terminal charges; at the QP's optimum its stationarity reads ``H d + g + (multiplier
        terms) = 0``, so ``|H d|_inf`` is the residual of the Lagrangian's gradient at the iterate
        with the QP's multipliers (zero exactly where the iterate is a KKT point).
        """
        st, nd, lay = lin.stages, lin.nodes, self.layout
        H = self.H
        dz = np.concatenate([X_new[:H] - lin.X[:H], U_new - lin.U], axis=1)
        Hd = _bmv(st.cost_hess, dz)
        change = float((st.cost_grad * dz).sum() + 0.5 * (Hd * dz).sum())
        stat = float(np.abs(Hd[1:]).max(initial=0.0)) if H > 1 else 0.0
        stat = max(stat, float(np.abs(Hd[0, self.ocp.nx :]).max(initial=0.0)))  # x_0 is given, not a decision
        for j in np.flatnonzero(lay.terminal_row >= 0):
            dy = st.jac[j] @ dz[j]
            Hy = st.term_hess[j] @ dy
            change += float(st.term_grad[j] @ dy + 0.5 * Hy @ dy)
            stat = max(stat, float(np.abs(Hy).max(initial=0.0)))
        if lay.final_row >= 0:
            dx = X_new[H] - lin.X[H]
            Hx = nd.term_hess[H] @ dx
            change += float(nd.term_grad[H] @ dx + 0.5 * Hx @ dx)
            stat = max(stat, float(np.abs(Hx).max(initial=0.0)))
        return change, stat

    def multipliers(
        self, lin: Linearization, X_new: np.ndarray, U_new: np.ndarray, mu: RowMultipliers | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Costate estimates at the QP's answer, by the adjoint recursion of the linearised model.

        ``nu_y[j]`` multiplies ``y_j = F(x_j, u_j)``, ``lam_r[j]`` the reset's ``x_{j+1} = R(y_j)``.
        The rows' multipliers ``mu`` (the QP's duals) add their rows' gradients; without them
        (``None``: a QP solver that gives no duals) the costates miss the active rows' share.
        """
        st, nd, lay = lin.stages, lin.nodes, self.layout
        H, nx = self.H, self.ocp.nx
        dz = np.concatenate([X_new[:H] - lin.X[:H], U_new - lin.U], axis=1)
        g = st.cost_grad[:, :nx] + _bmv(st.cost_hess[:, :nx], dz)
        if mu is not None:
            g += _bmv(np.swapaxes(st.mixed_jac[:, :, :nx], 1, 2), mu.mixed)
            g += _bmv(np.swapaxes(nd.state_jac[:H], 1, 2), mu.state[:H])
        if "costate_static" not in self._static:
            charged = lay.terminal_row >= 0
            eye = np.broadcast_to(np.eye(nx), (H, nx, nx))
            self._static["costate_static"] = (charged, lay.reset.astype(float), eye)
        charged, mask, eye = self._static["costate_static"]
        S = np.where(lay.reset[:, None, None], st.reset_jac, eye)
        t = np.zeros((H, nx))
        if charged.any():
            t[charged] = st.term_grad[charged] + _bmv(st.term_hess[charged], _bmv(st.jac[charged], dz[charged]))
            if mu is not None:
                t[charged] += _bmv(np.swapaxes(st.term_rows_jac[charged], 1, 2), mu.term[charged])
        lamH = np.zeros(nx)
        if lay.final_row >= 0:
            lamH = nd.term_grad[H] + nd.term_hess[H] @ (X_new[H] - lin.X[H])
            if mu is not None:
                lamH = lamH + nd.term_rows_jac[H].T @ mu.final[H]
        if mu is not None:
            lamH = lamH + nd.state_jac[H].T @ mu.state[H]
        nu_y, lam_r = self.model.costates(st.jac[:, :, :nx], S, g, t, mask, lamH)
        return nu_y, lam_r
