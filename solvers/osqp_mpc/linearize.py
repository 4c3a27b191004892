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

from dataclasses import dataclass, fields
from typing import Literal

import casadi as ca
import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction
from ocp_toolbox.model.problem import OCP

from .codegen import Packer, horizon_function
from .riccati import costate_function, riccati_function

__all__ = [
    "HorizonModel",
    "StageValues",
    "NodeValues",
    "RowMultipliers",
    "shift_rows",
    "positive_definite",
    "HessianKind",
    "resolve_hessian",
]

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


def shift_rows(a: np.ndarray, s: int) -> np.ndarray:
    """Per-sample rows ``a`` moved ``s`` samples forward, the last row repeated into the tail (as a plan shifts)."""
    return np.concatenate([a[s:], np.repeat(a[-1:], s, axis=0)]) if a.shape[0] else a


@dataclass
class RowMultipliers:
    """Multipliers of a horizon's rows, by where the rows sit (the QP's duals, ``L = f + mu^T h``).

    ``mu > 0`` where a row presses on its upper bound, ``< 0`` on its lower one. The step arrays
    have a leading axis of ``H``, the node arrays of ``H + 1`` (so a shift moves them all alike).
    """

    mixed: np.ndarray  # (H, n_mixed) the mixed path rows on (x_j, u_j)
    term: np.ndarray  # (H, n_term) the terminal rows on y_j, where a phase end charges them (zeros elsewhere)
    state: np.ndarray  # (H + 1, n_state) the path rows of the states alone on x_j (node 0 unused)
    final: np.ndarray  # (H + 1, n_term) the terminal rows on x_j (node H only, where the horizon's end charges them)

    BLOCKS = ("mixed", "term", "state", "final")

    def shifted(self, s: int) -> RowMultipliers:
        """Moved ``s`` samples forward (the last entries repeated), as the plan is."""
        if s == 0:
            return self
        return RowMultipliers(*(shift_rows(a, s) for a in self.values()))

    def toward(self, other: RowMultipliers, alpha: float) -> RowMultipliers:
        """``self + alpha (other - self)``: the multipliers after a step of length ``alpha``."""
        if alpha == 1.0:
            return other
        return RowMultipliers(*(a + alpha * (b - a) for a, b in zip(self.values(), other.values())))

    def values(self) -> tuple[np.ndarray, ...]:
        """The four arrays, in :attr:`BLOCKS` order."""
        return self.mixed, self.term, self.state, self.final


#: The fields of :class:`StageValues` and :class:`NodeValues`: the linearisation's outputs of the same names
#: (the nodes' with ``n_`` in front).
_STAGE_FIELDS = tuple(f.name for f in fields(StageValues))
_NODE_FIELDS = tuple(f.name for f in fields(NodeValues))


def positive_definite(H: np.ndarray, floor: float) -> np.ndarray:
    """Each symmetric block of ``H`` (``(..., n, n)``) with its eigenvalues raised to at least ``floor``."""
    w, V = np.linalg.eigh(0.5 * (H + np.swapaxes(H, -1, -2)))
    if (w >= floor).all():
        return H
    np.maximum(w, floor, out=w)
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


def resolve_hessian(solver_hessian: str, ocp: OCP) -> HessianKind:
    """The Hessian model ``"auto"`` means for ``ocp``.

    Gauss-Newton where both costs are least squares and every constraint row is affine in the states
    and controls; else the exact Hessian of the Lagrangian. A curved row (an obstacle's clearance)
    that binds carries a multiplier, and the costates it feeds weigh the dynamics' curvature, which
    Gauss-Newton leaves out: there it converges slowly or stalls (``benchmarks/check_curved_rows.py``).
    """
    if solver_hessian != "auto":
        return solver_hessian  # type: ignore[return-value]
    running, terminal = ocp.least_squares_costs()
    least_squares = running.is_least_squares and terminal.is_least_squares
    return "gauss-newton" if least_squares and not _curved_rows(ocp) else "exact"


def _curved_rows(ocp: OCP) -> bool:
    """Whether a path or terminal constraint row is not affine in the states and controls."""
    z = ca.vertcat(ocp.x, ocp.u)
    return any(rows.expr.size1() > 0 and not ca.is_linear(rows.expr, z) for rows in (ocp.path_rows, ocp.terminal_rows))


def _cost_hessian(expr: ca.SX, z: ca.SX, residuals: ca.SX, rest: ca.SX, kind: HessianKind) -> ca.SX:
    """The Hessian model of the cost ``expr`` in ``z``: exact, or Gauss-Newton on ``residuals`` plus ``rest``'s."""
    if kind == "exact":
        return ca.hessian(expr, z)[0]
    J = ca.jacobian(residuals, z)
    return 2.0 * ca.mtimes(J.T, J) + ca.hessian(rest, z)[0]


