"""The first- and second-order model of a whole horizon about a plan, and its Riccati pre-stabilisation.

:class:`HorizonModel` compiles, once per problem and horizon, three CasADi functions of the
whole horizon, each with one flat input and one flat output bound to NumPy buffers
(``casadi.Function.buffer``: no conversion, no Python loop over stages):

- ``linearize``: per step ``j`` at ``(x_j, u_j)``, the discrete step ``y = F(x, u, p)`` and its
  Jacobian, the reset ``R(y, p)`` and its Jacobian (used where a phase ends), the stage cost ``dt l``
  with gradient and Hessian model, the terminal cost at ``y`` (charged where a phase ends) with
  gradient and Hessian model, the mixed path rows and the terminal rows at ``y`` with Jacobians;
  per node ``x_j`` (``j = 0..H``), the path rows of the states alone and their Jacobian, the
  terminal cost and rows (used on ``x_H`` where the horizon's end charges them);
- ``values``: the same values without derivatives (the line search's merit function);
- ``stabilise``: the Riccati recursion of the linearised model and Hessian model, giving gains
  ``K_j`` of ``u_j = K_j x_j + v_j``, and the closed-loop state maps ``x_j = T_j [x0; v; 1]``.
  Condensing in ``v`` keeps the QP well conditioned on unstable models (a cart-pole's open-loop
  sensitivities grow like ``exp(4.6 t)``; condensed in ``u`` its QP's Hessian has a condition
  number of ~1e11 at ``H = 50``, which no QP solver resolves to the SQP's tolerance).

Hessian models (``hessian``): ``"gauss-newton"`` takes ``2 J_r^T J_r`` of the cost's residuals
(:meth:`ocp_toolbox.OCP.least_squares_costs`) plus the exact Hessian of the rest, and nothing of
the model's curvature; ``"exact"`` takes the exact Hessian of the Lagrangian: the costs, the
costates times the step's and the reset's second derivatives. Either is made positive definite
block by block where it may not be (:func:`positive_definite`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction
from ocp_toolbox.model.problem import OCP

__all__ = ["HorizonModel", "StageValues", "NodeValues", "positive_definite", "HessianKind"]

HessianKind = Literal["gauss-newton", "exact"]


@dataclass
class StageValues:
    """Per-step values of a linearisation, one leading axis of length ``H`` per field."""

    y: np.ndarray  # (H, nx) the step's value F(x_j, u_j)
    jac: np.ndarray  # (H, nx, nx + nu) its Jacobian in (x, u)
    reset: np.ndarray  # (H, nx) R(y_j)
    reset_jac: np.ndarray  # (H, nx, nx)
    cost: np.ndarray  # (H,) dt l
    cost_grad: np.ndarray  # (H, nz)
    cost_hess: np.ndarray  # (H, nz, nz) the Hessian model of the stage (with the model's curvature if exact)
    term: np.ndarray  # (H,) g(y_j)
    term_grad: np.ndarray  # (H, nx)
    term_hess: np.ndarray  # (H, nx, nx)
    mixed: np.ndarray  # (H, n_mixed)
    mixed_jac: np.ndarray  # (H, n_mixed, nz)
    term_rows: np.ndarray  # (H, n_term)
    term_rows_jac: np.ndarray  # (H, n_term, nx)


@dataclass
class NodeValues:
    """Per-node values of a linearisation, one leading axis of length ``H + 1`` per field."""

    state: np.ndarray  # (H + 1, n_state)
    state_jac: np.ndarray  # (H + 1, n_state, nx)
    term: np.ndarray  # (H + 1,)
    term_grad: np.ndarray  # (H + 1, nx)
    term_hess: np.ndarray  # (H + 1, nx, nx)
    term_rows: np.ndarray  # (H + 1, n_term)
    term_rows_jac: np.ndarray  # (H + 1, n_term, nx)


def positive_definite(H: np.ndarray, floor: float) -> np.ndarray:
    """Each symmetric block of ``H`` (``(..., n, n)``) with its eigenvalues raised to at least ``floor``."""
    w, V = np.linalg.eigh(0.5 * (H + np.swapaxes(H, -1, -2)))
    if (w >= floor).all():
        return H
    np.maximum(w, floor, out=w)
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


def compile_function(name: str, inputs: list[ca.SX], outputs: list[ca.SX], jit: bool) -> ca.Function:
    """``ca.Function(name, inputs, outputs)``, compiled to C when ``jit`` (``RuntimeError`` without a compiler).

    The C source and the objects go to a temporary directory of their own (CasADi writes them to
    the working directory otherwise), removed with the function.
    """
    if not jit:
        return ca.Function(name, inputs, outputs)
    folder = tempfile.mkdtemp(prefix="ocp-toolbox-jit-")
    options = {
        "jit": True,
        "compiler": "shell",
        "jit_name": name,
        "jit_temp_suffix": False,
        "jit_cleanup": False,  # the folder goes as a whole, below (CasADi's own clean-up would find it gone)
        "jit_options": {"flags": ["-O1"], "verbose": False, "directory": folder + os.sep, "cleanup": False},
    }
    try:
        fn = ca.Function(name, inputs, outputs, options)
    except Exception:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    weakref.finalize(fn, shutil.rmtree, folder, True)
    return fn


class _Packer:
    """Named pieces of a flat vector: ``(count, rows, cols)`` blocks stored row-major, one after the other."""

    def __init__(self) -> None:
        self.slots: dict[str, tuple[int, tuple[int, ...]]] = {}
        self._ranges: dict[str, tuple[int, int, tuple[int, ...]]] = {}  # read on every evaluation
        self.size = 0

    def add(self, name: str, *shape: int) -> None:
        n = int(np.prod(shape)) if shape else 1
        self.slots[name] = (self.size, shape)
        self._ranges[name] = (self.size, self.size + n, shape)
        self.size += n

    def view(self, flat: np.ndarray, name: str) -> np.ndarray:
        start, stop, shape = self._ranges[name]
        return flat[start:stop].reshape(shape)

    def symbols(self, flat: ca.SX, name: str) -> list[ca.SX]:
        """The pieces of ``name`` as SX matrices, one per leading index: ``(rows, cols)`` blocks, columns for 2-D."""
        start, shape = self.slots[name]
        count, rows, cols = (shape + (1, 1))[:3] if len(shape) < 3 else shape
        out = []
        for k in range(count):
            v = flat[start + k * rows * cols : start + (k + 1) * rows * cols]
            out.append(ca.reshape(v, cols, rows).T if rows * cols else ca.SX(rows, cols))
        return out


def _rowmajor(M: ca.SX) -> ca.SX:
    """``M``'s entries, row by row, structural zeros included (the buffers hold dense blocks)."""
    return ca.vec(ca.densify(M).T)


