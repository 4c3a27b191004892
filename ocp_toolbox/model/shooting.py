"""The multiple-shooting NLP of one horizon layout, hard and softened, as CasADi expressions.

Over a horizon of ``H`` samples the decisions are the blocks ``[u_j, x_{j+1}, s_j]`` (``x_0`` is
data; ``s_j`` the slacks of the declared soft rows, present only where the problem declares
some); the OCP's discrete step links them as equality constraints, the reset map is applied
where a phase ends inside the horizon, the terminal cost is charged at every phase end and at
the horizon's end and the control box is a variable bound. The constraint rows go where the
horizon rule of :class:`ocp_toolbox.HorizonLayout` imposes them (walked with
:meth:`~ocp_toolbox.HorizonLayout.walk`, linking each step to its decision variable): the path
rows of the states alone on ``x_{j+1}``, the mixed path rows on ``(x_j, u_j)``, the terminal
rows on the state reached by step ``j`` (before the reset) where a terminal cost is charged.
The constraint block of step ``j`` has the same rows at every step: the dynamics defect, the
hard path rows, the hard terminal rows (a constant zero with free bounds where none is
imposed), then one row per finite side of each declared soft row (``h + s >= lb``,
``h - s <= ub``, priced ``l1 s + l2 s**2`` in the objective). A problem without mixed, terminal
or soft rows has blocks ``[u_j, x_{j+1}]`` and ``[defect; path rows on x_{j+1}]``.

Its parameter is ``P = [x0; p(stage rows); p(end_row); p(final state's row)]``, so the start
state and the parameter table enter only as numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from .layout import HorizonLayout
from .problem import OCP

__all__ = [
    "Layout",
    "RowPlan",
    "SoftLayout",
    "layout_expressions",
    "is_linear_quadratic",
    "row_plan",
    "soft_nlp",
    "build_layout",
    "terminal_places",
]


@dataclass(frozen=True)
class RowPlan:
    """How a problem's constraint rows sit in the blocks of its NLP.

    Attributes
    ----------
    hard_path, soft_path : ndarray of int
        Indices of the hard and of the declared soft path-constraint rows.
    hard_terminal, soft_terminal : ndarray of int
        Indices of the hard and of the declared soft terminal-constraint rows.
    sides : tuple of (str, int, int, str)
        The rows of the declared soft rows in each block, in order: ``(kind, row, slack, side)``
        with ``kind`` ``"path"`` or ``"terminal"``, the row's index, the index of its slack in
        the block's ``s_j``, and ``side`` ``"lo"`` (``h + s >= lb``) or ``"hi"`` (``h - s <= ub``),
        one per finite side.
    extended : bool
        Whether the problem has rows beyond hard path rows of the states alone (mixed,
        terminal or soft rows); without them the NLP is the one of path rows on ``x_1..x_H``.
    """

    hard_path: np.ndarray
    soft_path: np.ndarray
    hard_terminal: np.ndarray
    soft_terminal: np.ndarray
    sides: tuple[tuple[str, int, int, str], ...]
    extended: bool

    @property
    def n_slacks(self) -> int:
        """Slacks of the declared soft rows per block (one per soft path row, one per soft terminal row)."""
        return int(self.soft_path.size + self.soft_terminal.size)

    @property
    def n_fallback(self) -> int:
        """Slacks of the softened (fallback) NLP per block: one per hard path row and per hard terminal row."""
        return int(self.hard_path.size + self.hard_terminal.size)


def row_plan(ocp: OCP) -> RowPlan:
    """The :class:`RowPlan` of ``ocp``'s path and terminal rows."""
    path, term = ocp.path_rows, ocp.terminal_rows
    soft_path, soft_terminal = np.flatnonzero(path.soft), np.flatnonzero(term.soft)
    sides: list[tuple[str, int, int, str]] = []
    for kind, rows, soft, first in (("path", path, soft_path, 0), ("terminal", term, soft_terminal, soft_path.size)):
        for k, i in enumerate(soft):
            if np.isfinite(rows.lb[i]):
                sides.append((kind, int(i), int(first + k), "lo"))
            if np.isfinite(rows.ub[i]):
                sides.append((kind, int(i), int(first + k), "hi"))
    return RowPlan(
        hard_path=np.flatnonzero(~path.soft),
        soft_path=soft_path,
        hard_terminal=np.flatnonzero(~term.soft),
        soft_terminal=soft_terminal,
        sides=tuple(sides),
        extended=bool(path.mixed.any() or term.n or path.any_soft),
    )


