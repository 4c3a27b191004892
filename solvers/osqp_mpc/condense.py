"""Condensed linear MPC of an affine, quadratic OCP across phase resets (the QP of ``osqp-mpc``).

For a horizon of ``H`` samples from phase sample ``start_sample`` the planned states are
affine in the start state and the stacked controls ``U = [u_0; ...; u_{H-1}]``::

    X = Phi x0 + Gamma U + e

with the discrete step, the terminal cost and the reset applied wherever a phase ends
inside the horizon (the horizon rule, walked through :meth:`ocp_toolbox.HorizonLayout.walk`
on affine maps of ``w``). The cost of the plan (see :meth:`ocp_toolbox.OCP.plan_cost`) is then
the quadratic form ``1/2 w^T M w`` of ``w = [x0; U; 1]``, and every constraint row, imposed
where the rule imposes it, is affine in ``w``, so a row ``lb <= h <= ub`` becomes
``l0 - Lx x0 <= C U <= u0 - Lx x0``:

- the path rows of the states alone on ``x_1..x_H``, with the parameter row of each state;
- the path rows that involve the controls (mixed rows) on ``(x_j, u_j)``, ``j = 0..H-1``, with
  the parameter row of the step (``x_0`` is the given start state, so only ``Lx`` carries it);
- the terminal-constraint rows on the state reached by each step after which the terminal cost
  is charged (before the reset) and on ``x_H`` where the horizon's end charges it.

Declared soft rows get one slack ``s >= 0`` per place where they are imposed
(``lb - s <= h <= ub + s``, one QP row per finite side) priced ``l1 s + l2 s^2`` in the QP, so
the decisions are ``z = [U; s]``; a problem without soft rows has ``z = U``.
Everything here depends on the phase offset only, never on the start state, so a
controller prepares one :class:`CondensedQP` per offset and per call only evaluates the
vectors ``q = F x0 + q0`` and the row bounds. The numbers come from the core's
:func:`ocp_toolbox.lq.tables.linear_quadratic_data`; ``q0``, ``l0``, ``u0`` and ``M``
are all that a new parameter table changes (unless a constraint Jacobian depends on it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ocp_toolbox.lq.tables import LinearQuadraticData
from ocp_toolbox.model.constraints import ConstraintRows
from ocp_toolbox.model.layout import HorizonLayout
from ocp_toolbox.model.problem import OCP

__all__ = ["CondensedQP", "CondensedRows", "CondensedParts", "condense", "condensed_qp"]


@dataclass(frozen=True)
class CondensedQP:
    """The condensed QP of one phase offset: ``min 1/2 z^T P z + q^T z`` s.t. bounds and rows.

    The decisions are ``z = [U; s]``: the stacked controls ``U`` (``n_controls`` of them), then
    one slack per place where a declared soft row is imposed (``n_slacks``, none without soft
    rows). With ``w = [x0; U; 1]``:

    - ``q = F x0 + q0`` (a slack's entry is its ``l1``; its diagonal entry of ``P`` is ``2 l2``);
    - ``lb <= z <= ub`` (the control box, tiled over the horizon; ``s >= 0``);
    - ``l0 - Lx x0 <= C z <= u0 - Lx x0``: first the ``m_hard`` hard rows (path rows of the
      states on ``x_1..x_H``, mixed path rows on ``(x_j, u_j)``, terminal rows where the
      terminal cost is charged; rows with both bounds infinite are dropped), then one row per
      finite side of each soft place, ``h + s >= lb`` or ``h - s <= ub`` (the other side infinite);
    - ``X = states @ w``, reshaped ``(H + 1, nx)``, is the plan (after resets, the last
      state before any);
    - ``1/2 w^T M w`` plus the soft rows' prices of the plan's violations (:meth:`soft_price`) is
      the OCP's cost of the plan.

    Attributes
    ----------
    m_hard : int
        Number of hard rows (the first rows of ``C``).
    C_controls : ndarray, shape (m, n_controls)
        The rows' columns of the controls, ``C[:, :n_controls]`` (``C`` itself without slacks).
    slack_of_row : ndarray of int, shape (m - m_hard,)
        The slack of each soft row.
    soft_l1, soft_l2 : ndarray, shape (n_slacks,)
        The declared prices of each slack.
    """

    start_sample: int
    horizon: int
    nx: int
    nu: int
    P: np.ndarray
    F: np.ndarray
    q0: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    C: np.ndarray
    Lx: np.ndarray
    l0: np.ndarray
    u0: np.ndarray
    states: np.ndarray
    M: np.ndarray
    m_hard: int
    C_controls: np.ndarray
    slack_of_row: np.ndarray
    soft_l1: np.ndarray
    soft_l2: np.ndarray
    #: ``U = controls @ w`` where the decisions are not the controls themselves (the SQP's QPs, condensed in
    #: ``v`` of ``u_j = K_j x_j + v_j``); ``None``: the first ``n_controls`` decisions are the controls.
    controls: np.ndarray | None = None
    #: The first rows of ``C`` that the soft re-solve never relaxes (the control box as rows, where the
    #: decisions are not the controls).
    fixed_rows: int = 0

    def __post_init__(self) -> None:
        # Sizes read on every control call: plain attributes, not properties.
        object.__setattr__(self, "n", self.P.shape[0])
        object.__setattr__(self, "n_controls", self.horizon * self.nu)
        object.__setattr__(self, "n_slacks", self.soft_l1.shape[0])
        object.__setattr__(self, "m", self.C.shape[0])
        box = (self.lb, self.ub) if not self.n_slacks else (self.lb[: self.n_controls], self.ub[: self.n_controls])
        object.__setattr__(self, "control_box", box)
        object.__setattr__(self, "box_free", not (np.isfinite(box[0]).any() or np.isfinite(box[1]).any()))

    #: Number of decision variables ``H * nu + n_slacks``.
    n: int = field(init=False)
    #: Number of controls ``H * nu`` (the first decisions).
    n_controls: int = field(init=False)
    #: Number of slacks of the declared soft rows (the last decisions).
    n_slacks: int = field(init=False)
    #: Number of constraint rows (hard, then soft).
    m: int = field(init=False)
    #: The box of the controls ``(lb, ub)`` (the first ``n_controls`` bounds).
    control_box: tuple[np.ndarray, np.ndarray] = field(init=False)
    #: Whether the decisions are unbounded (the SQP's ``v``: its box is the rows): nothing to clip.
    box_free: bool = field(init=False)

    def linear_term(self, x0: np.ndarray) -> np.ndarray:
        """``q = F x0 + q0``."""
        return self.F @ x0 + self.q0

    def row_bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(l, u)`` of the rows ``C z`` for start state ``x0``."""
        shift = self.Lx @ x0
        return self.l0 - shift, self.u0 - shift

    def augmented(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``w = [x0; U; 1]`` (``U`` the controls, or a whole ``z`` whose controls are taken)."""
        U = np.asarray(U, dtype=float).reshape(-1)[: self.n_controls]
        return np.concatenate([x0, U, [1.0]])

    def soft_violations(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """How far controls ``U`` leave each soft row's bounds at each place, ``(n_slacks,)`` (the optimal slacks)."""
        out = np.zeros(self.n_slacks)
        if self.n_slacks:
            U = np.asarray(U, dtype=float).reshape(-1)[: self.n_controls]
            l, u = self.row_bounds(x0)
            r = self.C_controls[self.m_hard :] @ U
            side = np.maximum(np.maximum(l[self.m_hard :] - r, r - u[self.m_hard :]), 0.0)
            np.maximum.at(out, self.slack_of_row, side)
        return out

    def soft_price(self, x0: np.ndarray, U: np.ndarray) -> float:
        """``sum l1 s + l2 s^2`` over the soft places, ``s`` the violations of controls ``U`` (0 without soft rows)."""
        if not self.n_slacks:
            return 0.0
        s = self.soft_violations(x0, U)
        return float(s @ self.soft_l1 + (s * s) @ self.soft_l2)

    def plan(self, x0: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, float]:
        """Planned states ``(H + 1, nx)`` and the OCP's cost of controls ``U`` (soft prices included)."""
        w = self.augmented(x0, U)
        cost = float(0.5 * w @ self.M @ w)
        if self.n_slacks:
            cost += self.soft_price(x0, U)
        return (self.states @ w).reshape(self.horizon + 1, self.nx), cost


@dataclass(frozen=True)
class CondensedRows:
    """The rows of a condensed horizon over its controls, in the order imposed: ``l0 - Lx x0 <= C U <= u0 - Lx x0``.

    Attributes
    ----------
    C : ndarray, shape (m, n)
        The rows' columns of the decisions (the controls, or ``v`` of the SQP's QPs).
    Lx : ndarray, shape (m, nx)
        Their columns of the start state.
    l0, u0 : ndarray, shape (m,)
        Their bounds at ``x0 = 0``.
    soft : ndarray of bool, shape (m,)
        Which rows are declared soft (they get a slack each in :func:`condensed_qp`).
    l1, l2 : ndarray, shape (m,)
        The declared prices of the soft rows (read where ``soft``).
    """

    C: np.ndarray
    Lx: np.ndarray
    l0: np.ndarray
    u0: np.ndarray
    soft: np.ndarray
    l1: np.ndarray
    l2: np.ndarray


@dataclass(frozen=True)
class CondensedParts:
    """What :func:`condensed_qp` makes a :class:`CondensedQP` of: the QP over ``n = horizon * nu`` decisions.

    The linear MPC's condensing (:func:`condense`) and the SQP's
    (:func:`~solvers.osqp_mpc.sqp_condense.condense_model`) both end here. The fields are
    :class:`CondensedQP`'s before any slack (``P``, ``F``, ``q0``, ``lb``, ``ub`` over the decisions;
    ``states``, ``M``, ``controls``, ``fixed_rows`` as they are), with every row, hard and soft,
    and its prices in ``rows``.
    """

    start_sample: int
    horizon: int
    nx: int
    nu: int
    # the plan and its cost, as maps of w
    states: np.ndarray
    M: np.ndarray
    # the QP: cost, box, rows
    P: np.ndarray
    F: np.ndarray
    q0: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    rows: CondensedRows
    controls: np.ndarray | None = None
    fixed_rows: int = 0


def _add_quadratic(M: np.ndarray, Z: np.ndarray, hess: np.ndarray, lin: np.ndarray, const: float) -> None:
    """``M += `` the form of ``1/2 z^T hess z + lin^T z + const`` with ``z = Z w`` (``w`` ending in 1)."""
    M += Z.T @ hess @ Z
    g = Z.T @ lin
    M[:, -1] += g
    M[-1, :] += g
    M[-1, -1] += 2.0 * const


class _Rows:
    """The rows of a horizon in the order imposed: ``l <= C U + Lx x0 <= u``, with their soft prices."""

    def __init__(self, nx: int, n: int) -> None:
        self.nx, self.n = nx, n
        self.C: list[np.ndarray] = []
        self.Lx: list[np.ndarray] = []
        self.l: list[np.ndarray] = []
        self.u: list[np.ndarray] = []
        self.soft: list[np.ndarray] = []
        self.l1: list[np.ndarray] = []
        self.l2: list[np.ndarray] = []

    def impose(self, G: np.ndarray, h0: np.ndarray, rows: ConstraintRows, mask: np.ndarray) -> None:
        """Impose the rows ``mask`` of ``rows`` on ``h = G w + h0`` (``G`` over ``w = [x0; U; 1]``)."""
        nx, n = self.nx, self.n
        self.C.append(G[mask, nx : nx + n])
        self.Lx.append(G[mask, :nx])
        self.l.append((rows.lb - h0 - G[:, -1])[mask])
        self.u.append((rows.ub - h0 - G[:, -1])[mask])
        self.soft.append(rows.soft[mask])
        self.l1.append(rows.l1[mask])
        self.l2.append(rows.l2[mask])

    def stacked(self) -> CondensedRows:
        """Every row imposed, in order."""
        if not self.C:
            empty = np.zeros(0)
            return CondensedRows(
                np.zeros((0, self.n)), np.zeros((0, self.nx)), empty, empty, empty.astype(bool), empty, empty
            )
        return CondensedRows(
            np.vstack(self.C),
            np.vstack(self.Lx),
            np.concatenate(self.l),
            np.concatenate(self.u),
            np.concatenate(self.soft),
            np.concatenate(self.l1),
            np.concatenate(self.l2),
        )


def condense(ocp: OCP, data: LinearQuadraticData, start_sample: int, horizon: int) -> CondensedQP:
    """Build the condensed QP of the ``horizon``-step problem from phase sample ``start_sample``.

    Parameters
    ----------
    ocp : OCP
    data : LinearQuadraticData
        From :func:`linear_quadratic_data` (its parameter table is the one condensed).
    start_sample : int
        Phase sample of the start state (``0..N-1``; for a time-invariant problem with a parameter
        trajectory its start row, see :meth:`ocp_toolbox.OCP.phase_sample`).
    horizon : int

    Returns
    -------
    CondensedQP
    """
    nx, nu, H, dt = ocp.nx, ocp.nu, int(horizon), ocp.dt
    layout = ocp.horizon_layout(start_sample, H)
    n = H * nu
    d = nx + n + 1
    A, B, c = data.dynamics.A, data.dynamics.B, data.dynamics.c
    S, s = data.reset.A, data.reset.c
    Hr = dt * data.running.hessian
    Hn = data.terminal.hessian

    # The walk runs on affine maps of w = [x0; U; 1]: a state is T with x = T w, a control E with u = E w.
    # Costs accumulate into M in place (the order of the rule), so the walk's own cost sum stays unused.
    M = np.zeros((d, d))
    T0 = np.zeros((nx, d))
    T0[:, :nx] = np.eye(nx)
    charged: dict[int, tuple[np.ndarray, int]] = {}  # step (H: the final state) -> (state where charged, row)

    def control(j: int, T: np.ndarray) -> np.ndarray:
        E = np.zeros((nu, d))
        E[:, nx + j * nu : nx + (j + 1) * nu] = np.eye(nu)
        return E

    def step(j: int, T: np.ndarray, E: np.ndarray) -> np.ndarray:
        Tn = A @ T + B @ E
        Tn[:, -1] += c
        return Tn

    def reset(j: int, T: np.ndarray) -> np.ndarray:
        Tn = S @ T
        Tn[:, -1] += s
        return Tn

    def stage(j: int, T: np.ndarray, E: np.ndarray, row: int) -> float:
        _add_quadratic(M, np.vstack([T, E]), Hr, dt * data.running_linear[row], dt * float(data.running_constant[row]))
        return 0.0

    def terminal(j: int, T: np.ndarray, row: int) -> float:
        _add_quadratic(M, T, Hn, data.terminal_linear[row], float(data.terminal_constant[row]))
        charged[j] = (T, row)
        return 0.0

    states, _ = layout.walk(T0, control, step, reset, stage, terminal)
    M = 0.5 * (M + M.T)

    u_idx = slice(nx, nx + n)
    parts = CondensedParts(
        start_sample=int(layout.start_sample),
        horizon=H,
        nx=nx,
        nu=nu,
        P=np.ascontiguousarray(M[u_idx, u_idx]),
        F=np.ascontiguousarray(M[u_idx, :nx]),
        q0=np.ascontiguousarray(M[u_idx, -1]),
        lb=np.tile(ocp.u_lb, H),
        ub=np.tile(ocp.u_ub, H),
        rows=_imposed_rows(ocp, data, layout, states, charged),
        states=np.vstack(states),
        M=M,
    )
    return condensed_qp(parts)


def _imposed_rows(
    ocp: OCP,
    data: LinearQuadraticData,
    layout: HorizonLayout,
    states: list[np.ndarray],
    charged: dict[int, tuple[np.ndarray, int]],
) -> CondensedRows:
    """Every row where the horizon rule imposes it, over ``w = [x0; U; 1]`` (``states``: the walk's maps).

    Step by step: the mixed rows on ``(x_j, u_j)``, the terminal rows on the state reached by step
    ``j`` where it charges the terminal cost (``charged``: step, or ``H`` for the final state, to the
    state's map and its parameter row), the state rows on ``x_{j+1}``.
    """
    nx, nu, H = ocp.nx, ocp.nu, len(states) - 1
    n = H * nu
    path, term = ocp.path_rows, ocp.terminal_rows
    keep = np.isfinite(path.lb) | np.isfinite(path.ub)
    state_rows, mixed_rows = keep & ~path.mixed, keep & path.mixed
    keep_terminal = np.isfinite(term.lb) | np.isfinite(term.ub)
    rows = _Rows(nx, n)
    path_lq, term_lq = data.path, data.terminal_constraints
    for j in range(H):
        if mixed_rows.any():
            row = int(layout.stage_row[j])
            G = path_lq.jacobian[row] @ states[j]
            G[:, nx + j * nu : nx + (j + 1) * nu] += path_lq.control_jacobian[row]
            rows.impose(G, path_lq.offset[row], path, mixed_rows)
        if j in charged and keep_terminal.any():
            T, row = charged[j]
            rows.impose(term_lq.jacobian[row] @ T, term_lq.offset[row], term, keep_terminal)
        if state_rows.any():
            row = int(layout.state_row[j + 1])
            G = path_lq.jacobian[row] @ states[j + 1]
            rows.impose(G, path_lq.offset[row], path, state_rows)
    if H in charged and keep_terminal.any():
        T, row = charged[H]
        rows.impose(term_lq.jacobian[row] @ T, term_lq.offset[row], term, keep_terminal)
    return rows.stacked()


#: The fields of a :class:`CondensedQP` that it takes from its :class:`CondensedParts` as they are.
_AS_IN_PARTS = ("start_sample", "horizon", "nx", "nu", "states", "M", "controls", "fixed_rows")


def condensed_qp(parts: CondensedParts) -> CondensedQP:
    """A :class:`CondensedQP` from its parts over the controls, with a slack per declared soft row added.

    ``parts.rows`` holds every row in order (hard, then soft), flagged and priced. The linear
    MPC's condensing and the SQP's both end here.
    """
    n = parts.horizon * parts.nu
    rows = parts.rows
    C, Lx, l0, u0 = rows.C, rows.Lx, rows.l0, rows.u0
    P, F, q0, lb, ub = parts.P, parts.F, parts.q0, parts.lb, parts.ub
    m_hard = C.shape[0]
    slack_of_row = np.zeros(0, dtype=int)
    soft_l1 = soft_l2 = np.zeros(0)
    C_controls = C = np.ascontiguousarray(C)
    if rows.soft.any():
        C, Lx, l0, u0, P, F, q0, lb, ub, slack_of_row, soft_l1, soft_l2 = _with_slacks(parts)
        m_hard = int((~rows.soft).sum())
        C_controls = np.ascontiguousarray(C[:, :n])
    return CondensedQP(
        **{name: getattr(parts, name) for name in _AS_IN_PARTS},
        P=P,
        F=F,
        q0=q0,
        lb=lb,
        ub=ub,
        C=C,
        Lx=np.ascontiguousarray(Lx),
        l0=l0,
        u0=u0,
        m_hard=m_hard,
        C_controls=C_controls,
        slack_of_row=slack_of_row,
        soft_l1=soft_l1,
        soft_l2=soft_l2,
    )


def _with_slacks(parts: CondensedParts) -> tuple[np.ndarray, ...]:
    """The QP over ``z = [U; s]`` with a slack per soft row: hard rows first, then a row per finite soft side.

    A soft place ``lb <= h <= ub`` with slack ``k`` becomes ``h + s_k >= lb`` and ``h - s_k <= ub``
    (each where that bound is finite), so ``s_k`` is at least its violation; ``s_k`` costs
    ``l1 s_k + l2 s_k^2`` (``P`` gets ``2 l2``, ``q`` gets ``l1``) and is bounded below by 0.

    Returns
    -------
    tuple
        ``C, Lx, l0, u0, P, F, q0, lb, ub, slack_of_row, soft_l1, soft_l2``.
    """
    rows = parts.rows
    C, Lx, l0, u0, l1, l2 = np.ascontiguousarray(rows.C), rows.Lx, rows.l0, rows.u0, rows.l1, rows.l2
    P, F = parts.P, parts.F
    n = C.shape[1]
    hard, places = np.flatnonzero(~rows.soft), np.flatnonzero(rows.soft)
    ns = places.size
    lower = np.flatnonzero(np.isfinite(l0[places]))  # slacks with a finite lower side
    upper = np.flatnonzero(np.isfinite(u0[places]))
    lo_rows, up_rows = places[lower], places[upper]
    E_lo, E_up = np.zeros((lower.size, ns)), np.zeros((upper.size, ns))
    E_lo[np.arange(lower.size), lower] = 1.0
    E_up[np.arange(upper.size), upper] = 1.0
    C_z = np.vstack(
        [
            np.hstack([C[hard], np.zeros((hard.size, ns))]),
            np.hstack([C[lo_rows], E_lo]),
            np.hstack([C[up_rows], -E_up]),
        ]
    )
    Lx_z = np.vstack([Lx[hard], Lx[lo_rows], Lx[up_rows]])
    l0_z = np.concatenate([l0[hard], l0[lo_rows], np.full(upper.size, -np.inf)])
    u0_z = np.concatenate([u0[hard], np.full(lower.size, np.inf), u0[up_rows]])
    P_z = np.zeros((n + ns, n + ns))
    P_z[:n, :n] = P
    P_z[n:, n:] = np.diag(2.0 * l2[places])
    F_z = np.vstack([F, np.zeros((ns, F.shape[1]))])
    q0_z = np.concatenate([parts.q0, l1[places]])
    lb_z = np.concatenate([parts.lb, np.zeros(ns)])
    ub_z = np.concatenate([parts.ub, np.full(ns, np.inf)])
    slack_of_row = np.concatenate([lower, upper])
    return (
        np.ascontiguousarray(C_z),
        Lx_z,
        l0_z,
        u0_z,
        P_z,
        F_z,
        q0_z,
        lb_z,
        ub_z,
        slack_of_row,
        l1[places].copy(),
        l2[places].copy(),
    )