def _from_rowmajor(v: ca.SX, rows: int, cols: int) -> ca.SX:
    """A ``(rows, cols)`` matrix from its entries row by row (the inverse of :func:`_rowmajor`)."""
    return ca.reshape(v, cols, rows).T


def _columns(inp: _Packer, w: ca.MX, key: str) -> ca.MX:
    """Block ``key`` of the flat input ``w`` as a matrix whose column ``j`` is the ``j``-th row of the block."""
    start, shape = inp.slots[key]
    count, width = shape[0], int(np.prod(shape[1:])) if len(shape) > 1 else 1
    return ca.reshape(w[start : start + count * width], width, count)


def _cost_hessian(expr: ca.SX, z: ca.SX, residuals: ca.SX, rest: ca.SX, kind: HessianKind) -> ca.SX:
    if kind == "exact":
        return ca.hessian(expr, z)[0]
    J = ca.jacobian(residuals, z)
    return 2.0 * ca.mtimes(J.T, J) + ca.hessian(rest, z)[0]


class HorizonModel:
    """The compiled horizon functions of ``ocp`` (see the module docstring).

    Parameters
    ----------
    ocp : OCP
    horizon : int
    hessian : {"gauss-newton", "exact"}
    state_rows, mixed_rows, terminal_rows : ndarray of int
        The path rows of the states alone, the path rows with the controls and the terminal rows
        that are imposed (those with a finite bound).
    jit : bool
        Compile the three functions to C (CasADi's JIT with the system compiler): ~7x faster
        evaluation, seconds of compilation at construction.
    """

    def __init__(
        self,
        ocp: OCP,
        horizon: int,
        hessian: HessianKind,
        state_rows: np.ndarray,
        mixed_rows: np.ndarray,
        terminal_rows: np.ndarray,
        jit: bool = False,
    ) -> None:
        self.hessian, self.jit = hessian, bool(jit)
        nx, nu, H, npar = ocp.nx, ocp.nu, int(horizon), ocp.np
        nz = nx + nu
        self.H, self.nx, self.nu = H, nx, nu
        x, u, p = ocp.x, ocp.u, ocp.p
        pt = ca.SX.sym("pt", npar)
        z = ca.vertcat(x, u)
        y = ca.SX.sym("y", nx)
        running, terminal = ocp.least_squares_costs()
        exact = hessian == "exact"

        def pick(expr: ca.SX, idx: np.ndarray) -> ca.SX:
            return expr[[int(i) for i in idx]] if len(idx) else ca.SX(0, 1)

        # ---- one step, one node (SX functions), then the horizon built from H copies of them
        f = ocp.step(x, u, p)
        h_all = ocp.path_constraints(x, u, p)
        h_mixed = pick(h_all, mixed_rows)
        to_y = (ca.vertcat(x, p), ca.vertcat(y, pt))
        g_y = ca.substitute(ocp.terminal_cost_expr, *to_y)
        h_term_y = pick(ocp.terminal_constraints(y, pt), terminal_rows)
        reset_y = ocp.reset(y, pt)
        l_expr = ocp.dt * ocp.running_cost_expr
        l_hess = ocp.dt * _cost_hessian(ocp.running_cost_expr, z, running.residuals, running.rest, hessian)
        g_hess = _cost_hessian(
            g_y, y, ca.substitute(terminal.residuals, *to_y), ca.substitute(terminal.rest, *to_y), hessian
        )
        nu_y = ca.SX.sym("nu_y", nx)  # costate of y = F(x, u) (through the reset where one follows)
        lam_r = ca.SX.sym("lam_r", nx)  # costate of x_{j+1} = R(y)
        if exact:
            l_hess = l_hess + ca.hessian(ca.dot(nu_y, f), z)[0]
            g_hess = g_hess + ca.hessian(ca.dot(lam_r, reset_y), y)[0]
        at_y = ca.Function(
            "at_y",
            [y, pt, lam_r],
            [reset_y, ca.jacobian(reset_y, y), g_y, ca.gradient(g_y, y), g_hess, h_term_y, ca.jacobian(h_term_y, y)],
        )
        stage_values = [f, ca.jacobian(f, z), l_expr, ca.gradient(l_expr, z), l_hess, h_mixed, ca.jacobian(h_mixed, z)]
        stage = ca.Function("stage", [x, u, p, pt, nu_y, lam_r], [*stage_values, *at_y(f, pt, lam_r)])
        stage_plain = ca.Function(
            "stage_values", [x, u, p, pt], [f, l_expr, h_mixed, *[at_y(f, pt, ca.DM.zeros(nx))[k] for k in (0, 2, 5)]]
        )

        h_state = ca.substitute(pick(h_all, state_rows), u, ca.DM.zeros(nu))  # rows of the states alone
        h_term = pick(ocp.terminal_constraints(x, pt), terminal_rows)
        g_x = ca.substitute(ocp.terminal_cost_expr, p, pt)
        gx_hess = _cost_hessian(
            g_x, x, ca.substitute(terminal.residuals, p, pt), ca.substitute(terminal.rest, p, pt), hessian
        )
        node = ca.Function(
            "node",
            [x, p, pt],
            [h_state, ca.jacobian(h_state, x), g_x, ca.gradient(g_x, x), gx_hess, h_term, ca.jacobian(h_term, x)],
        )
        node_plain = ca.Function("node_values", [x, p, pt], [h_state, g_x, h_term])
        self.n_state, self.n_mixed, self.n_term = h_state.size1(), h_mixed.size1(), h_term.size1()
        nm, nt, ns = self.n_mixed, self.n_term, self.n_state

        # ---- flat layouts
        inp = _Packer()
        inp.add("X", H + 1, nx)
        inp.add("U", H, nu)
        inp.add("p_stage", H, npar)
        inp.add("p_term", H, npar)
        inp.add("p_state", H + 1, npar)
        inp.add("p_final", 1, npar)
        inp.add("nu_y", H, nx)
        inp.add("lam_r", H, nx)
        self.inputs = inp
        out = _Packer()
        for name, shape in (
            ("y", (H, nx)),
            ("jac", (H, nx, nz)),
            ("cost", (H,)),
            ("cost_grad", (H, nz)),
            ("cost_hess", (H, nz, nz)),
            ("mixed", (H, nm)),
            ("mixed_jac", (H, nm, nz)),
            ("reset", (H, nx)),
            ("reset_jac", (H, nx, nx)),
            ("term", (H,)),
            ("term_grad", (H, nx)),
            ("term_hess", (H, nx, nx)),
            ("term_rows", (H, nt)),
            ("term_rows_jac", (H, nt, nx)),
            ("n_state", (H + 1, ns)),
            ("n_state_jac", (H + 1, ns, nx)),
            ("n_term", (H + 1,)),
            ("n_term_grad", (H + 1, nx)),
            ("n_term_hess", (H + 1, nx, nx)),
            ("n_term_rows", (H + 1, nt)),
            ("n_term_rows_jac", (H + 1, nt, nx)),
        ):
            out.add(name, *shape)
        self.outputs = out
        vals = _Packer()
        for name, shape in (
            ("y", (H, nx)),
            ("cost", (H,)),
            ("mixed", (H, nm)),
            ("reset", (H, nx)),
            ("term", (H,)),
            ("term_rows", (H, nt)),
            ("n_state", (H + 1, ns)),
            ("n_term", (H + 1,)),
            ("n_term_rows", (H + 1, nt)),
        ):
            vals.add(name, *shape)
        self.value_outputs = vals

        stage_in = ("X", "U", "p_stage", "p_term", "nu_y", "lam_r")
        node_in = ("X", "p_state", "p_final")
        self._linearize = BufferedFunction(
            _horizon_function("horizon_linearize", inp, H, stage, stage_in, node, node_in, jit)
        )
        self._values = BufferedFunction(
            _horizon_function("horizon_values", inp, H, stage_plain, stage_in[:4], node_plain, node_in, jit)
        )
        self._stabilise = _riccati_function(H, nx, nu, jit)
        self._costates = _costate_function(H, nx, jit) if exact else None

    # ------------------------------------------------------------------ evaluation
    def _set_inputs(
        self, buf: BufferedFunction, X: np.ndarray, U: np.ndarray, params: tuple[np.ndarray, ...], nu_y=None, lam_r=None
    ) -> None:
        inp, arg = self.inputs, buf.arg
        inp.view(arg, "X")[:] = X
        inp.view(arg, "U")[:] = U
        for name, value in zip(("p_stage", "p_term", "p_state", "p_final"), params):
            inp.view(arg, name)[:] = value
        if nu_y is not None:
            inp.view(arg, "nu_y")[:] = nu_y
            inp.view(arg, "lam_r")[:] = lam_r

    def linearize(
        self,
        X: np.ndarray,
        U: np.ndarray,
        params: tuple[np.ndarray, ...],
        nu_y: np.ndarray,
        lam_r: np.ndarray,
    ) -> tuple[StageValues, NodeValues]:
        """The model of the horizon at ``(X, U)`` with parameter rows ``params`` (stage, terminal, state, final)."""
        buf = self._linearize
        self._set_inputs(buf, X, U, params, nu_y, lam_r)
        res = buf()
        v = lambda name: self.outputs.view(res, name)  # noqa: E731
        st = StageValues(
            y=v("y"),
            jac=v("jac"),
            reset=v("reset"),
            reset_jac=v("reset_jac"),
            cost=v("cost"),
            cost_grad=v("cost_grad"),
            cost_hess=v("cost_hess"),
            term=v("term"),
            term_grad=v("term_grad"),
            term_hess=v("term_hess"),
            mixed=v("mixed"),
            mixed_jac=v("mixed_jac"),
            term_rows=v("term_rows"),
            term_rows_jac=v("term_rows_jac"),
        )
        nd = NodeValues(
            state=v("n_state"),
            state_jac=v("n_state_jac"),
            term=v("n_term"),
            term_grad=v("n_term_grad"),
            term_hess=v("n_term_hess"),
            term_rows=v("n_term_rows"),
            term_rows_jac=v("n_term_rows_jac"),
        )
        return st, nd

    def values(self, X: np.ndarray, U: np.ndarray, params: tuple[np.ndarray, ...]) -> dict[str, np.ndarray]:
        """The values of the horizon at ``(X, U)`` without derivatives (keys as :class:`StageValues`; nodes ``n_*``)."""
        buf = self._values
        self._set_inputs(buf, X, U, params)
        res = buf()
        return {name: self.value_outputs.view(res, name) for name in self.value_outputs.slots}

    def stabilise(
        self,
        A: np.ndarray,
        B: np.ndarray,
        c: np.ndarray,
        hess: np.ndarray,
        lin: np.ndarray,
        floor: float,
    ) -> tuple[np.ndarray, ...]:
        """The Riccati recursion of ``min sum 1/2 z_j^T H_j z_j + h_j^T z_j`` s.t. ``x+ = A x + B u + c``.

        ``hess`` is ``(H, nz, nz)`` plus, in one more block at the end, the final state's Hessian
        in its ``(nx, nx)`` corner; ``lin`` ``(H + 1, nz)`` the linear terms likewise; ``floor``
        regularises ``R + B^T P B`` where the gains are computed.

        With ``u_j = K_j x_j + v_j`` the cost is ``V_0(x0) + sum 1/2 v_j^T Quu_j v_j + qu_j^T v_j``
        exactly (the terms of the states telescope into the value functions), so the QP in ``v``
        has the block-diagonal Hessian ``Quu`` and a linear term that does not depend on ``x0``.

        Returns
        -------
        K : ndarray, shape (H, nu, nx)
        T : ndarray, shape (H + 1, nx, nx + H nu + 1)
            ``x_j = T_j [x0; v; 1]`` under ``u_j = K_j x_j + v_j``.
        Quu : ndarray, shape (H, nu, nu)
        qu : ndarray, shape (H, nu)
        """
        fn, inp, out = self._stabilise
        arg = fn.arg
        inp.view(arg, "A")[:] = A
        inp.view(arg, "B")[:] = B
        inp.view(arg, "c")[:] = c
        inp.view(arg, "hess")[:] = hess
        inp.view(arg, "lin")[:] = lin
        inp.view(arg, "floor")[:] = floor
        res = fn()
        return out.view(res, "K"), out.view(res, "T"), out.view(res, "Quu"), out.view(res, "qu")

    def costates(
        self, A: np.ndarray, S: np.ndarray, g: np.ndarray, t: np.ndarray, mask: np.ndarray, lamH: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The adjoint recursion of the exact Hessian's costates (see :func:`_costate_function`): ``(nu_y, lam_r)``."""
        if self._costates is None:
            raise RuntimeError("costates are compiled for the exact Hessian only")
        fn, inp, out = self._costates
        arg = fn.arg
        inp.view(arg, "A")[:] = A
        inp.view(arg, "S")[:] = S
        inp.view(arg, "g")[:] = g
        inp.view(arg, "t")[:] = t
        inp.view(arg, "mask")[:] = mask
        inp.view(arg, "lamH")[:] = lamH
        res = fn()
        return out.view(res, "nu_y"), out.view(res, "lam_r")


def _costate_function(H: int, nx: int, jit: bool) -> tuple[BufferedFunction, _Packer, _Packer]:
    """The adjoint recursion ``lam_j = g_j + A_j^T nu_j``, ``nu_j = S_j^T lam_{j+1} + t_j``, as one function.

    Per step ``j``: ``A`` the step's Jacobian in ``x``, ``S`` the reset's Jacobian (the identity
    where none follows), ``g`` the stage model's gradient in ``x``, ``t`` what a terminal charge on
    ``y_j`` adds, ``mask`` 1 where a reset follows; ``lamH`` the costate of ``x_H``. Outputs
    ``nu_y`` (the costate of each ``y_j``) and ``lam_r`` (that of each reset's output, 0 elsewhere).
    """
    inp = _Packer()
    inp.add("A", H, nx, nx)
    inp.add("S", H, nx, nx)
    inp.add("g", H, nx)
    inp.add("t", H, nx)
    inp.add("mask", H)
    inp.add("lamH", 1, nx)
    out = _Packer()
    out.add("nu_y", H, nx)
    out.add("lam_r", H, nx)

    def step(lam: ca.SX, A: ca.SX, S: ca.SX, g: ca.SX, t: ca.SX, mask: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        nu = ca.mtimes(S.T, lam) + t
        return g + ca.mtimes(A.T, nu), nu, mask * lam

    if not jit:
        w = ca.SX.sym("w", inp.size)
        A, S, g, t = (inp.symbols(w, key) for key in ("A", "S", "g", "t"))
        mask = inp.symbols(w, "mask")
        lam = inp.symbols(w, "lamH")[0]
        nus: list[ca.SX] = [ca.SX()] * H
        lrs: list[ca.SX] = [ca.SX()] * H
        for j in range(H - 1, -1, -1):
            lam, nus[j], lrs[j] = step(lam, A[j], S[j], g[j], t[j], mask[j])
        return BufferedFunction(ca.Function("costates", [w], [ca.vertcat(*nus, *lrs)])), inp, out

    lam_s = ca.SX.sym("lam", nx)
    col = ca.SX.sym("col", 2 * nx * nx + 2 * nx + 1)
    parts = ca.vertsplit(col, list(np.cumsum((0, nx * nx, nx * nx, nx, nx, 1))))
    rm = _from_rowmajor
    lam_n, nu, lr = step(lam_s, rm(parts[0], nx, nx), rm(parts[1], nx, nx), parts[2], parts[3], parts[4])
    step_c = compile_function("costate_step", [lam_s, col], [lam_n, ca.vertcat(nu, lr)], True)
    w = ca.MX.sym("w", inp.size)

    def block(key: str) -> ca.MX:
        return _columns(inp, w, key)

    reverse = list(range(H - 1, -1, -1))
    cols = ca.vertcat(block("A"), block("S"), block("g"), block("t"), block("mask"))[:, reverse]
    _, per_step = step_c.mapaccum(H)(block("lamH"), cols)
    per_step = per_step[:, reverse]
    res = ca.vertcat(ca.vec(per_step[:nx, :]), ca.vec(per_step[nx:, :]))
    return BufferedFunction(ca.Function("costates", [w], [res])), inp, out


def _horizon_function(
    name: str,
    inp: _Packer,
    H: int,
    stage: ca.Function,
    stage_in: tuple[str, ...],
    node: ca.Function,
    node_in: tuple[str, ...],
    jit: bool,
) -> ca.Function:
    """One function of the flat input: ``stage`` on each of the ``H`` steps, ``node`` on each of the ``H + 1`` nodes.

    The output is field by field (each of ``stage``'s outputs over the steps, then each of ``node``'s
    over the nodes), each block row-major per step, as :class:`_Packer` reads it. Without ``jit`` the
    steps are inlined into one SX function (the fastest to evaluate in CasADi's virtual machine);
    with ``jit`` only ``stage`` and ``node`` are compiled to C (seconds, whatever ``H``) and mapped
    over the horizon by an MX function around them.
    """
    if not jit:
        w = ca.SX.sym("w", inp.size)
        pieces = {key: inp.symbols(w, key) for key in set(stage_in) | set(node_in)}
        st = [stage(*[pieces[key][j] for key in stage_in]) for j in range(H)]
        final = pieces["p_final"][0]
        nd = [node(*[final if key == "p_final" else pieces[key][j] for key in node_in]) for j in range(H + 1)]
        out = [ca.vertcat(*[_rowmajor(s[k]) for s in st]) for k in range(stage.n_out())]
        out += [ca.vertcat(*[_rowmajor(n[k]) for n in nd]) for k in range(node.n_out())]
        return ca.Function(name, [w], [ca.vertcat(*out)])

    def rowmajor_outputs(fn: ca.Function, tag: str) -> ca.Function:
        args = fn.sx_in()
        return compile_function(f"{name}_{tag}", args, [_rowmajor(o) for o in fn.call(args)], True)

    stage_c, node_c = rowmajor_outputs(stage, "stage"), rowmajor_outputs(node, "node")
    w = ca.MX.sym("w", inp.size)

    def block(key: str) -> ca.MX:
        return _columns(inp, w, key)

    st = stage_c.map(H)(*[block(key)[:, :H] if key == "X" else block(key) for key in stage_in])
    nd_args = [ca.repmat(block(key), 1, H + 1) if key == "p_final" else block(key) for key in node_in]
    nd = node_c.map(H + 1)(*nd_args)
    st = st if isinstance(st, (list, tuple)) else [st]
    nd = nd if isinstance(nd, (list, tuple)) else [nd]
    return ca.Function(name, [w], [ca.vertcat(*[ca.vec(o) for o in (*st, *nd)])])


def _riccati_function(H: int, nx: int, nu: int, jit: bool) -> tuple[BufferedFunction, _Packer, _Packer]:
    """The Riccati recursion (gains, block Hessians, linear terms) and the closed-loop maps: one function.

    Without ``jit``, one SX function with the ``H`` steps inlined; with ``jit``, the backward and the
    forward step are compiled to C and run over the horizon by ``mapaccum`` in an MX function.
    """
    nz, d = nx + nu, nx + H * nu + 1
    inp = _Packer()
    inp.add("A", H, nx, nx)
    inp.add("B", H, nx, nu)
    inp.add("c", H, nx)
    inp.add("hess", H + 1, nz, nz)
    inp.add("lin", H + 1, nz)
    inp.add("floor", 1)
    out = _Packer()
    out.add("K", H, nu, nx)
    out.add("T", H + 1, nx, d)
    out.add("Quu", H, nu, nu)
    out.add("qu", H, nu)

    def backward(P: ca.SX, p: ca.SX, A: ca.SX, B: ca.SX, c: ca.SX, Hj: ca.SX, hj: ca.SX, floor: ca.SX) -> tuple:
        AB = ca.horzcat(A, B)
        Q = Hj + ca.mtimes([AB.T, P, AB])
        q = hj + ca.mtimes(AB.T, ca.mtimes(P, c) + p)
        Quu, Qux = Q[nx:, nx:], Q[nx:, :nx]
        K = -ca.solve(Quu + floor * ca.SX.eye(nu), Qux)
        Pn = Q[:nx, :nx] + ca.mtimes(Qux.T, K)
        return 0.5 * (Pn + Pn.T), q[:nx] + ca.mtimes(K.T, q[nx:]), K, Quu, q[nx:]

    def forward(T: ca.SX, A: ca.SX, B: ca.SX, c: ca.SX, K: ca.SX, select: ca.SX) -> ca.SX:
        # select: (nu, d) placing u_j's columns; the constant column is the last one.
        last = ca.DM.zeros(1, d)
        last[0, d - 1] = 1.0
        return ca.mtimes(A + ca.mtimes(B, K), T) + ca.mtimes(B, select) + ca.mtimes(c, last)

    rm = _from_rowmajor

    if not jit:
        w = ca.SX.sym("w", inp.size)
        A, B, c = inp.symbols(w, "A"), inp.symbols(w, "B"), inp.symbols(w, "c")
        Hs, hs = inp.symbols(w, "hess"), inp.symbols(w, "lin")
        floor = w[inp.slots["floor"][0]]
        P, p = Hs[H][:nx, :nx], hs[H][:nx]
        K: list[ca.SX] = [ca.SX()] * H
        Quus: list[ca.SX] = [ca.SX()] * H
        qus: list[ca.SX] = [ca.SX()] * H
        for j in range(H - 1, -1, -1):
            P, p, K[j], Quus[j], qus[j] = backward(P, p, A[j], B[j], c[j], Hs[j], hs[j], floor)
        T = [ca.horzcat(ca.SX.eye(nx), ca.SX.zeros(nx, d - nx))]
        for j in range(H):
            select = ca.SX.zeros(nu, d)
            select[:, nx + j * nu : nx + (j + 1) * nu] = ca.SX.eye(nu)
            T.append(forward(T[j], A[j], B[j], c[j], K[j], select))
        res = ca.vertcat(*[_rowmajor(m) for m in (*K, *T, *Quus, *qus)])
        return BufferedFunction(ca.Function("riccati", [w], [res])), inp, out

    # Step functions over row-major columns, compiled; the recursions as mapaccum over the horizon.
    state_b = ca.SX.sym("state", nx * nx + nx)
    col_b = ca.SX.sym("col", nx * nx + nx * nu + nx + nz * nz + nz + 1)
    sizes = (nx * nx, nx * nu, nx, nz * nz, nz, 1)
    parts = ca.vertsplit(col_b, list(np.cumsum((0, *sizes))))
    Pn, pn, Kj, Quu, qu = backward(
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
        [ca.vertcat(_rowmajor(Pn), pn), ca.vertcat(_rowmajor(Kj), _rowmajor(Quu), qu)],
        True,
    )
    state_f = ca.SX.sym("T", nx * d)
    col_f = ca.SX.sym("col", nx * nx + nx * nu + nx + nu * nx + nu * d)
    sizes_f = (nx * nx, nx * nu, nx, nu * nx, nu * d)
    pf = ca.vertsplit(col_f, list(np.cumsum((0, *sizes_f))))
    Tn = forward(rm(state_f, nx, d), rm(pf[0], nx, nx), rm(pf[1], nx, nu), pf[2], rm(pf[3], nu, nx), rm(pf[4], nu, d))
    step_f = compile_function("riccati_forward", [state_f, col_f], [_rowmajor(Tn)], True)

    w = ca.MX.sym("w", inp.size)

    def block(key: str) -> ca.MX:
        return _columns(inp, w, key)

    A, B, c, Hs, hs = block("A"), block("B"), block("c"), block("hess"), block("lin")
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
    Ts, _ = None, None
    Ts = step_f.mapaccum(H)(ca.DM(T0), ca.vertcat(A, B, c, Kcols, ca.DM(selectors)))
    res = ca.vertcat(
        ca.vec(Kcols),
        ca.DM(T0),
        ca.vec(Ts),
        ca.vec(per_step[nu * nx : nu * nx + nu * nu, :]),
        ca.vec(per_step[nu * nx + nu * nu :, :]),
    )
    return BufferedFunction(ca.Function("riccati", [w], [res])), inp, out