def terminal_places(layout: HorizonLayout) -> np.ndarray:
    """Per step ``j``: whether the terminal rows are imposed on the state it reaches (bool, shape ``(H,)``).

    A phase end (``terminal_row[j] >= 0``, before the reset) or the horizon's last step where
    ``final_row >= 0``: wherever the terminal cost is charged.
    """
    at = np.asarray(layout.terminal_row >= 0)
    if layout.horizon and layout.final_row >= 0:
        at = at.copy()
        at[-1] = True
    return at


@dataclass
class SoftLayout:
    """The softened NLP of a layout: a slack ``s >= 0`` per hard row and place, under an L1 penalty."""

    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    solver: Any = None  # its compiled nlpsol, made on demand by the solver


@dataclass
class Layout:
    """One NLP (hard, and softened where there are hard rows) for one arrangement of phase ends."""

    key: tuple[int, ...]
    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    plan: ca.Function  # (U, P) -> (X, cost, path rows per step, terminal rows per step); P starts with x0
    rows: RowPlan
    imposed: np.ndarray  # (H,) bool: terminal rows imposed on the state reached by step j
    values: ca.Function | None = None  # (U, X, P) -> (path rows, terminal rows) at the decisions; extended only
    soft: SoftLayout | None = None
    solvers: dict[str, Any] = field(default_factory=dict)  # "cold" / "warm": the solver's compiled nlpsol instances


def _pick(v: ca.SX, idx: np.ndarray) -> ca.SX:
    """Rows ``idx`` of a column (``0 x 1`` for none)."""
    return v[[int(i) for i in idx]] if idx.size else ca.SX(0, 1)


