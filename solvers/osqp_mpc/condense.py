"""Condensed linear MPC of an affine, quadratic OCP across phase resets (the QP of ``osqp-mpc``).

For a horizon of ``H`` samples from phase sample ``start_sample`` the planned states are
affine in the start state and the stacked controls ``U = [u_0; ...; u_{H-1}]``::

    X = Phi x0 + Gamma U + e

with the discrete step, the terminal cost and the reset applied wherever a phase ends
inside the horizon (the horizon rule, walked through :meth:`ocp_toolbox.HorizonLayout.walk`
on affine maps of ``w``). The cost of the plan (see :meth:`ocp_toolbox.OCP.plan_cost`) is then
the quadratic form ``1/2 w^T M w`` of ``w = [x0; U; 1]``, and the path constraints
``h_lb <= h(x_j, p) <= h_ub`` on ``x_1..x_H`` become rows ``l0 - Lx x0 <= C U <= u0 - Lx x0``.
Everything here depends on the phase offset only, never on the start state, so a
controller prepares one :class:`CondensedQP` per offset and per call only evaluates the
vectors ``q = F x0 + q0`` and the row bounds. The numbers come from the core's
:func:`ocp_toolbox.lq.tables.linear_quadratic_data`; ``q0``, ``l0``, ``u0`` and ``M``
are all that a new parameter table changes (unless the path Jacobian depends on it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp_toolbox.lq.tables import LinearQuadraticData
from ocp_toolbox.model.problem import OCP

__all__ = ["CondensedQP", "condense"]


@dataclass(frozen=True)
class CondensedQP:
    """The condensed QP of one phase offset: ``min 1/2 U^T P U + q^T U`` s.t. box and rows.

    With ``w = [x0; U; 1]``:

    - ``q = F x0 + q0``;
    - ``lb <= U <= ub`` (the control box, tiled over the horizon);
    - ``l0 - Lx x0 <= C U <= u0 - Lx x0`` (path constraints on ``x_1..x_H``; rows with both
      bounds infinite are dropped);
    - ``X = states @ w``, reshaped ``(H + 1, nx)``, is the plan (after resets, the last
      state before any);
    - ``1/2 w^T M w`` is the OCP's cost of the plan.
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

    @property
    def n(self) -> int:
        """Number of decision variables ``H * nu``."""
        return self.horizon * self.nu

    @property
    def m(self) -> int:
        """Number of constraint rows (path constraints)."""
        return self.C.shape[0]

    def linear_term(self, x0: np.ndarray) -> np.ndarray:
        """``q = F x0 + q0``."""
        return self.F @ x0 + self.q0

    def row_bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(l, u)`` of the rows ``C U`` for start state ``x0``."""
        shift = self.Lx @ x0
        return self.l0 - shift, self.u0 - shift

    def augmented(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``w = [x0; U; 1]``."""
        return np.concatenate([x0, np.asarray(U, dtype=float).reshape(-1), [1.0]])

    def plan(self, x0: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, float]:
        """Planned states ``(H + 1, nx)`` and the OCP's cost of controls ``U``."""
        w = self.augmented(x0, U)
        return (self.states @ w).reshape(self.horizon + 1, self.nx), float(0.5 * w @ self.M @ w)


def _add_quadratic(M: np.ndarray, Z: np.ndarray, hess: np.ndarray, lin: np.ndarray, const: float) -> None:
    """``M += `` the form of ``1/2 z^T hess z + lin^T z + const`` with ``z = Z w`` (``w`` ending in 1)."""
    M += Z.T @ hess @ Z
    g = Z.T @ lin
    M[:, -1] += g
    M[-1, :] += g
    M[-1, -1] += 2.0 * const


def condense(ocp: OCP, data: LinearQuadraticData, start_sample: int, horizon: int) -> CondensedQP:
    """Build the condensed QP of the ``horizon``-step problem from phase sample ``start_sample``.

    Parameters
    ----------
    ocp : OCP
    data : LinearQuadraticData
        From :func:`linear_quadratic_data` (its parameter table is the one condensed).
    start_sample : int
        Phase sample of the start state (``0..N-1``).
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
    keep = np.isfinite(ocp.h_lb) | np.isfinite(ocp.h_ub)

    # The walk runs on affine maps of w = [x0; U; 1]: a state is T with x = T w, a control E with u = E w.
    # Costs accumulate into M in place (the order of the rule), so the walk's own cost sum stays unused.
    M = np.zeros((d, d))
    T0 = np.zeros((nx, d))
    T0[:, :nx] = np.eye(nx)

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
        return 0.0

    states, _ = layout.walk(T0, control, step, reset, stage, terminal)
    M = 0.5 * (M + M.T)

    rows_C, rows_x, rows_l, rows_u = [], [], [], []
    if ocp.nh:
        for j in range(H):
            row = int(layout.state_row[j + 1])
            G = data.path_jacobian[row] @ states[j + 1]
            h0 = data.path_offset[row]
            rows_C.append(G[keep, nx : nx + n])
            rows_x.append(G[keep, :nx])
            rows_l.append((ocp.h_lb - h0 - G[:, -1])[keep])
            rows_u.append((ocp.h_ub - h0 - G[:, -1])[keep])

    u_idx = slice(nx, nx + n)
    if rows_C:
        C, Lx = np.vstack(rows_C), np.vstack(rows_x)
        l0, u0 = np.concatenate(rows_l), np.concatenate(rows_u)
    else:
        C, Lx = np.zeros((0, n)), np.zeros((0, nx))
        l0, u0 = np.zeros(0), np.zeros(0)
    return CondensedQP(
        start_sample=int(layout.start_sample),
        horizon=H,
        nx=nx,
        nu=nu,
        P=np.ascontiguousarray(M[u_idx, u_idx]),
        F=np.ascontiguousarray(M[u_idx, :nx]),
        q0=np.ascontiguousarray(M[u_idx, -1]),
        lb=np.tile(ocp.u_lb, H),
        ub=np.tile(ocp.u_ub, H),
        C=np.ascontiguousarray(C),
        Lx=np.ascontiguousarray(Lx),
        l0=l0,
        u0=u0,
        states=np.vstack(states),
        M=M,
    )