def _step_functions(
    ocp: OCP, hessian: HessianKind, state_rows: np.ndarray, mixed_rows: np.ndarray, terminal_rows: np.ndarray
) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    """One step and one node of the horizon as SX functions, with and without derivatives.

    Returns ``stage(x, u, p, pt, nu_y, lam_r)``, ``stage_values(x, u, p, pt)``, ``node(x, p, pt)`` and
    ``node_values(x, p, pt)``, whose outputs are, in order, the blocks of :class:`StageValues` and
    :class:`NodeValues` (``pt`` the parameters of the terminal cost and rows, ``nu_y`` and ``lam_r``
    the costates the exact Hessian takes).
    """
    nx, nu, npar = ocp.nx, ocp.nu, ocp.np
    x, u, p = ocp.x, ocp.u, ocp.p
    pt = ca.SX.sym("pt", npar)
    z = ca.vertcat(x, u)
    y = ca.SX.sym("y", nx)
    running, terminal = ocp.least_squares_costs()
    exact = hessian == "exact"

    def pick(expr: ca.SX, idx: np.ndarray) -> ca.SX:
        return expr[[int(i) for i in idx]] if len(idx) else ca.SX(0, 1)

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
    return stage, stage_plain, node, node_plain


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
        nx, nu, H = ocp.nx, ocp.nu, int(horizon)
        self.H, self.nx, self.nu = H, nx, nu
        stage, stage_plain, node, node_plain = _step_functions(ocp, hessian, state_rows, mixed_rows, terminal_rows)
        self.n_state, self.n_mixed, self.n_term = node.size1_out(0), stage.size1_out(5), node.size1_out(5)
        self.inputs, self.outputs, self.value_outputs = self._layouts(ocp.np)
        inp = self.inputs
        stage_in = ("X", "U", "p_stage", "p_term", "nu_y", "lam_r")
        node_in = ("X", "p_state", "p_final")
        self._linearize = BufferedFunction(
            horizon_function("horizon_linearize", inp, H, stage, stage_in, node, node_in, jit)
        )
        self._values = BufferedFunction(
            horizon_function("horizon_values", inp, H, stage_plain, stage_in[:4], node_plain, node_in, jit)
        )
        self._stabilise = riccati_function(H, nx, nu, jit)
        self._costates = costate_function(H, nx, jit) if hessian == "exact" else None

    def _layouts(self, npar: int) -> tuple[Packer, Packer, Packer]:
        """The flat layouts of the horizon functions: the input, the linearisation's and the values' outputs."""
        H, nx, nz = self.H, self.nx, self.nx + self.nu
        nm, nt, ns = self.n_mixed, self.n_term, self.n_state
        inp = Packer()
        inp.add("X", H + 1, nx)
        inp.add("U", H, self.nu)
        inp.add("p_stage", H, npar)
        inp.add("p_term", H, npar)
        inp.add("p_state", H + 1, npar)
        inp.add("p_final", 1, npar)
        inp.add("nu_y", H, nx)
        inp.add("lam_r", H, nx)
        # In the order of the step's and the node's outputs (see _step_functions), the steps' before the nodes';
        # a node evaluates the terminal cost and rows as a step does where a phase ends.
        terminal = {
            "term": (),
            "term_grad": (nx,),
            "term_hess": (nx, nx),
            "term_rows": (nt,),
            "term_rows_jac": (nt, nx),
        }
        step = {
            "y": (nx,),
            "jac": (nx, nz),
            "cost": (),
            "cost_grad": (nz,),
            "cost_hess": (nz, nz),
            "mixed": (nm,),
            "mixed_jac": (nm, nz),
            "reset": (nx,),
            "reset_jac": (nx, nx),
            **terminal,
        }
        node = {"n_state": (ns,), "n_state_jac": (ns, nx), **{f"n_{name}": shape for name, shape in terminal.items()}}
        shapes = {name: (H, *shape) for name, shape in step.items()}
        shapes.update({name: (H + 1, *shape) for name, shape in node.items()})
        out = Packer()
        for name, shape in shapes.items():
            out.add(name, *shape)
        vals = Packer()
        for name in ("y", "cost", "mixed", "reset", "term", "term_rows", "n_state", "n_term", "n_term_rows"):
            vals.add(name, *shapes[name])
        return inp, out, vals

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
        view = self.outputs.view
        stage = StageValues(**{name: view(res, name) for name in _STAGE_FIELDS})
        node = NodeValues(**{name: view(res, f"n_{name}") for name in _NODE_FIELDS})
        return stage, node

    def zero_multipliers(self) -> RowMultipliers:
        """Row multipliers of this horizon, all zero (a cold start)."""
        H, nt = self.H, self.n_term
        return RowMultipliers(
            np.zeros((H, self.n_mixed)), np.zeros((H, nt)), np.zeros((H + 1, self.n_state)), np.zeros((H + 1, nt))
        )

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
        res = self._stabilise(A=A, B=B, c=c, hess=hess, lin=lin, floor=floor)
        out = self._stabilise.outputs
        return out.view(res, "K"), out.view(res, "T"), out.view(res, "Quu"), out.view(res, "qu")

    def costates(
        self, A: np.ndarray, S: np.ndarray, g: np.ndarray, t: np.ndarray, mask: np.ndarray, lamH: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The adjoint recursion of the exact Hessian's costates: ``(nu_y, lam_r)``.

        See :func:`~solvers.osqp_mpc.riccati.costate_function` for its inputs.
        """
        if self._costates is None:
            raise RuntimeError("costates are compiled for the exact Hessian only")
        res = self._costates(A=A, S=S, g=g, t=t, mask=mask, lamH=lamH)
        out = self._costates.outputs
        return out.view(res, "nu_y"), out.view(res, "lam_r")
