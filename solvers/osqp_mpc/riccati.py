"""The Riccati and costate recursions of a linearised horizon, generated as CasADi functions of flat buffers.

:func:`riccati_function` gives the gains ``K_j`` of ``u_j = K_j x_j + v_j``, the Riccati blocks and
linear terms of the QP in ``v`` and the closed-loop state maps ``x_j = T_j [x0; v; 1]``
(:meth:`~solvers.osqp_mpc.linearize.HorizonModel.stabilise`); :func:`costate_function` the adjoint
recursion of the exact Hessian's costates (:meth:`~solvers.osqp_mpc.linearize.HorizonModel.costates`).
Each is one function of one flat input (:class:`~solvers.osqp_mpc.codegen.FlatFunction`): without
``jit`` the ``H`` steps are inlined into one SX function; with ``jit`` one step of each recursion is
compiled to C and run over the horizon by ``mapaccum`` in an MX function.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction

from .codegen import FlatFunction, Packer, columns, compile_function, from_rowmajor, rowmajor

__all__ = ["riccati_function", "costate_function"]


def _backward(
    nx: int, nu: int, P: ca.SX, p: ca.SX, A: ca.SX, B: ca.SX, c: ca.SX, Hj: ca.SX, hj: ca.SX, floor: ca.SX
) -> tuple[ca.SX, ...]:
    """One backward Riccati step: the value function ``(P, p)`` before step ``j``, its gain, ``Quu`` and ``qu``."""
    AB = ca.horzcat(A, B)
    Q = Hj + ca.mtimes([AB.T, P, AB])
    q = hj + ca.mtimes(AB.T, ca.mtimes(P, c) + p)
    Quu, Qux = Q[nx:, nx:], Q[nx:, :nx]
    K = -ca.solve(Quu + floor * ca.SX.eye(nu), Qux)
    Pn = Q[:nx, :nx] + ca.mtimes(Qux.T, K)
    return 0.5 * (Pn + Pn.T), q[:nx] + ca.mtimes(K.T, q[nx:]), K, Quu, q[nx:]


def _forward(d: int, T: ca.SX, A: ca.SX, B: ca.SX, c: ca.SX, K: ca.SX, select: ca.SX) -> ca.SX:
    """One forward step of the closed-loop map ``x_{j+1} = T_{j+1} w`` (``select``: ``(nu, d)``, places ``v_j``)."""
    last = ca.DM.zeros(1, d)  # the constant column is the last one
    last[0, d - 1] = 1.0
    return ca.mtimes(A + ca.mtimes(B, K), T) + ca.mtimes(B, select) + ca.mtimes(c, last)


def riccati_function(H: int, nx: int, nu: int, jit: bool) -> FlatFunction:
    """The Riccati recursion (gains, block Hessians, linear terms) and the closed-loop maps: one function.

    Inputs ``A`` ``(H, nx, nx)``, ``B`` ``(H, nx, nu)``, ``c`` ``(H, nx)``, ``hess``
    ``(H + 1, nz, nz)``, ``lin`` ``(H + 1, nz)``, ``floor``; outputs ``K``, ``T``, ``Quu``, ``qu``
    (see :meth:`~solvers.osqp_mpc.linearize.HorizonModel.stabilise`).
    """
    nz, d = nx + nu, nx + H * nu + 1
    inp = Packer()
    inp.add("A", H, nx, nx)
    inp.add("B", H, nx, nu)
    inp.add("c", H, nx)
    inp.add("hess", H + 1, nz, nz)
    inp.add("lin", H + 1, nz)
    inp.add("floor", 1)
    out = Packer()
    out.add("K", H, nu, nx)
    out.add("T", H + 1, nx, d)
    out.add("Quu", H, nu, nu)
    out.add("qu", H, nu)
    fn = _riccati_mapped(inp, H, nx, nu) if jit else _riccati_inline(inp, H, nx, nu)
    return FlatFunction(BufferedFunction(fn), inp, out)


def _riccati_inline(inp: Packer, H: int, nx: int, nu: int) -> ca.Function:
    """:func:`riccati_function` as one SX function with the ``H`` steps inlined."""
    d = nx + H * nu + 1
    w = ca.SX.sym("w", inp.size)
    A, B, c = inp.symbols(w, "A"), inp.symbols(w, "B"), inp.symbols(w, "c")
    Hs, hs = inp.symbols(w, "hess"), inp.symbols(w, "lin")
    floor = w[inp.slots["floor"][0]]
    P, p = Hs[H][:nx, :nx], hs[H][:nx]
    K: list[ca.SX] = [ca.SX()] * H
    Quus: list[ca.SX] = [ca.SX()] * H
    qus: list[ca.SX] = [ca.SX()] * H
    for j in range(H - 1, -1, -1):
        P, p, K[j], Quus[j], qus[j] = _backward(nx, nu, P, p, A[j], B[j], c[j], Hs[j], hs[j], floor)
    T = [ca.horzcat(ca.SX.eye(nx), ca.SX.zeros(nx, d - nx))]
    for j in range(H):
        select = ca.SX.zeros(nu, d)
        select[:, nx + j * nu : nx + (j + 1) * nu] = ca.SX.eye(nu)
        T.append(_forward(d, T[j], A[j], B[j], c[j], K[j], select))
    res = ca.vertcat(*[rowmajor(m) for m in (*K, *T, *Quus, *qus)])
    return ca.Function("riccati", [w], [res])


def _riccati_mapped(inp: Packer, H: int, nx: int, nu: int) -> ca.Function:
    """:func:`riccati_function` with its backward and forward steps compiled to C, mapped by ``mapaccum``."""
    nz, d = nx + nu, nx + H * nu + 1
    rm = from_rowmajor
    # Step functions over row-major columns, compiled; the recursions as mapaccum over the horizon.
    state_b = ca.SX.sym("state", nx * nx + nx)
    col_b = ca.SX.sym("col", nx * nx + nx * nu + nx + nz * nz + nz + 1)
    sizes = (nx * nx, nx * nu, nx, nz * nz, nz, 1)
    parts = ca.vertsplit(col_b, list(np.cumsum((0, *sizes))))
    Pn, pn, Kj, Quu, qu = _backward(
        nx,
        nu,
        rm(state_b[: nx * nx], nx, nx),
        state_b[nx * nx :],
        rm(parts[0], nx, nx),
        rm(parts[1], nx, nu),
        parts[2],
        rm(parts[3], nz, nz),
        parts[4],
        parts[5],
    )
    step_b = compile_function(
        "riccati_backward",
        [state_b, col_b],
        [ca.vertcat(rowmajor(Pn), pn), ca.vertcat(rowmajor(Kj), rowmajor(Quu), qu)],
        True,
    )
    state_f = ca.SX.sym("T", nx * d)
    col_f = ca.SX.sym("col", nx * nx + nx * nu + nx + nu * nx + nu * d)
    sizes_f = (nx * nx, nx * nu, nx, nu * nx, nu * d)
    pf = ca.vertsplit(col_f, list(np.cumsum((0, *sizes_f))))
    Tn = _forward(
        d, rm(state_f, nx, d), rm(pf[0], nx, nx), rm(pf[1], nx, nu), pf[2], rm(pf[3], nu, nx), rm(pf[4], nu, d)
    )
    step_f = compile_function("riccati_forward", [state_f, col_f], [rowmajor(Tn)], True)

    w = ca.MX.sym("w", inp.size)
    A, B, c, Hs, hs = (columns(inp, w, key) for key in ("A", "B", "c", "hess", "lin"))
    floor = w[inp.slots["floor"][0]]
    reverse = list(range(H - 1, -1, -1))
    cols = ca.vertcat(A, B, c, Hs[:, :H], hs[:, :H], ca.repmat(floor, 1, H))[:, reverse]
    Hf = rm(Hs[:, H], nz, nz)[:nx, :nx]
    start = ca.vertcat(ca.vec(Hf.T), hs[:nx, H])
    _, per_step = step_b.mapaccum(H)(start, cols)
    per_step = per_step[:, reverse]  # back in the order of the steps
    Kcols = per_step[: nu * nx, :]
    selectors = np.zeros((nu * d, H))
    for j in range(H):
        S = np.zeros((nu, d))
        S[:, nx + j * nu : nx + (j + 1) * nu] = np.eye(nu)
        selectors[:, j] = S.reshape(-1)
    T0 = np.hstack([np.eye(nx), np.zeros((nx, d - nx))]).reshape(-1)
    Ts = step_f.mapaccum(H)(ca.DM(T0), ca.vertcat(A, B, c, Kcols, ca.DM(selectors)))
    res = ca.vertcat(
        ca.vec(Kcols),
        ca.DM(T0),
        ca.vec(Ts),
        ca.vec(per_step[nu * nx : nu * nx + nu * nu, :]),
        ca.vec(per_step[nu * nx + nu * nu :, :]),
    )
    return ca.Function("riccati", [w], [res])


def _costate_step(lam: ca.SX, A: ca.SX, S: ca.SX, g: ca.SX, t: ca.SX, mask: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """One adjoint step: ``lam_j``, ``nu_j`` and the reset's costate from ``lam_{j+1}``."""
    nu = ca.mtimes(S.T, lam) + t
    return g + ca.mtimes(A.T, nu), nu, mask * lam