class _HorizonSymbols:
    """The symbols of one layout's NLP and the pieces of the OCP its two walks evaluate on them.

    The multiple-shooting walk (the NLP) and the single-shooting walk (the plan function) share
    these callables, so both read the parameter columns by the same rule.

    Parameters
    ----------
    ocp : OCP
        The problem.
    horizon : int
        Samples ``H`` of the horizon.
    start_sample : int
        The phase sample the horizon starts at (it fixes the layout).
    """

    def __init__(self, ocp: OCP, horizon: int, start_sample: int) -> None:
        H = horizon
        nx, nu, npar = ocp.nx, ocp.nu, ocp.np
        self.ocp, self.H = ocp, H
        self.layout = ocp.horizon_layout(start_sample, H)
        self.rows = row_plan(ocp)
        self.prows, self.trows = ocp.path_rows, ocp.terminal_rows
        self.imposed = terminal_places(self.layout)
        # The symbols are made in the order of the NLP's parameter and decision vectors.
        self.x0 = ca.SX.sym("x0", nx)
        self.Pst = ca.SX.sym("p_stage", npar, H)
        self.pN = ca.SX.sym("p_end", npar)
        self.pfin = ca.SX.sym("p_final", npar)
        self.P = ca.vertcat(self.x0, ca.vec(self.Pst), self.pN, self.pfin)
        self.U = ca.SX.sym("u", nu, H)
        self.X = ca.SX.sym("x", nx, H)  # x_1..x_H
        self.S = ca.SX.sym("s_soft", self.rows.n_slacks, H)  # slacks of the declared soft rows
        blocks = (self.U, self.X, self.S) if self.rows.n_slacks else (self.U, self.X)
        self.w = ca.vec(ca.vertcat(*blocks))  # blocks [u_j; x_{j+1}; s_j]
        self.no_u = ca.DM.zeros(nu)  # the rows of the states alone do not read u

    def state_parameter(self, j: int) -> ca.SX:
        """Parameters of the state x_j (j = 1..H)."""
        return self.Pst[:, j] if j < self.H else self.pfin

    def recording(self, reached: dict[int, ca.SX]) -> Callable[[int, ca.SX, ca.SX], ca.SX]:
        """The walk's step, keeping the state each step reaches (before any reset) in ``reached``."""

        def stepped(j: int, x: ca.SX, u: ca.SX) -> ca.SX:
            reached[j] = self.ocp.step(x, u, self.Pst[:, j])
            return reached[j]

        return stepped

    def reset(self, j: int, y: ca.SX) -> ca.SX:
        """The reset map at a phase end, on the end's parameters."""
        return self.ocp.reset(y, self.pN)

    def stage(self, j: int, x: ca.SX, u: ca.SX, row: int) -> ca.SX:
        """The stage cost of step j, on its parameter column."""
        return self.ocp.stage_cost(x, u, self.Pst[:, j])

    def terminal(self, j: int, x: ca.SX, row: int) -> ca.SX:
        """The terminal cost at a phase end (``p_end``) or at the horizon's end (``p_final``)."""
        return self.ocp.terminal_cost(x, self.pN if j < self.H else self.pfin)

    def path_values(self, j: int, x: Any, u: ca.SX, x_next: ca.SX) -> ca.SX:
        """The path rows at step j: those of the states alone on x_{j+1}, the mixed ones on (x_j, u_j)."""
        mixed = self.prows.mixed
        h = self.ocp.path_constraints(x_next, self.no_u, self.state_parameter(j + 1))
        if mixed.any():
            pair = self.ocp.path_constraints(x, u, self.Pst[:, j])
            h = ca.vertcat(*[pair[i] if mixed[i] else h[i] for i in range(self.prows.n)])
        return h

    def terminal_values(self, j: int, y: ca.SX, x_next: ca.SX) -> ca.SX:
        """The terminal rows on the state reached by step j (before the reset), zeros where none is imposed."""
        nT = self.trows.n
        if not nT:
            return ca.SX(0, 1)
        if self.layout.terminal_row[j] >= 0:
            return self.ocp.terminal_constraints(y, self.pN)
        if self.imposed[j]:  # the horizon's end, not a phase end
            return self.ocp.terminal_constraints(x_next, self.pfin)
        return ca.SX.zeros(nT)


def _hard_section(hz: _HorizonSymbols, j: int, h: ca.SX, t: ca.SX) -> tuple[ca.SX, np.ndarray, np.ndarray]:
    """The hard path rows and hard terminal rows of block j, with their bounds (free where not imposed)."""
    rp, prows, trows = hz.rows, hz.prows, hz.trows
    if not rp.extended:
        return h, prows.lb, prows.ub
    hp, ht = rp.hard_path, rp.hard_terminal
    free = np.full(ht.size, np.inf)
    t_lb, t_ub = (trows.lb[ht], trows.ub[ht]) if hz.imposed[j] else (-free, free)
    rows = ca.vertcat(_pick(h, hp), _pick(t, ht))
    return rows, np.concatenate([prows.lb[hp], t_lb]), np.concatenate([prows.ub[hp], t_ub])


def _soft_section(hz: _HorizonSymbols, j: int, h: ca.SX, t: ca.SX) -> tuple[ca.SX, np.ndarray, np.ndarray]:
    """One row per finite side of each declared soft row of block j, relaxed by its slack."""
    rows, lb, ub = [], [], []
    for kind, i, k, side in hz.rows.sides:
        bounds = hz.prows if kind == "path" else hz.trows
        if kind == "terminal" and not hz.imposed[j]:
            rows.append(ca.SX.zeros(1))
            lb.append(-np.inf)
            ub.append(np.inf)
            continue
        v = h[i] if kind == "path" else t[i]
        rows.append(v + hz.S[k, j] if side == "lo" else v - hz.S[k, j])
        lb.append(bounds.lb[i] if side == "lo" else -np.inf)
        ub.append(np.inf if side == "lo" else bounds.ub[i])
    return ca.vertcat(*rows) if rows else ca.SX(0, 1), np.array(lb), np.array(ub)


