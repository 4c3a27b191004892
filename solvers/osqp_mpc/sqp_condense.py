"""The condensed QP of a horizon's linearisation, in ``v`` of the Riccati pre-stabilised ``u_j = K_j x_j + v_j``.

The SQP's condensing (step 2 of :mod:`solvers.osqp_mpc.sqp`): the linearised model in absolute
coordinates, ``x_{j+1} = A_j x_j + B_j u_j + c_j`` with ``c_j`` carrying the defect, is
pre-stabilised by the Riccati gains of the model and Hessian model
(:meth:`~solvers.osqp_mpc.linearize.HorizonModel.stabilise`), which gives every state and control
as an affine map of ``w = [x0; v; 1]``. The QP in ``v`` has the block-diagonal Hessian of the
Riccati recursion, the control box and the linearised rows as its rows, and the form of the linear
MPC's :class:`~solvers.osqp_mpc.condense.CondensedQP` (built by the same
:func:`~solvers.osqp_mpc.condense.condensed_qp`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.model.problem import OCP

from .condense import CondensedParts, CondensedQP, CondensedRows, condensed_qp
from .linearize import HorizonModel, NodeValues, StageValues

__all__ = ["HorizonRows", "affine_steps", "batched_matvec", "condense_model", "quadratic_model"]


@dataclass(frozen=True)
class HorizonRows:
    """Which constraint rows are imposed (a finite bound), split by where: indices into the OCP's rows."""

    state: np.ndarray
    mixed: np.ndarray
    terminal: np.ndarray

    @classmethod
    def of(cls, ocp: OCP) -> HorizonRows:
        """The rows of ``ocp`` with a finite bound."""
        path, term = ocp.path_rows, ocp.terminal_rows
        keep = np.isfinite(path.lb) | np.isfinite(path.ub)
        return cls(
            np.flatnonzero(keep & ~path.mixed),
            np.flatnonzero(keep & path.mixed),
            np.flatnonzero(np.isfinite(term.lb) | np.isfinite(term.ub)),
        )


def batched_matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A[j] @ x[j]`` for every ``j`` (batched matrix-vector products)."""
    return np.matmul(A, x[..., None])[..., 0]


_bmv = batched_matvec


def affine_steps(st: StageValues, X: np.ndarray, U: np.ndarray, reset: np.ndarray, nx: int) -> tuple[np.ndarray, ...]:
    """``A_j, B_j, c_j`` of ``x_{j+1} = A_j x_j + B_j u_j + c_j`` and ``c0_j`` of the step's value ``y_j``."""
    H = U.shape[0]
    A, B = st.jac[:, :, :nx], st.jac[:, :, nx:]
    lin = _bmv(A, X[:H]) + _bmv(B, U)
    c0 = st.y - lin  # y_j = A x_j + B u_j + c0_j (exact at the iterate)
    A_hat, B_hat, c_hat = A.copy(), B.copy(), c0.copy()
    for j in np.flatnonzero(reset):  # x_{j+1} = R(y) ~ R(y_bar) + R_y (y - y_bar)
        S = st.reset_jac[j]
        A_hat[j], B_hat[j] = S @ A[j], S @ B[j]
        c_hat[j] = st.reset[j] - S @ lin[j]
    return A_hat, B_hat, c_hat, c0


def quadratic_model(
    st: StageValues, nd: NodeValues, X: np.ndarray, zbar: np.ndarray, c0: np.ndarray, layout: Any
) -> tuple[np.ndarray, np.ndarray]:
    """The quadratic model in absolute coordinates: ``1/2 z^T H z + h^T z`` per stage (``h = g - H z_bar``).

    Each phase end's terminal cost on ``y_j = J_j z_j + c0_j`` is folded into its stage, the final
    one into the last block's ``(nx, nx)`` corner. Returns ``hess`` ``(H + 1, nz, nz)`` and ``lin``
    ``(H + 1, nz)`` as :meth:`~solvers.osqp_mpc.linearize.HorizonModel.stabilise` takes them.
    """
    H, nz = zbar.shape
    nx = X.shape[1]
    Hs = st.cost_hess
    charged = np.flatnonzero(layout.terminal_row >= 0)
    Ht = st.term_hess[charged]
    Hf = nd.term_hess[H] if layout.final_row >= 0 else np.zeros((nx, nx))
    hess = np.zeros((H + 1, nz, nz))
    lin = np.zeros((H + 1, nz))
    hess[:H] = Hs
    lin[:H] = st.cost_grad - _bmv(Hs, zbar)
    J = st.jac[charged]
    if charged.size:
        hess[charged] += np.swapaxes(J, 1, 2) @ Ht @ J
        h_y = st.term_grad[charged] - _bmv(Ht, st.y[charged]) + _bmv(Ht, c0[charged])
        lin[charged] += _bmv(np.swapaxes(J, 1, 2), h_y)
    if layout.final_row >= 0:
        hess[H, :nx, :nx] = Hf
        lin[H, :nx] = nd.term_grad[H] - Hf @ X[H]
    return hess, lin