def costate_function(H: int, nx: int, jit: bool) -> FlatFunction:
    """The adjoint recursion ``lam_j = g_j + A_j^T nu_j``, ``nu_j = S_j^T lam_{j+1} + t_j``, as one function.

    Per step ``j``: ``A`` the step's Jacobian in ``x``, ``S`` the reset's Jacobian (the identity
    where none follows), ``g`` the stage model's gradient in ``x``, ``t`` what a terminal charge on
    ``y_j`` adds, ``mask`` 1 where a reset follows; ``lamH`` the costate of ``x_H``. Outputs
    ``nu_y`` (the costate of each ``y_j``) and ``lam_r`` (that of each reset's output, 0 elsewhere).
    """
    inp = Packer()
    inp.add("A", H, nx, nx)
    inp.add("S", H, nx, nx)
    inp.add("g", H, nx)
    inp.add("t", H, nx)
    inp.add("mask", H)
    inp.add("lamH", 1, nx)
    out = Packer()
    out.add("nu_y", H, nx)
    out.add("lam_r", H, nx)

    if not jit:
        w = ca.SX.sym("w", inp.size)
        A, S, g, t = (inp.symbols(w, key) for key in ("A", "S", "g", "t"))
        mask = inp.symbols(w, "mask")
        lam = inp.symbols(w, "lamH")[0]
        nus: list[ca.SX] = [ca.SX()] * H
        lrs: list[ca.SX] = [ca.SX()] * H
        for j in range(H - 1, -1, -1):
            lam, nus[j], lrs[j] = _costate_step(lam, A[j], S[j], g[j], t[j], mask[j])
        return FlatFunction(BufferedFunction(ca.Function("costates", [w], [ca.vertcat(*nus, *lrs)])), inp, out)

    lam_s = ca.SX.sym("lam", nx)
    col = ca.SX.sym("col", 2 * nx * nx + 2 * nx + 1)
    parts = ca.vertsplit(col, list(np.cumsum((0, nx * nx, nx * nx, nx, nx, 1))))
    rm = from_rowmajor
    lam_n, nu, lr = _costate_step(lam_s, rm(parts[0], nx, nx), rm(parts[1], nx, nx), parts[2], parts[3], parts[4])
    step_c = compile_function("costate_step", [lam_s, col], [lam_n, ca.vertcat(nu, lr)], True)
    w = ca.MX.sym("w", inp.size)
    reverse = list(range(H - 1, -1, -1))
    cols = ca.vertcat(*(columns(inp, w, key) for key in ("A", "S", "g", "t", "mask")))[:, reverse]
    _, per_step = step_c.mapaccum(H)(columns(inp, w, "lamH"), cols)
    per_step = per_step[:, reverse]
    res = ca.vertcat(ca.vec(per_step[:nx, :]), ca.vec(per_step[nx:, :]))
    return FlatFunction(BufferedFunction(ca.Function("costates", [w], [res])), inp, out)