@dataclass
class _ShootingRows:
    """The constraint rows of the multiple-shooting NLP, block by block in the walk's order.

    ``dyn``, ``path``, ``term`` and ``declared`` keep each block's pieces apart (the softened NLP
    and the row values are built from them); ``g``, ``lbg`` and ``ubg`` are the blocks as stacked.
    """

    dyn: list[ca.SX] = field(default_factory=list)
    path: list[ca.SX] = field(default_factory=list)
    term: list[ca.SX] = field(default_factory=list)
    declared: list[tuple[ca.SX, np.ndarray, np.ndarray]] = field(default_factory=list)
    g: list[ca.SX] = field(default_factory=list)
    lbg: list[np.ndarray] = field(default_factory=list)
    ubg: list[np.ndarray] = field(default_factory=list)


def _multiple_shooting(hz: _HorizonSymbols) -> tuple[ca.SX, _ShootingRows]:
    """Walk the layout on the decisions: the objective before the slack prices, and every block's rows.

    Block j is ``[defect; hard path and terminal rows; declared soft rows]`` (the defect and the
    path rows on ``x_{j+1}`` alone when the problem has no rows beyond those).
    """
    nx, X, U = hz.ocp.nx, hz.X, hz.U
    out = _ShootingRows()
    reached: dict[int, ca.SX] = {}

    def link(j: int, y: ca.SX) -> ca.SX:
        # Multiple shooting: the walk goes on from the decision variable; the defect is a constraint, written
        # x_{j+1} - F(x_j, u_j) (the gap-closing form a structure-exploiting solver detects the stages by).
        d = X[:, j] - y
        h = hz.path_values(j, hz.x0 if j == 0 else X[:, j - 1], U[:, j], X[:, j])
        t = hz.terminal_values(j, reached[j], X[:, j])
        rows, lb, ub = _hard_section(hz, j, h, t)
        soft_rows, soft_lb, soft_ub = _soft_section(hz, j, h, t)
        out.dyn.append(d)
        out.path.append(h)
        out.term.append(t)
        out.declared.append((soft_rows, soft_lb, soft_ub))
        out.g.append(ca.vertcat(d, rows, soft_rows) if hz.rows.sides else ca.vertcat(d, rows))
        out.lbg.append(np.concatenate([np.zeros(nx), lb, soft_lb]))
        out.ubg.append(np.concatenate([np.zeros(nx), ub, soft_ub]))
        return X[:, j]

    _, f = hz.layout.walk(
        hz.x0, lambda j, x: U[:, j], hz.recording(reached), hz.reset, hz.stage, hz.terminal, link=link, zero=ca.SX(0)
    )
    return f, out


def _priced_slacks(hz: _HorizonSymbols, f: ca.SX) -> ca.SX:
    """``f`` plus the declared prices ``l1 s + l2 s**2``, per place where a soft row is imposed."""
    rp, prows, trows = hz.rows, hz.prows, hz.trows
    if not rp.n_slacks:
        return f
    ns_path = rp.soft_path.size
    for k, i in enumerate(rp.soft_path):
        s = hz.S[k, :]
        f = f + float(prows.l1[i]) * ca.sum2(s) + float(prows.l2[i]) * ca.sumsqr(s)
    for k, i in enumerate(rp.soft_terminal):
        s = hz.S[ns_path + k, [int(j) for j in np.flatnonzero(hz.imposed)]]
        f = f + float(trows.l1[i]) * ca.sum2(s) + float(trows.l2[i]) * ca.sumsqr(s)
    return f


