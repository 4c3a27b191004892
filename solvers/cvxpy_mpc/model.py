"""The cvxpy model of ``cvxpy-mpc``: one parameterised problem per phase offset, hard or softened.

The formulation is the sparse one (states and controls as variables, dynamics as equality
constraints), which is what a cvxpy user writes. Costs are in tracking form,
``1/2 |L^T z - t(p)|^2`` with ``L L^T`` the Hessian, so that the objective's value is the plan's
cost and the solvers' relative tolerances refer to its scale (written as
``1/2 z^T H z + h(p)^T z`` without its constant, the objective of a small cost may be a large
negative number). Every way the reference enters a problem is a ``cp.Parameter`` (the tracking
targets, any remainder of the linear terms, the offsets of path and terminal rows that depend on
the parameters), so a new parameter table only assigns new values.

The constraint rows (affine in the states and controls) are imposed where the horizon rule of
:class:`~ocp_toolbox.model.layout.HorizonLayout` puts them, each with its parameter row: the
path rows of the states alone on ``x_1..x_H`` (``state_row[1:]``), the path rows that involve the
controls on ``(x_j, u_j)`` (``stage_row``), the terminal rows on the states the terminal cost is
charged on (the phase ends inside the horizon, before the reset, and ``x_H`` where
``final_row >= 0``). A declared soft row is ``lb - s <= h <= ub + s`` with a slack ``s >= 0`` per
place, priced ``l1 s + l2 s^2`` as declared, in every problem; the softened problem relaxes every
finite side of every hard row by a slack under an exact L1 penalty.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.lq.tables import LinearQuadraticData
from ocp_toolbox.model.constraints import ConstraintRows
from ocp_toolbox.model.layout import HorizonLayout
from ocp_toolbox.model.problem import OCP

from .options import CvxpyMPCOptions

__all__ = ["CompiledProblem", "ProblemBuilder"]


def _factor(H: np.ndarray) -> np.ndarray:
    """``L`` with ``L L^T = H`` for a symmetric positive semi-definite ``H`` (columns of zero weight dropped)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = w > 1e-12 * max(1.0, float(np.abs(w).max(initial=0.0)))
    return V[:, keep] * np.sqrt(w[keep])


