"""The multiple-shooting NLP of one horizon layout, hard and softened, as CasADi expressions.

Over a horizon of ``H`` samples the decisions are the blocks ``[u_j, x_{j+1}]`` (``x_0`` is
data); the OCP's discrete step links them as equality constraints, the reset map is applied
where a phase ends inside the horizon, the terminal cost is charged at every phase end and
at the horizon's end, the control box is a variable bound and the path constraints
``h(x, p)`` are inequality rows on ``x_1..x_H``. The NLP follows the horizon rule of
:class:`ocp_toolbox.HorizonLayout` (walked with :meth:`~ocp_toolbox.HorizonLayout.walk`,
linking each step to its decision variable). Its parameter is
``P = [x0; p(stage rows); p(end_row); p(final state's row)]``, so the start state and the
parameter table enter only as numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.model.problem import OCP

__all__ = ["Layout", "SoftLayout", "layout_expressions", "is_linear_quadratic", "soft_nlp", "build_layout"]


@dataclass
class SoftLayout:
    """The softened NLP of a layout: a slack ``s >= 0`` per path constraint and sample, under an L1 penalty."""

    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    solver: ca.Function | None = None


@dataclass
class Layout:
    """One NLP (hard, and softened where there are path constraints) for one arrangement of phase ends."""

    key: tuple[int, ...]
    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    plan: ca.Function  # (U, P) -> (X, cost, h on x_1..x_H); P starts with x0
    soft: SoftLayout | None = None
    solvers: dict[str, ca.Function] = field(default_factory=dict)  # "cold" / "warm" nlpsol instances


def layout_expressions(ocp: OCP, horizon: int, start_sample: int) -> dict[str, Any]:
    """Symbolic multiple-shooting NLP (hard constraints) for the layout of ``start_sample``.

    Stage costs take their step's parameter column, the terminal costs at phase ends
    ``p_end``, the path constraints and terminal cost of the final state ``p_final``.
    """
    H = horizon
    nx, nu, npar = ocp.nx, ocp.nu, ocp.np
    layout = ocp.horizon_layout(start_sample, H)
    x0 = ca.SX.sym("x0", nx)
    Pst = ca.SX.sym("p_stage", npar, H)
    pN = ca.SX.sym("p_end", npar)
    pfin = ca.SX.sym("p_final", npar)
    P = ca.vertcat(x0, ca.vec(Pst), pN, pfin)
    U = ca.SX.sym("u", nu, H)
    X = ca.SX.sym("x", nx, H)  # x_1..x_H
    w = ca.vec(ca.vertcat(U, X))  # blocks [u_j; x_{j+1}]

    def state_parameter(j: int) -> ca.SX:
        """Parameters of the state x_j (j = 1..H)."""
        return Pst[:, j] if j < H else pfin

    no_u = ca.DM.zeros(nu)  # the rows of the states alone do not read u

    def step(j: int, x: ca.SX, u: ca.SX) -> ca.SX:
        return ocp.step(x, u, Pst[:, j])

    def reset(j: int, y: ca.SX) -> ca.SX:
        return ocp.reset(y, pN)

    def stage(j: int, x: ca.SX, u: ca.SX, row: int) -> ca.SX:
        return ocp.stage_cost(x, u, Pst[:, j])

    def terminal(j: int, x: ca.SX, row: int) -> ca.SX:
        return ocp.terminal_cost(x, pN if j < H else pfin)

    dyn, path, g_blocks = [], [], []

    def link(j: int, y: ca.SX) -> ca.SX:
        # Multiple shooting: the walk goes on from the decision variable; the defect is a constraint.
        d = y - X[:, j]
        h = ocp.path_constraints(X[:, j], no_u, state_parameter(j + 1))
        dyn.append(d)
        path.append(h)
        g_blocks.append(ca.vertcat(d, h))
        return X[:, j]

    _, f = layout.walk(x0, lambda j, x: U[:, j], step, reset, stage, terminal, link=link, zero=ca.SX(0))
    g = ca.vertcat(*g_blocks)
    lbx = np.tile(np.concatenate([ocp.u_lb, np.full(nx, -np.inf)]), H)
    ubx = np.tile(np.concatenate([ocp.u_ub, np.full(nx, np.inf)]), H)
    lbg = np.tile(np.concatenate([np.zeros(nx), ocp.h_lb]), H)
    ubg = np.tile(np.concatenate([np.zeros(nx), ocp.h_ub]), H)

    # The plan's own simulation and cost, exactly as OCP.plan_cost computes them (the same walk, single shooting).
    Us = ca.SX.sym("U", nu, H)
    xs, cost = layout.walk(x0, lambda j, x: Us[:, j], step, reset, stage, terminal, zero=ca.SX(0))
    hs = [ocp.path_constraints(xs[j + 1], no_u, state_parameter(j + 1)) for j in range(H)]
    plan = ca.Function("plan", [Us, P], [ca.horzcat(*xs), cost, ca.horzcat(*hs)])
    return {
        "layout": layout,
        "key": layout.key,
        "nlp": {"x": w, "p": P, "f": f, "g": g},
        "X": X,
        "U": U,
        "P": P,
        "x0": x0,
        "path": path,
        "dyn": dyn,
        "f": f,
        "bounds": (lbx, ubx, lbg, ubg),
        "plan": plan,
    }


def is_linear_quadratic(nlp: dict[str, ca.SX]) -> bool:
    """Whether the Lagrangian's Hessian and the constraint Jacobian are constant in the decisions."""
    w, g, f = nlp["x"], nlp["g"], nlp["f"]
    lam = ca.SX.sym("lam", g.size1())
    hess = ca.hessian(f + ca.dot(lam, g), w)[0]
    jac = ca.jacobian(g, w)
    return not ca.depends_on(hess, ca.vertcat(w, lam)) and not ca.depends_on(jac, w)