def _decision_bounds(hz: _HorizonSymbols) -> tuple[np.ndarray, np.ndarray]:
    """``lbx, ubx`` of the blocks ``[u_j; x_{j+1}; s_j]``: the control box, free states, slacks ``>= 0``."""
    ocp, H, nx, nu, ns = hz.ocp, hz.H, hz.ocp.nx, hz.ocp.nu, hz.rows.n_slacks
    lbx_b = np.concatenate([ocp.u_lb, np.full(nx, -np.inf), np.zeros(ns)])
    ubx_b = np.concatenate([ocp.u_ub, np.full(nx, np.inf), np.full(ns, np.inf)])
    lbx, ubx = np.tile(lbx_b, H), np.tile(ubx_b, H).reshape(H, -1)
    ubx[~hz.imposed, nu + nx + hz.rows.soft_path.size :] = 0.0  # no soft terminal row there: its slack is fixed at 0
    return lbx, ubx.reshape(-1)


def _plan_function(hz: _HorizonSymbols) -> ca.Function:
    """``(U, P) -> (X, cost, path rows, terminal rows)``: the plan's own simulation and cost.

    Exactly as :meth:`OCP.plan_cost` computes them (the same walk, single shooting), with the
    rows where the rule imposes them (the prices of the soft ones are added from these numbers).
    """
    H = hz.H
    Us = ca.SX.sym("U", hz.ocp.nu, H)
    reached: dict[int, ca.SX] = {}
    xs, cost = hz.layout.walk(
        hz.x0, lambda j, x: Us[:, j], hz.recording(reached), hz.reset, hz.stage, hz.terminal, zero=ca.SX(0)
    )
    hs = [hz.path_values(j, xs[j], Us[:, j], xs[j + 1]) for j in range(H)]
    ts = [hz.terminal_values(j, reached[j], xs[j + 1]) for j in range(H)]
    return ca.Function("plan", [Us, hz.P], [ca.horzcat(*xs), cost, ca.horzcat(*hs), ca.horzcat(*ts)])


def layout_expressions(ocp: OCP, horizon: int, start_sample: int) -> dict[str, Any]:
    """Symbolic multiple-shooting NLP (hard constraints, declared soft rows priced) for the layout of ``start_sample``.

    Stage costs, steps and mixed path rows take their step's parameter column, the terminal
    costs, terminal rows and the reset at phase ends ``p_end``, the path rows of the states
    alone on ``x_{j+1}`` the column of that state (``p_final`` for ``x_H``), and the terminal
    cost and rows on the final state ``p_final``.
    """
    hz = _HorizonSymbols(ocp, horizon, start_sample)
    f, rows = _multiple_shooting(hz)
    f = _priced_slacks(hz, f)
    g = ca.vertcat(*rows.g)
    lbx, ubx = _decision_bounds(hz)
    lbg = np.concatenate(rows.lbg) if horizon else np.zeros(0)
    ubg = np.concatenate(rows.ubg) if horizon else np.zeros(0)
    plan = _plan_function(hz)
    values = None
    if hz.rows.extended:
        values = ca.Function("rows", [hz.U, hz.X, hz.P], [ca.horzcat(*rows.path), ca.horzcat(*rows.term)])
    return {
        "layout": hz.layout,
        "key": hz.layout.key,
        "nlp": {"x": hz.w, "p": hz.P, "f": f, "g": g},
        "X": hz.X,
        "U": hz.U,
        "S": hz.S,
        "P": hz.P,
        "x0": hz.x0,
        "path": rows.path,
        "term": rows.term,
        "declared": rows.declared,
        "dyn": rows.dyn,
        "f": f,
        "rows": hz.rows,
        "imposed": hz.imposed,
        "bounds": (lbx, ubx, lbg, ubg),
        "plan": plan,
        "values": values,
    }


def is_linear_quadratic(nlp: dict[str, ca.SX]) -> bool:
    """Whether the Lagrangian's Hessian and the constraint Jacobian are constant in the decisions."""
    w, g, f = nlp["x"], nlp["g"], nlp["f"]
    lam = ca.SX.sym("lam", g.size1())
    hess = ca.hessian(f + ca.dot(lam, g), w)[0]
    jac = ca.jacobian(g, w)
    return not ca.depends_on(hess, ca.vertcat(w, lam)) and not ca.depends_on(jac, w)