def _closed_loop_controls(K: np.ndarray, T: np.ndarray, nx: int, nu: int) -> np.ndarray:
    """The controls of ``w = [x0; v; 1]``, ``u_j = K_j x_j + v_j``: ``(H, nu, nx + H nu + 1)``."""
    H = K.shape[0]
    Ucl = np.matmul(K, T[:H])
    idx = np.arange(H)
    for a in range(nu):
        Ucl[idx, a, nx + idx * nu + a] += 1.0
    return Ucl


def _block_hessian(Quu: np.ndarray, static: dict[str, Any]) -> np.ndarray:
    """The QP's Hessian in ``v``: the Riccati blocks ``Quu`` on the diagonal (their indices kept in ``static``)."""
    H, nu = Quu.shape[:2]
    n = H * nu
    if "P_index" not in static:
        idx = np.arange(H)
        rows_p = np.repeat(idx * nu, nu * nu) + np.tile(np.repeat(np.arange(nu), nu), H)
        cols_p = np.repeat(idx * nu, nu * nu) + np.tile(np.tile(np.arange(nu), nu), H)
        static["P_index"] = (rows_p, cols_p)
    P = np.zeros((n, n))
    P[static["P_index"]] = Quu.reshape(-1)
    return 0.5 * (P + P.T)


def _path_row_blocks(
    rows: HorizonRows, st: StageValues, nd: NodeValues, X: np.ndarray, zbar: np.ndarray, T: np.ndarray, Ucl: np.ndarray
) -> list[np.ndarray]:
    """The mixed rows on ``(x_j, u_j)`` and the state rows on ``x_1..x_H`` as rows of ``w``.

    Linearised in absolute coordinates: ``h ~ h_bar + J (z - z_bar) = (J Z) w + (h_bar - J z_bar)``.
    """
    H, d = Ucl.shape[0], Ucl.shape[2]
    blocks = []
    if rows.mixed.size:
        Z = np.concatenate([T[:H], Ucl], axis=1)
        G = np.matmul(st.mixed_jac, Z)
        G[:, :, -1] += st.mixed - _bmv(st.mixed_jac, zbar)
        blocks.append(G.reshape(-1, d))
    if rows.state.size:
        G = np.matmul(nd.state_jac[1:], T[1:])
        G[:, :, -1] += nd.state[1:] - _bmv(nd.state_jac[1:], X[1:])
        blocks.append(G.reshape(-1, d))
    return blocks


def _terminal_row_blocks(
    st: StageValues, nd: NodeValues, X: np.ndarray, T: np.ndarray, Ucl: np.ndarray, c0: np.ndarray, layout: Any
) -> list[np.ndarray]:
    """The terminal rows on each charged step's value ``y_j`` and on ``x_H`` where the end charges them, over ``w``."""
    nx = X.shape[1]
    H = Ucl.shape[0]
    A, B = st.jac[:, :, :nx], st.jac[:, :, nx:]
    blocks = []
    for j in np.flatnonzero(layout.terminal_row >= 0):
        Y = A[j] @ T[j] + B[j] @ Ucl[j]  # y_j as a map of w
        Y[:, -1] += c0[j]
        Jt = st.term_rows_jac[j]
        G = Jt @ Y
        G[:, -1] += st.term_rows[j] - Jt @ st.y[j]
        blocks.append(G)
    if layout.final_row >= 0:
        Jt = nd.term_rows_jac[H]
        G = Jt @ T[H]
        G[:, -1] += nd.term_rows[H] - Jt @ X[H]
        blocks.append(G)
    return blocks