def _tracking(L: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Write ``1/2 |L^T z|^2 + h_i^T z`` as ``1/2 |L^T z - t_i|^2 + r_i^T z + const`` for each row ``h_i``.

    Returns the targets ``t`` (rows ``t_i = -L^+ h_i``) and the remainders ``r = h + t L^T`` (the part of
    ``h`` outside the range of ``L``), or ``None`` for the remainders when they all vanish (tracking costs).
    """
    t = -np.linalg.lstsq(L, h.T, rcond=None)[0].T if L.shape[1] else np.zeros((h.shape[0], 0))
    rest = h + t @ L.T
    scale = max(1.0, float(np.abs(h).max(initial=0.0)))
    return t, (rest if np.abs(rest).max(initial=0.0) > 1e-12 * scale else None)


@dataclass
class CompiledProblem:
    """One cvxpy problem (one phase offset, hard or soft, one solver) and the parameters the reference enters.

    Attributes
    ----------
    problem : cvxpy.Problem
    x0 : cvxpy.Parameter
        The measured state.
    U : cvxpy.Variable
        The controls ``(H, nu)``.
    soft : bool
        Whether every hard row is relaxed (the fallback's problem).
    layout : HorizonLayout
    references : dict
        Parameter name -> the ``cp.Parameter`` of the reference it holds.
    compiled : bool
        Whether cvxpy has canonicalised it (at its first solve).
    direct : object or None
        The direct re-solves' adapter of this problem (:class:`~.clarabel_direct.ClarabelDirect`), where on.
    """

    problem: Any
    x0: Any
    U: Any
    soft: bool
    layout: HorizonLayout
    references: dict[str, Any]
    compiled: bool = False
    direct: Any = None


class ProblemBuilder:
    """Builds the cvxpy problems of one solver from the linear-quadratic tables of its parameter table.

    Parameters
    ----------
    ocp : OCP
    horizon : int
    data : LinearQuadraticData
        The problem's tables under the parameter table in effect.
    options : CvxpyMPCOptions
        For the soft problem's penalties.
    who : str
        The backend's name, for messages.
    """

    def __init__(self, ocp: OCP, horizon: int, data: LinearQuadraticData, options: CvxpyMPCOptions, who: str) -> None:
        import cvxpy as cp

        self._cp = cp
        self.ocp, self.horizon, self.who = ocp, int(horizon), who
        self.soft_penalty, self.soft_quadratic = options.soft_penalty, options.soft_quadratic
        # The costs in tracking form (see the module notes): factors, targets per parameter row, remainders.
        self._Lr = _factor(ocp.dt * data.running.hessian)
        self._Ln = _factor(data.terminal.hessian)
        self.data = data
        self._targets()
        rows = ocp.path_rows
        # Path rows of the states alone (on x_1..x_H) and rows that involve the controls (on (x_j, u_j)).
        self._state_rows: np.ndarray = np.flatnonzero(~rows.mixed)
        self._mixed_rows: np.ndarray = np.flatnonzero(rows.mixed)

    def set_data(self, data: LinearQuadraticData) -> bool:
        """Follow new tables; whether the problems built so far keep their structure (only their values move).

        They do not where a constraint's matrix moves with the parameters, or where a cost's linear
        term gains or loses a part outside the range of its Hessian's factor.
        """
        had = (self._run_rest is None, self._term_rest is None)
        self.data = data
        self._targets()
        return not data.constraint_matrices_vary and had == (self._run_rest is None, self._term_rest is None)

    def _targets(self) -> None:
        """Tracking targets and remainders of the costs for every parameter row of ``self.data``."""
        self._run_target, self._run_rest = _tracking(self._Lr, self.ocp.dt * self.data.running_linear)
        self._term_target, self._term_rest = _tracking(self._Ln, self.data.terminal_linear)

    def update(self, prob: CompiledProblem) -> None:
        """Assign the reference of the tables in effect to ``prob``'s parameters."""
        for name, value in self.reference_values(prob.layout).items():
            if value is not None:
                prob.references[name].value = value

    @staticmethod
    def _terminal_places(layout: HorizonLayout) -> list[int]:
        """Parameter rows of the terminal states, in the rule's order: the phase ends inside, then ``x_H``."""
        term = [*layout.terminal_row[layout.terminal_row >= 0]]
        if layout.final_row >= 0:
            term.append(layout.final_row)
        return term

    def reference_values(self, layout: HorizonLayout) -> dict[str, np.ndarray | None]:
        """The values of a problem's reference parameters under the current tables (``None``: not a parameter).

        ``path_offset``: the offsets of the path rows of the states alone on ``x_1..x_H``;
        ``mixed_offset``: those of the rows that involve the controls on ``(x_j, u_j)``;
        ``terminal_offset``: those of the terminal rows on the terminal states; each a parameter
        only where the offsets depend on the parameters.
        """
        term = self._terminal_places(layout)
        data = self.data
        values: dict[str, np.ndarray | None] = {
            "reference_running": self._run_target[layout.stage_row],
            "reference_terminal": self._term_target[term],
            "linear_running": None if self._run_rest is None else self._run_rest[layout.stage_row],
            "linear_terminal": None if self._term_rest is None else self._term_rest[term],
            "path_offset": None,
            "mixed_offset": None,
            "terminal_offset": None,
        }
        if self.ocp.nh and data.path_offset_varies:
            if not len(self._mixed_rows):
                values["path_offset"] = data.path_offset[layout.state_row[1:]]
            else:
                if len(self._state_rows):
                    values["path_offset"] = data.path_offset[layout.state_row[1:]][:, self._state_rows]
                values["mixed_offset"] = data.path_offset[layout.stage_row][:, self._mixed_rows]
        if self.ocp.terminal_rows.n and data.terminal_constraints.offset_varies:
            values["terminal_offset"] = data.terminal_constraints.offset[term]
        return values

    # ------------------------------------------------------------------ the model
    def build(self, i: int, soft: bool) -> CompiledProblem:
        """The cvxpy problem of phase offset ``i``: the hard one, or with ``soft`` the fallback's soft re-solve."""
        cp, ocp, data, H = self._cp, self.ocp, self.data, self.horizon
        nx, nu = ocp.nx, ocp.nu
        layout = ocp.horizon_layout(i, H)
        A, B, c = data.dynamics.A, data.dynamics.B, data.dynamics.c
        S, s = data.reset.A, data.reset.c
        values = self.reference_values(layout)
        refs: dict[str, Any] = {}

        def parameter(name: str, shape: tuple[int, ...]) -> Any:
            refs[name] = cp.Parameter(shape, name=name, value=values[name])
            return refs[name]

        X = cp.Variable((H + 1, nx), name="x")
        U = cp.Variable((H, nu), name="u")
        x0 = cp.Parameter(nx, name="x0")
        # The reference, as it enters the cost: the tracking targets of the running cost per step and of
        # the terminal cost per terminal state (each a function of the reference row), in the horizon rule's
        # order: the terminal costs at phase ends (on the states reached, before any reset), then the final one.
        ref_run = parameter("reference_running", (H, self._Lr.shape[1]))
        term_rows = np.flatnonzero(layout.terminal_row >= 0)
        Y = X[:-1] @ A.T + U @ B.T + np.broadcast_to(c, (H, nx))  # next states before any reset
        terminal_states = [Y[term_rows]] if len(term_rows) else []
        if layout.final_row >= 0:
            terminal_states.append(X[H : H + 1])
        T = cp.vstack(terminal_states) if len(terminal_states) > 1 else terminal_states[0]
        ref_term = parameter("reference_terminal", (T.shape[0], self._Ln.shape[1]))

        reset_rows = np.flatnonzero(layout.reset)
        plain_rows = np.setdiff1d(np.arange(H), reset_rows)
        constraints = [X[0] == x0, X[1:][plain_rows] == Y[plain_rows]]
        if len(reset_rows):
            constraints.append(X[1:][reset_rows] == Y[reset_rows] @ S.T + np.broadcast_to(s, (len(reset_rows), nx)))
        for lo, hi, cols in ((ocp.u_lb, None, np.isfinite(ocp.u_lb)), (None, ocp.u_ub, np.isfinite(ocp.u_ub))):
            if cols.any():
                idx = np.flatnonzero(cols)
                if lo is not None:
                    constraints.append(U[:, idx] >= np.broadcast_to(lo[idx], (H, len(idx))))
                else:
                    constraints.append(U[:, idx] <= np.broadcast_to(hi[idx], (H, len(idx))))

        Z = cp.hstack([X[:-1], U])
        # Tracking form: the objective's value is the plan's cost (less a constant that vanishes for
        # tracking costs), so the solvers' relative tolerances are relative to the cost itself.
        objective = 0.5 * cp.sum_squares(Z @ self._Lr - ref_run) + 0.5 * cp.sum_squares(T @ self._Ln - ref_term)
        if values["linear_running"] is not None:
            objective += cp.sum(cp.multiply(parameter("linear_running", (H, nx + nu)), Z))
        if values["linear_terminal"] is not None:
            objective += cp.sum(cp.multiply(parameter("linear_terminal", (T.shape[0], nx)), T))

        slacks, prices = [], []
        for rows_of, idx, value, name in self._row_groups(layout, X, Z, T, values, parameter):
            imposed, slack, price = self._impose(value, rows_of, idx, soft, name)
            constraints += imposed
            slacks += [] if slack is None else [slack]
            prices += [] if price is None else [price]
        for slack in slacks:  # the fallback's exact L1 penalty on the hard rows' slacks
            objective += self.soft_penalty * cp.sum(slack)
            objective += 0.5 * self.soft_quadratic * cp.sum_squares(slack)
        for price in prices:  # the declared prices of the soft rows
            objective += price
        problem = cp.Problem(cp.Minimize(objective), constraints)
        if not problem.is_dcp(dpp=True):  # pragma: no cover - guards the model against edits
            raise SolverOptionError(f"{self.who}: the model is not DPP; it would be recompiled at every call.")
        return CompiledProblem(problem, x0, U, soft, layout, refs)

    def _row_groups(
        self, layout: HorizonLayout, X: Any, Z: Any, T: Any, values: dict[str, Any], parameter: Any
    ) -> list[tuple[ConstraintRows, np.ndarray, Any, str]]:
        """The constraint rows by the horizon rule: (rows, the rows imposed, their values at every place, slack name).

        ``X`` the states, ``Z`` the stacked ``(x_j, u_j)``, ``T`` the terminal states; ``parameter``
        makes a reference parameter of a given name and shape (where ``values`` has one).
        """
        cp, data, H = self._cp, self.data, self.horizon
        path_rows, terminal_rows = self.ocp.path_rows, self.ocp.terminal_rows
        groups: list[tuple[ConstraintRows, np.ndarray, Any, str]] = []
        if len(self._state_rows):  # rows of the states alone on x_1..x_H, with state_row[1:]
            idx = self._state_rows
            samples = layout.state_row[1:]
            J = data.path_jacobian[samples][:, idx]
            if values["path_offset"] is None:
                h0 = data.path_offset[samples][:, idx]
            else:
                h0 = parameter("path_offset", (H, len(idx)))
            if np.allclose(J, J[:1]):
                Hx = X[1:] @ J[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per sample
                Hx = cp.vstack([X[j + 1] @ J[j].T for j in range(H)]) + h0
            groups.append((path_rows, idx, Hx, "slack"))
        if len(self._mixed_rows):  # rows that involve the controls on (x_j, u_j), with stage_row
            idx = self._mixed_rows
            G = np.concatenate([data.path.jacobian, data.path.control_jacobian], axis=2)[layout.stage_row][:, idx]
            if values["mixed_offset"] is not None:
                h0 = parameter("mixed_offset", (H, len(idx)))
            else:
                h0 = data.path_offset[layout.stage_row][:, idx]
            if (G == G[:1]).all():
                Hm = Z @ G[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per step
                Hm = cp.vstack([Z[j] @ G[j].T for j in range(H)]) + h0
            groups.append((path_rows, idx, Hm, "mixed_slack"))
        if terminal_rows.n:  # terminal rows on the terminal states T, with their terminal cost's rows
            places = self._terminal_places(layout)
            JT = data.terminal_constraints.jacobian[places]
            if values["terminal_offset"] is not None:
                h0 = parameter("terminal_offset", (T.shape[0], terminal_rows.n))
            else:
                h0 = data.terminal_constraints.offset[places]
            if (JT == JT[:1]).all():
                HT = T @ JT[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per terminal state
                HT = cp.vstack([T[e] @ JT[e].T for e in range(T.shape[0])]) + h0
            groups.append((terminal_rows, np.arange(terminal_rows.n), HT, "terminal_slack"))
        return groups

    def _impose(
        self, value: Any, rows: ConstraintRows, idx: np.ndarray, fallback: bool, name: str
    ) -> tuple[list[Any], Any, Any]:
        """The constraints of rows ``idx`` of ``rows`` on their values ``value`` ``(m, len(idx))``, one row per place.

        A hard row is ``lb <= h <= ub`` (its finite sides), or in the soft re-solve (``fallback``)
        ``lb - s <= h <= ub + s`` with a slack ``s >= 0`` per row and place. A declared soft row is
        ``lb - s <= h <= ub + s``, ``s >= 0``, in every problem, priced ``l1 * s + l2 * s**2`` as
        declared (one slack serves both sides: at the optimum it is the row's violation).

        Returns
        -------
        constraints : list
        slack : cvxpy.Variable or None
            The hard rows' slacks ``(m, hard rows)`` of the soft re-solve (priced by the caller).
        price : cvxpy.Expression or None
            The declared price of the soft rows' slacks.
        """
        cp = self._cp
        m = value.shape[0]
        lb, ub, soft = rows.lb[idx], rows.ub[idx], rows.soft[idx]
        hard_cols, soft_cols = np.flatnonzero(~soft), np.flatnonzero(soft)
        slack = cp.Variable((m, len(hard_cols)), nonneg=True, name=name) if fallback and len(hard_cols) else None
        declared = cp.Variable((m, len(soft_cols)), nonneg=True, name=f"soft_{name}") if len(soft_cols) else None
        column = np.zeros(len(idx), dtype=int)  # each row's column in its slack
        column[hard_cols], column[soft_cols] = np.arange(len(hard_cols)), np.arange(len(soft_cols))
        constraints = []
        for bound, sign in ((lb, 1.0), (ub, -1.0)):
            finite = np.isfinite(bound)
            for kind, s in ((~soft, slack), (soft, declared)):
                cols = np.flatnonzero(finite & kind)
                if not len(cols):
                    continue
                lhs = sign * (value[:, cols] - np.broadcast_to(bound[cols], (m, len(cols))))
                constraints.append(lhs >= (-s[:, column[cols]] if s is not None else 0))
        price = None
        if declared is not None:
            l1, l2 = rows.l1[idx][soft_cols], rows.l2[idx][soft_cols]
            price = cp.sum(declared @ l1)
            quadratic = np.flatnonzero(l2 > 0)
            if len(quadratic):
                price += cp.sum_squares(declared[:, quadratic] @ np.diag(np.sqrt(l2[quadratic])))
        return constraints, slack, price