def soft_nlp(ocp: OCP, horizon: int, expr: dict[str, Any], soft_penalty: float) -> SoftLayout | None:
    """The NLP with each finite side of each hard row relaxed by a non-negative slack under an L1 penalty.

    One slack per hard path row per step and per hard terminal row per step (fixed at 0 where
    no terminal row is imposed), appended to each block; the declared soft rows stay as in the
    hard NLP. ``None`` when no hard row has a finite bound (nothing to soften).
    """
    H = horizon
    rp: RowPlan = expr["rows"]
    prows, trows = ocp.path_rows, ocp.terminal_rows
    hp, ht = rp.hard_path, rp.hard_terminal
    lo_p = np.flatnonzero(np.isfinite(prows.lb[hp]))
    hi_p = np.flatnonzero(np.isfinite(prows.ub[hp]))
    lo_t = np.flatnonzero(np.isfinite(trows.lb[ht]))
    hi_t = np.flatnonzero(np.isfinite(trows.ub[ht]))
    if lo_p.size + hi_p.size + lo_t.size + hi_t.size == 0:
        return None
    nx, nf = ocp.nx, rp.n_fallback
    F = ca.SX.sym("s", nf, H)
    U, X, S = expr["U"], expr["X"], expr["S"]
    w = ca.vec(ca.vertcat(U, X, S, F)) if rp.n_slacks else ca.vec(ca.vertcat(U, X, F))
    blocks, lbg, ubg = [], [], []
    for j in range(H):
        h, t = expr["path"][j], expr["term"][j]
        on = bool(expr["imposed"][j])
        rows = [expr["dyn"][j]]
        rows += [h[int(hp[k])] + F[int(k), j] for k in lo_p]
        rows += [h[int(hp[k])] - F[int(k), j] for k in hi_p]
        rows += [t[int(ht[k])] + F[hp.size + int(k), j] for k in lo_t]
        rows += [t[int(ht[k])] - F[hp.size + int(k), j] for k in hi_t]
        soft_rows, soft_lb, soft_ub = expr["declared"][j]
        if soft_rows.size1():
            rows.append(soft_rows)
        blocks.append(ca.vertcat(*rows))
        t_lo = trows.lb[ht[lo_t]] if on else np.full(lo_t.size, -np.inf)
        t_hi = trows.ub[ht[hi_t]] if on else np.full(hi_t.size, np.inf)
        lbg.append(
            np.concatenate(
                [np.zeros(nx), prows.lb[hp[lo_p]], np.full(hi_p.size, -np.inf), t_lo, np.full(hi_t.size, -np.inf)]
                + ([soft_lb] if soft_rows.size1() else [])
            )
        )
        ubg.append(
            np.concatenate(
                [np.zeros(nx), np.full(lo_p.size, np.inf), prows.ub[hp[hi_p]], np.full(lo_t.size, np.inf), t_hi]
                + ([soft_ub] if soft_rows.size1() else [])
            )
        )
    f = expr["f"] + soft_penalty * ca.sum1(ca.vec(F))
    lbx_h, ubx_h = (b.reshape(H, -1) for b in expr["bounds"][:2])
    f_ub = np.tile(np.full(nf, np.inf), (H, 1))
    f_ub[~expr["imposed"], hp.size :] = 0.0  # no terminal row there: its slack is fixed at 0
    lbx = np.concatenate([lbx_h, np.zeros((H, nf))], axis=1).reshape(-1)
    ubx = np.concatenate([ubx_h, f_ub], axis=1).reshape(-1)
    nlp = {"x": w, "p": expr["P"], "f": f, "g": ca.vertcat(*blocks)}
    return SoftLayout(nlp, lbx, ubx, np.concatenate(lbg), np.concatenate(ubg))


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
        rows=expr["rows"],
        imposed=expr["imposed"],
        values=expr["values"],
        soft=soft_nlp(ocp, horizon, expr, soft_penalty),
    )
