"""Condensed linear MPC of an affine, quadratic OCP across phase resets (shared by ``osqp-mpc`` and tests).

For a horizon of ``H`` samples from phase sample ``start_sample`` the planned states are
affine in the start state and the stacked controls ``U = [u_0; ...; u_{H-1}]``::

    X = Phi x0 + Gamma U + e

with the discrete step, the terminal cost and the reset applied wherever a phase ends
inside the horizon. The cost of the plan (see :meth:`ocp_toolbox.OCP.plan_cost`) is then
the quadratic form ``1/2 w^T M w`` of ``w = [x0; U; 1]``, and the path constraints
``h_lb <= h(x_j, p) <= h_ub`` on ``x_1..x_H`` become rows ``l0 - Lx x0 <= C U <= u0 - Lx x0``.
Everything here depends on the phase offset only, never on the start state, so a
controller prepares one :class:`CondensedQP` per offset and per call only evaluates the
vectors ``q = F x0 + q0`` and the row bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ocp_toolbox.errors import UnsupportedProblemError
from ocp_toolbox.problem import OCP, AffineModel, QuadraticCost

__all__ = ["LinearQuadraticData", "CondensedQP", "linear_quadratic_data", "condense"]


@dataclass(frozen=True)
class LinearQuadraticData:
    """The numbers of an affine OCP with quadratic costs and path constraints affine in the state.

    Attributes
    ----------
    dynamics : AffineModel
        ``x+ = A x + B u + c``.
    reset : AffineModel
        ``x+ = S x + s`` (in ``A`` and ``c``).
    running, terminal : QuadraticCost
        Running cost *rate* in ``[x; u]`` and terminal cost in ``x``.
    running_linear, running_constant : ndarray
        Per phase sample ``i = 0..N``: linear term ``(N + 1, nx + nu)`` and constant ``(N + 1,)``
        of the running cost rate.
    terminal_linear, terminal_constant : ndarray
        The same for the terminal cost, ``(N + 1, nx)`` and ``(N + 1,)``.
    path_jacobian : ndarray, shape (N + 1, nh, nx)
        ``dh/dx`` per phase sample (constant in ``x``).
    path_offset : ndarray, shape (N + 1, nh)
        ``h(0, p)`` per phase sample.
    """

    dynamics: AffineModel
    reset: AffineModel
    running: QuadraticCost
    terminal: QuadraticCost
    running_linear: np.ndarray
    running_constant: np.ndarray
    terminal_linear: np.ndarray
    terminal_constant: np.ndarray
    path_jacobian: np.ndarray
    path_offset: np.ndarray


def linear_quadratic_data(ocp: OCP, who: str) -> LinearQuadraticData:
    """Extract the linear-quadratic structure ``who`` needs, or say why the problem does not have it.

    Raises
    ------
    UnsupportedProblemError
        If the dynamics or reset are not affine, a cost is not a convex quadratic, or a path
        constraint is nonlinear in the state.
    """
    dynamics = ocp.affine_dynamics(who)
    reset = ocp.affine_reset(who)
    running = ocp.quadratic_running_cost(who)
    terminal = ocp.quadratic_terminal_cost(who)
    jac = ca.jacobian(ocp.path_expr, ocp.x)
    if ocp.nh and ca.depends_on(jac, ocp.x):
        raise UnsupportedProblemError(
            f"{who} needs path constraints that are affine in the state (they become rows of the QP), but "
            f"h(x, p) of {ocp.name!r} is nonlinear in x; use 'ipopt-ms' for nonlinear constraints."
        )
    zero = ca.DM.zeros(ocp.nx)
    path = ca.Function(
        "h_affine", [ocp.p], [ca.substitute(jac, ocp.x, zero), ca.substitute(ocp.path_expr, ocp.x, zero)]
    )
    rows = range(ocp.N + 1)
    params = [ocp.parameter(i) for i in rows]
    paths = [path(p) for p in params]
    return LinearQuadraticData(
        dynamics=dynamics,
        reset=reset,
        running=running,
        terminal=terminal,
        running_linear=np.array([np.array(running.linear(p), dtype=float).reshape(-1) for p in params]),
        running_constant=np.array([float(running.constant(p)) for p in params]),
        terminal_linear=np.array([np.array(terminal.linear(p), dtype=float).reshape(-1) for p in params]),
        terminal_constant=np.array([float(terminal.constant(p)) for p in params]),
        path_jacobian=np.array([np.array(J, dtype=float).reshape(ocp.nh, ocp.nx) for J, _ in paths]),
        path_offset=np.array([np.array(h0, dtype=float).reshape(ocp.nh) for _, h0 in paths]),
    )


@dataclass(frozen=True)
class CondensedQP:
    """The condensed QP of one phase offset: ``min 1/2 U^T P U + q^T U`` s.t. box and rows.

    With ``w = [x0; U; 1]``:

    - ``q = F x0 + q0``;
    - ``lb <= U <= ub`` (the control box, tiled over the horizon);
    - ``l0 - Lx x0 <= C U <= u0 - Lx x0`` (path constraints on ``x_1..x_H``; rows with both
      bounds infinite are dropped); ``row_step[r]`` is the plan index ``j`` of row ``r``;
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
    row_step: np.ndarray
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
        From :func:`linear_quadratic_data`.
    start_sample : int
        Phase sample of the start state (``0..N-1``).
    horizon : int

    Returns
    -------
    CondensedQP
    """
    nx, nu, H, N, dt = ocp.nx, ocp.nu, int(horizon), ocp.N, ocp.dt
    layout = ocp.horizon_layout(start_sample, H)
    n = H * nu
    d = nx + n + 1
    A, B, c = data.dynamics.A, data.dynamics.B, data.dynamics.c
    S, s = data.reset.A, data.reset.c
    Hr = dt * data.running.hessian
    Hn = data.terminal.hessian

    def running(i: int) -> tuple[np.ndarray, float]:
        return dt * data.running_linear[i], dt * float(data.running_constant[i])

    def terminal(i: int) -> tuple[np.ndarray, float]:
        return data.terminal_linear[i], float(data.terminal_constant[i])

    keep = np.isfinite(ocp.h_lb) | np.isfinite(ocp.h_ub)

    M = np.zeros((d, d))
    T = np.zeros((nx, d))
    T[:, :nx] = np.eye(nx)
    states = [T]
    rows_C, rows_x, rows_l, rows_u, rows_j = [], [], [], [], []
    for j in range(H):
        i = int(layout.sample[j])
        E = np.zeros((nu, d))
        E[:, nx + j * nu : nx + (j + 1) * nu] = np.eye(nu)
        lin, const = running(i)
        _add_quadratic(M, np.vstack([T, E]), Hr, lin, const)
        Tn = A @ T + B @ E
        Tn[:, -1] += c
        if layout.phase_end[j]:
            _add_quadratic(M, Tn, Hn, *terminal(N))
            if j < H - 1:
                Tn = S @ Tn
                Tn[:, -1] += s
        T = Tn
        states.append(T)
        if ocp.nh:
            i_next = int(layout.sample[j + 1]) if j + 1 < H else layout.final_sample
            G = data.path_jacobian[i_next] @ T
            h0 = data.path_offset[i_next]
            rows_C.append(G[keep, nx : nx + n])
            rows_x.append(G[keep, :nx])
            rows_l.append((ocp.h_lb - h0 - G[:, -1])[keep])
            rows_u.append((ocp.h_ub - h0 - G[:, -1])[keep])
            rows_j.append(np.full(int(keep.sum()), j + 1))
    if H and not layout.ends_on_phase_end:
        _add_quadratic(M, T, Hn, *terminal(layout.final_sample))
    M = 0.5 * (M + M.T)

    u_idx = slice(nx, nx + n)
    if rows_C:
        C, Lx = np.vstack(rows_C), np.vstack(rows_x)
        l0, u0, row_step = np.concatenate(rows_l), np.concatenate(rows_u), np.concatenate(rows_j)
    else:
        C, Lx = np.zeros((0, n)), np.zeros((0, nx))
        l0, u0, row_step = np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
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
        row_step=row_step.astype(int),
        states=np.vstack(states),
        M=M,
    )