def soft_nlp(ocp: OCP, horizon: int, expr: dict[str, Any], soft_penalty: float) -> SoftLayout | None:
    """The NLP with each finite side of each path constraint relaxed by a non-negative slack (L1 penalty).

    ``None`` when there is no path constraint with a finite bound (nothing to soften).
    """
    H, nh = horizon, ocp.nh
    if nh == 0:
        return None
    lo = np.flatnonzero(np.isfinite(ocp.h_lb))
    hi = np.flatnonzero(np.isfinite(ocp.h_ub))
    if lo.size + hi.size == 0:
        return None
    nx = ocp.nx
    S = ca.SX.sym("s", nh, H)
    U, X = expr["U"], expr["X"]
    w = ca.vec(ca.vertcat(U, X, S))
    blocks = []
    for j in range(H):
        h = expr["path"][j]
        rows = [expr["dyn"][j]]
        rows += [h[int(i)] + S[int(i), j] for i in lo]
        rows += [h[int(i)] - S[int(i), j] for i in hi]
        blocks.append(ca.vertcat(*rows))
    f = expr["f"] + soft_penalty * ca.sum1(ca.vec(S))
    lbg_b = np.concatenate([np.zeros(nx), ocp.h_lb[lo], np.full(hi.size, -np.inf)])
    ubg_b = np.concatenate([np.zeros(nx), np.full(lo.size, np.inf), ocp.h_ub[hi]])
    lbx = np.tile(np.concatenate([ocp.u_lb, np.full(nx, -np.inf), np.zeros(nh)]), H)
    ubx = np.tile(np.concatenate([ocp.u_ub, np.full(nx, np.inf), np.full(nh, np.inf)]), H)
    nlp = {"x": w, "p": expr["P"], "f": f, "g": ca.vertcat(*blocks)}
    return SoftLayout(nlp, lbx, ubx, np.tile(lbg_b, H), np.tile(ubg_b, H))


def build_layout(
    ocp: OCP, horizon: int, start_sample: int, soft_penalty: float, expr: dict[str, Any] | None = None
) -> Layout:
    """The :class:`Layout` of ``start_sample`` (its nlpsol instances are made on demand by the solver)."""
    if expr is None:
        expr = layout_expressions(ocp, horizon, start_sample)
    lbx, ubx, lbg, ubg = expr["bounds"]
    return Layout(
        key=expr["key"],
        nlp=expr["nlp"],
        lbx=lbx,
        ubx=ubx,
        lbg=lbg,
        ubg=ubg,
        plan=expr["plan"],
        soft=soft_nlp(ocp, horizon, expr, soft_penalty),
    )
