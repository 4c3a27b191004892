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

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction
from ocp_toolbox.model.layout import HorizonLayout
from ocp_toolbox.model.problem import OCP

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
    solver: BufferedFunction | None = None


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
    solvers: dict[str, BufferedFunction] = field(default_factory=dict)  # "cold" / "warm" nlpsol instances


def _pick(v: ca.SX, idx: np.ndarray) -> ca.SX:
    """Rows ``idx`` of a column (``0 x 1`` for none)."""
    return v[[int(i) for i in idx]] if idx.size else ca.SX(0, 1)


def layout_expressions(ocp: OCP, horizon: int, start_sample: int) -> dict[str, Any]:
    """Symbolic multiple-shooting NLP (hard constraints, declared soft rows priced) for the layout of ``start_sample``.

    Stage costs, steps and mixed path rows take their step's parameter column, the terminal
    costs, terminal rows and the reset at phase ends ``p_end``, the path rows of the states
    alone on ``x_{j+1}`` the column of that state (``p_final`` for ``x_H``), and the terminal
    cost and rows on the final state ``p_final``.
    """
    H = horizon
    nx, nu, npar = ocp.nx, ocp.nu, ocp.np
    layout = ocp.horizon_layout(start_sample, H)
    rp = row_plan(ocp)
    prows, trows = ocp.path_rows, ocp.terminal_rows
    nh, nT = prows.n, trows.n
    mixed = prows.mixed
    imposed = terminal_places(layout)
    x0 = ca.SX.sym("x0", nx)
    Pst = ca.SX.sym("p_stage", npar, H)
    pN = ca.SX.sym("p_end", npar)
    pfin = ca.SX.sym("p_final", npar)
    P = ca.vertcat(x0, ca.vec(Pst), pN, pfin)
    U = ca.SX.sym("u", nu, H)
    X = ca.SX.sym("x", nx, H)  # x_1..x_H
    S = ca.SX.sym("s_soft", rp.n_slacks, H)  # slacks of the declared soft rows
    w = ca.vec(ca.vertcat(U, X, S)) if rp.n_slacks else ca.vec(ca.vertcat(U, X))  # blocks [u_j; x_{j+1}; s_j]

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

    def path_values(j: int, x: Any, u: ca.SX, x_next: ca.SX) -> ca.SX:
        """The path rows at step j: those of the states alone on x_{j+1}, the mixed ones on (x_j, u_j)."""
        h = ocp.path_constraints(x_next, no_u, state_parameter(j + 1))
        if mixed.any():
            pair = ocp.path_constraints(x, u, Pst[:, j])
            h = ca.vertcat(*[pair[i] if mixed[i] else h[i] for i in range(nh)])
        return h

    def terminal_values(j: int, y: ca.SX, x_next: ca.SX) -> ca.SX:
        """The terminal rows on the state reached by step j (before the reset), zeros where none is imposed."""
        if not nT:
            return ca.SX(0, 1)
        if layout.terminal_row[j] >= 0:
            return ocp.terminal_constraints(y, pN)
        if imposed[j]:  # the horizon's end, not a phase end
            return ocp.terminal_constraints(x_next, pfin)
        return ca.SX.zeros(nT)

    def recording(reached: dict[int, ca.SX]) -> Any:
        def stepped(j: int, x: ca.SX, u: ca.SX) -> ca.SX:
            reached[j] = step(j, x, u)
            return reached[j]

        return stepped

    def hard_section(j: int, h: ca.SX, t: ca.SX) -> tuple[ca.SX, np.ndarray, np.ndarray]:
        """The hard path rows and hard terminal rows of block j, with their bounds (free where not imposed)."""
        if not rp.extended:
            return h, prows.lb, prows.ub
        hp, ht = rp.hard_path, rp.hard_terminal
        free = np.full(ht.size, np.inf)
        t_lb, t_ub = (trows.lb[ht], trows.ub[ht]) if imposed[j] else (-free, free)
        rows = ca.vertcat(_pick(h, hp), _pick(t, ht))
        return rows, np.concatenate([prows.lb[hp], t_lb]), np.concatenate([prows.ub[hp], t_ub])

    def soft_section(j: int, h: ca.SX, t: ca.SX) -> tuple[ca.SX, np.ndarray, np.ndarray]:
        """One row per finite side of each declared soft row of block j, relaxed by its slack."""
        rows, lb, ub = [], [], []
        for kind, i, k, side in rp.sides:
            bounds = prows if kind == "path" else trows
            if kind == "terminal" and not imposed[j]:
                rows.append(ca.SX.zeros(1))
                lb.append(-np.inf)
                ub.append(np.inf)
                continue
            v = h[i] if kind == "path" else t[i]
            rows.append(v + S[k, j] if side == "lo" else v - S[k, j])
            lb.append(bounds.lb[i] if side == "lo" else -np.inf)
            ub.append(np.inf if side == "lo" else bounds.ub[i])
        return ca.vertcat(*rows) if rows else ca.SX(0, 1), np.array(lb), np.array(ub)

    dyn, path, term, declared, g_blocks = [], [], [], [], []
    lbg_blocks, ubg_blocks = [], []
    reached_ms: dict[int, ca.SX] = {}

    def link(j: int, y: ca.SX) -> ca.SX:
        # Multiple shooting: the walk goes on from the decision variable; the defect is a constraint.
        d = y - X[:, j]
        h = path_values(j, x0 if j == 0 else X[:, j - 1], U[:, j], X[:, j])
        t = terminal_values(j, reached_ms[j], X[:, j])
        rows, lb, ub = hard_section(j, h, t)
        soft_rows, soft_lb, soft_ub = soft_section(j, h, t)
        dyn.append(d)
        path.append(h)
        term.append(t)
        declared.append((soft_rows, soft_lb, soft_ub))
        g_blocks.append(ca.vertcat(d, rows, soft_rows) if rp.sides else ca.vertcat(d, rows))
        lbg_blocks.append(np.concatenate([np.zeros(nx), lb, soft_lb]))
        ubg_blocks.append(np.concatenate([np.zeros(nx), ub, soft_ub]))
        return X[:, j]

    _, f = layout.walk(
        x0, lambda j, x: U[:, j], recording(reached_ms), reset, stage, terminal, link=link, zero=ca.SX(0)
    )
    if rp.n_slacks:  # the declared prices l1 s + l2 s^2, per place where a soft row is imposed
        ns_path = rp.soft_path.size
        for k, i in enumerate(rp.soft_path):
            s = S[k, :]
            f = f + float(prows.l1[i]) * ca.sum2(s) + float(prows.l2[i]) * ca.sumsqr(s)
        for k, i in enumerate(rp.soft_terminal):
            s = S[ns_path + k, [int(j) for j in np.flatnonzero(imposed)]]
            f = f + float(trows.l1[i]) * ca.sum2(s) + float(trows.l2[i]) * ca.sumsqr(s)
    g = ca.vertcat(*g_blocks)
    lbx_b = np.concatenate([ocp.u_lb, np.full(nx, -np.inf), np.zeros(rp.n_slacks)])
    ubx_b = np.concatenate([ocp.u_ub, np.full(nx, np.inf), np.full(rp.n_slacks, np.inf)])
    lbx, ubx = np.tile(lbx_b, H), np.tile(ubx_b, H).reshape(H, -1)
    ubx[~imposed, nu + nx + rp.soft_path.size :] = 0.0  # no soft terminal row there: its slack is fixed at 0
    ubx = ubx.reshape(-1)
    lbg = np.concatenate(lbg_blocks) if H else np.zeros(0)
    ubg = np.concatenate(ubg_blocks) if H else np.zeros(0)

    # The plan's own simulation and cost, exactly as OCP.plan_cost computes them (the same walk, single shooting),
    # with the rows where the rule imposes them (the prices of the soft ones are added from these numbers).
    Us = ca.SX.sym("U", nu, H)
    reached_ss: dict[int, ca.SX] = {}
    xs, cost = layout.walk(x0, lambda j, x: Us[:, j], recording(reached_ss), reset, stage, terminal, zero=ca.SX(0))
    hs = [path_values(j, xs[j], Us[:, j], xs[j + 1]) for j in range(H)]
    ts = [terminal_values(j, reached_ss[j], xs[j + 1]) for j in range(H)]
    plan = ca.Function("plan", [Us, P], [ca.horzcat(*xs), cost, ca.horzcat(*hs), ca.horzcat(*ts)])
    values = ca.Function("rows", [U, X, P], [ca.horzcat(*path), ca.horzcat(*term)]) if rp.extended else None
    return {
        "layout": layout,
        "key": layout.key,
        "nlp": {"x": w, "p": P, "f": f, "g": g},
        "X": X,
        "U": U,
        "S": S,
        "P": P,
        "x0": x0,
        "path": path,
        "term": term,
        "declared": declared,
        "dyn": dyn,
        "f": f,
        "rows": rp,
        "imposed": imposed,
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