def condense_model(
    ocp: OCP,
    layout: Any,
    rows: HorizonRows,
    st: StageValues,
    nd: NodeValues,
    X: np.ndarray,
    U: np.ndarray,
    model: HorizonModel,
    riccati_floor: float,
    static: dict[str, Any] | None = None,
) -> CondensedQP:
    """The condensed QP of the model of a horizon about the plan ``(X, U)``, in ``v`` of ``u_j = K_j x_j + v_j``.

    The decisions are ``v`` (and the soft rows' slacks); the controls are ``U = controls @ w`` with
    ``w = [x0; v; 1]``, the states ``X = states @ w``; the control box is the first ``fixed_rows``
    rows (kept hard by the soft re-solve). ``K_j`` are the Riccati gains of the linearised model
    and Hessian model (see :meth:`~solvers.osqp_mpc.linearize.HorizonModel.stabilise`).

    Parameters
    ----------
    ocp : OCP
    layout : HorizonLayout
    rows : HorizonRows
    st, nd : StageValues, NodeValues
        The horizon model at ``(X, U)``; their Hessians are the QP's as they are (made positive
        definite beforehand where they must be, see :meth:`~solvers.osqp_mpc.sqp.SQPWorkspace.linearize`).
    X, U : ndarray
        The plan, ``(H + 1, nx)`` and ``(H, nu)``.
    model : HorizonModel
        Whose compiled Riccati recursion gives the gains and closed-loop maps.
    riccati_floor : float
        Added to ``R + B^T P B`` where the recursion computes the gains.
    static : dict, optional
        What depends only on the layout (row bounds, their order, index arrays), filled on the first
        call and reused by later ones with the same layout.
    """
    nx, nu = ocp.nx, ocp.nu
    H = U.shape[0]
    n = H * nu
    d = nx + n + 1
    if static is None:
        static = {}
    A_hat, B_hat, c_hat, c0 = affine_steps(st, X, U, layout.reset, nx)
    zbar = np.concatenate([X[:H], U], axis=1)
    hess, lin = quadratic_model(st, nd, X, zbar, c0, layout)
    K, T, Quu, qu = model.stabilise(A_hat, B_hat, c_hat, hess, lin, riccati_floor)
    Ucl = _closed_loop_controls(K, T, nx, nu)  # the QP in v: the block-diagonal Quu, the linear term qu

    # The rows: the control box first (rows of v now), then the problem's; hard rows, then the declared soft ones.
    blocks = []
    finite = np.isfinite(ocp.u_lb) | np.isfinite(ocp.u_ub)
    if finite.any():
        blocks.append(Ucl[:, finite].reshape(-1, d) if not finite.all() else Ucl.reshape(-1, d))
    blocks += _path_row_blocks(rows, st, nd, X, zbar, T, Ucl)
    if rows.terminal.size:
        blocks += _terminal_row_blocks(st, nd, X, T, Ucl, c0, layout)
    if "rows" not in static:
        n_charged = int(np.count_nonzero(layout.terminal_row >= 0))
        static["rows"] = _row_bounds(ocp, layout, rows, finite, H, n_charged)
    lb, ub, soft, l1, l2, order, fixed = static["rows"]
    Gw = np.vstack(blocks) if len(blocks) > 1 else (blocks[0] if blocks else np.zeros((0, d)))
    if order is not None:
        Gw = Gw[order]

    free = np.full(n, np.inf)
    parts = CondensedParts(
        start_sample=int(layout.start_sample),
        horizon=H,
        nx=nx,
        nu=nu,
        P=_block_hessian(Quu, static),
        F=np.zeros((n, nx)),
        q0=np.ascontiguousarray(qu.reshape(-1)),
        lb=-free,
        ub=free,
        rows=CondensedRows(
            C=Gw[:, nx : nx + n], Lx=Gw[:, :nx], l0=lb - Gw[:, -1], u0=ub - Gw[:, -1], soft=soft, l1=l1, l2=l2
        ),
        states=T.reshape((H + 1) * nx, d),
        M=np.zeros((0, 0)),  # the cost is the OCP's, on the model (the QP's is that minus V_0(x0))
        controls=Ucl.reshape(n, d),
        fixed_rows=fixed,
    )
    return condensed_qp(parts)


def _row_bounds(
    ocp: OCP, layout: Any, rows: HorizonRows, finite: np.ndarray, H: int, n_charged: int
) -> tuple[Any, ...]:
    """Bounds, soft flags and prices of the condensed rows (box, mixed, state, terminal), hard rows first.

    Returns ``lb, ub, soft, l1, l2, order, fixed``: ``order`` the permutation that puts the hard
    rows first (``None`` when they already are), ``fixed`` the number of box rows (at the top).
    """
    parts = []
    if finite.any():
        lo, hi = np.tile(ocp.u_lb[finite], H), np.tile(ocp.u_ub[finite], H)
        parts.append((lo, hi, np.zeros(lo.size, dtype=bool), np.zeros(lo.size), np.zeros(lo.size)))
    fixed = parts[0][0].size if parts else 0
    path, term = ocp.path_rows, ocp.terminal_rows
    places = [(path, rows.mixed, H), (path, rows.state, H)]
    places += [(term, rows.terminal, 1)] * (n_charged + (layout.final_row >= 0 if rows.terminal.size else 0))
    for which, idx, count in places:
        if idx.size:
            tile = np.tile(idx, count)
            parts.append((which.lb[tile], which.ub[tile], which.soft[tile], which.l1[tile], which.l2[tile]))
    if not parts:
        empty = np.zeros(0)
        return empty, empty, empty.astype(bool), empty, empty, None, 0
    lb, ub, soft, l1, l2 = (np.concatenate([p[k] for p in parts]) for k in range(5))
    soft = soft.astype(bool)
    order = None
    if soft.any():
        order = np.concatenate([np.flatnonzero(~soft), np.flatnonzero(soft)])
        lb, ub, soft, l1, l2 = lb[order], ub[order], soft[order], l1[order], l2[order]
    return lb, ub, soft, l1, l2, order, fixed
