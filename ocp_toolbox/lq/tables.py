"""The linear-quadratic numbers of an OCP, computed once per problem and cached on it.

Three consumers need the same tables: the Riccati recursion (:mod:`ocp_toolbox.lq.riccati`,
on the linearization around an operating point), the linear MPC backends (``osqp-mpc``
condenses them, ``cvxpy-mpc`` writes them as a cvxpy model) and the FBSDE learner (its
matrix forms of the costs). They all read them here:

- :func:`quadratic_cost_data`: the Hessians of the quadratic running cost rate (in
  ``[x; u]``) and terminal cost (in ``x``), and their linear and constant terms per row of
  the parameter table;
- :func:`linear_quadratic_data`: those plus the affine dynamics and reset and the path
  constraints' Jacobians and offsets per row (the exact structure of an affine, quadratic
  problem, or a typed error saying which part is missing);
- :func:`expansion_data`: the same numbers for the first/second-order expansion of any
  problem around an operating point (exact for linear-quadratic problems).

The structural part (matrices, CasADi functions of the parameters) does not depend on the
parameter table and is kept in the OCP's own cache (:meth:`~ocp_toolbox.model.problem.OCP.cached`);
the per-row tables are evaluated for the OCP's own table once (kept too) and for any other
table on demand
(:meth:`QuadraticCostData.with_parameter_values`), which is how a solver follows
:meth:`ocp_toolbox.Solver.set_parameter_values` without rebuilding anything else.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..model.problem import OCP
from ..model.structure import AffineModel, QuadraticCost, refusal

__all__ = [
    "AffineRows",
    "affine_rows",
    "QuadraticCostData",
    "LinearQuadraticData",
    "ExpansionData",
    "quadratic_cost_data",
    "linear_quadratic_data",
    "expansion_data",
]


def _rows(fun: ca.Function, table: np.ndarray, width: int | None) -> np.ndarray:
    """``fun`` evaluated on every row of ``table``: ``(rows, width)``, or ``(rows,)`` for a scalar (``width=None``)."""
    if width is None:
        return np.array([float(fun(p)) for p in table])
    return np.array([np.array(fun(p), dtype=float).reshape(width) for p in table]).reshape(table.shape[0], width)


@dataclass(frozen=True)
class QuadraticCostData:
    """Quadratic costs and their per-row terms: ``1/2 z^T H z + h_i^T z + c_i`` for each parameter row ``i``.

    Attributes
    ----------
    dt : float
        The sample time (the stage cost is ``dt`` times the running cost rate).
    running, terminal : QuadraticCost
        Running cost *rate* in ``z = [x; u]`` and terminal cost in ``x`` (Hessians constant,
        linear and constant terms CasADi functions of the parameters).
    running_linear, running_constant : ndarray
        Per parameter row: linear term ``(rows, nx + nu)`` and constant ``(rows,)`` of the running cost rate.
    terminal_linear, terminal_constant : ndarray
        The same for the terminal cost, ``(rows, nx)`` and ``(rows,)``.
    parameter_values : ndarray
        The parameter table the rows were evaluated on.
    """

    dt: float
    running: QuadraticCost
    terminal: QuadraticCost
    running_linear: np.ndarray
    running_constant: np.ndarray
    terminal_linear: np.ndarray
    terminal_constant: np.ndarray
    parameter_values: np.ndarray

    @staticmethod
    def _cost_rows(running: QuadraticCost, terminal: QuadraticCost, table: np.ndarray) -> dict[str, np.ndarray]:
        nz, nx = running.hessian.shape[0], terminal.hessian.shape[0]
        return {
            "running_linear": _rows(running.linear, table, nz),
            "running_constant": _rows(running.constant, table, None),
            "terminal_linear": _rows(terminal.linear, table, nx),
            "terminal_constant": _rows(terminal.constant, table, None),
        }

    def _row_updates(self, table: np.ndarray) -> dict[str, Any]:
        return self._cost_rows(self.running, self.terminal, table)

    def with_parameter_values(self, table: np.ndarray) -> Any:
        """The same data with the per-row terms evaluated on another (validated) parameter ``table``."""
        if table is self.parameter_values:
            return self
        return dataclasses.replace(self, parameter_values=table, **self._row_updates(table))


@dataclass(frozen=True)
class AffineRows:
    """Constraint rows affine in the states and controls: ``h = Jx x + Ju u + h0(p)`` per parameter row.

    Attributes
    ----------
    function : casadi.Function
        ``p -> (dh/dx, dh/du, h(0, 0, p))``.
    jacobian : ndarray, shape (rows, n, nx)
        ``dh/dx`` per parameter row.
    control_jacobian : ndarray, shape (rows, n, nu)
        ``dh/du`` per parameter row (zero for terminal constraints and rows of the states alone).
    offset : ndarray, shape (rows, n)
        ``h(0, 0, p)`` per parameter row.
    jacobian_varies : bool
        Whether a Jacobian depends on the parameters (then a new table changes a QP's constraint
        matrix, not only its vectors).
    offset_varies : bool
        Whether ``h(0, 0, p)`` depends on the parameters.
    """

    function: ca.Function
    jacobian: np.ndarray
    control_jacobian: np.ndarray
    offset: np.ndarray
    jacobian_varies: bool
    offset_varies: bool

    def with_parameter_values(self, table: np.ndarray) -> AffineRows:
        """The same rows evaluated on another (validated) parameter ``table``."""
        return dataclasses.replace(self, **_affine_row_values(self.function, table))


def _affine_row_values(fun: ca.Function, table: np.ndarray) -> dict[str, np.ndarray]:
    values = [fun(p) for p in table]
    n, nx, nu = fun.size1_out(0), fun.size2_out(0), fun.size2_out(1)
    rows = table.shape[0]
    return {
        "jacobian": np.array([np.array(v[0], dtype=float).reshape(n, nx) for v in values]).reshape(rows, n, nx),
        "control_jacobian": np.array([np.array(v[1], dtype=float).reshape(n, nu) for v in values]).reshape(rows, n, nu),
        "offset": np.array([np.array(v[2], dtype=float).reshape(n) for v in values]).reshape(rows, n),
    }


def affine_rows(ocp: OCP, expr: ca.SX, who: str, feature: str, table: np.ndarray) -> AffineRows:
    """``expr`` (constraint rows of ``ocp``) as :class:`AffineRows`, or the refusal of ``feature`` saying why."""
    x, u, p = ocp.x, ocp.u, ocp.p
    xu = ca.vertcat(x, u)
    Jx, Ju = ca.jacobian(expr, x), ca.jacobian(expr, u)
    if expr.size1() and ca.depends_on(ca.horzcat(Jx, Ju), xu):
        raise refusal(who, feature, f"the rows {expr} of {ocp.name!r} are nonlinear in the states or controls")
    zx, zu = ca.DM.zeros(ocp.nx), ca.DM.zeros(ocp.nu)
    h0 = ca.substitute(ca.substitute(expr, x, zx), u, zu)
    fun = ca.Function("h_affine", [p], [ca.substitute(Jx, u, zu), ca.substitute(Ju, x, zx), h0])
    varies = bool(expr.size1() and ocp.np and ca.depends_on(ca.horzcat(Jx, Ju), p))
    offset_varies = bool(expr.size1() and ocp.np and ca.depends_on(expr, p))
    return AffineRows(fun, jacobian_varies=varies, offset_varies=offset_varies, **_affine_row_values(fun, table))


@dataclass(frozen=True)
class LinearQuadraticData(QuadraticCostData):
    """The numbers of an affine OCP with quadratic costs and constraint rows affine in the states and controls.

    Attributes
    ----------
    dynamics : AffineModel
        ``x+ = A x + B u + c``.
    reset : AffineModel
        ``x+ = S x + s`` (in ``A`` and ``c``).
    path : AffineRows
        The path-constraint rows (``ocp.path_rows`` says which involve the controls and which are soft).
    terminal_constraints : AffineRows
        The terminal-constraint rows (``ocp.terminal_rows``); ``terminal`` is the terminal cost.
    path_jacobian, path_offset : ndarray
        ``path.jacobian`` and ``path.offset`` (the path rows' ``dh/dx`` and ``h(0, 0, p)`` per row).
    path_jacobian_varies, path_offset_varies : bool
        ``path.jacobian_varies`` and ``path.offset_varies``.

    Plus the cost data of :class:`QuadraticCostData`.
    """

    dynamics: AffineModel
    reset: AffineModel
    path: AffineRows
    terminal_constraints: AffineRows

    @property
    def path_jacobian(self) -> np.ndarray:
        """``dh/dx`` of the path rows per parameter row, ``(rows, nh, nx)``."""
        return self.path.jacobian

    @property
    def path_offset(self) -> np.ndarray:
        """``h(0, 0, p)`` of the path rows per parameter row, ``(rows, nh)``."""
        return self.path.offset

    @property
    def path_jacobian_varies(self) -> bool:
        """Whether a path-row Jacobian depends on the parameters."""
        return self.path.jacobian_varies

    @property
    def constraint_matrices_vary(self) -> bool:
        """Whether a path or terminal row's Jacobian depends on the parameters (a new table changes a QP matrix)."""
        return self.path.jacobian_varies or self.terminal_constraints.jacobian_varies

    @property
    def path_offset_varies(self) -> bool:
        """Whether a path-row offset depends on the parameters."""
        return self.path.offset_varies

    def _row_updates(self, table: np.ndarray) -> dict[str, Any]:
        return {
            **super()._row_updates(table),
            "path": self.path.with_parameter_values(table),
            "terminal_constraints": self.terminal_constraints.with_parameter_values(table),
        }


def quadratic_cost_data(
    ocp: OCP, who: str = "this backend", psd: bool = True, parameter_values: Any = None
) -> QuadraticCostData:
    """The quadratic costs of ``ocp`` with their per-row terms (cached on the OCP for its own table).

    Parameters
    ----------
    ocp : OCP
    who : str
        Name used in error messages.
    psd : bool
        Require convex costs (positive semi-definite Hessians).
    parameter_values : array_like, optional
        Table to evaluate the rows on (default the OCP's own).

    Raises
    ------
    UnsupportedProblemError
        If a cost is not quadratic with a constant Hessian (or, with ``psd``, not convex).
    """

    def build() -> QuadraticCostData:
        running = ocp.quadratic_running_cost(who, psd=psd)
        terminal = ocp.quadratic_terminal_cost(who, psd=psd)
        table = ocp.parameter_values
        return QuadraticCostData(
            dt=ocp.dt,
            running=running,
            terminal=terminal,
            parameter_values=table,
            **QuadraticCostData._cost_rows(running, terminal, table),
        )

    data = ocp.cached(("lq", "cost_data", psd), build)
    return data.with_parameter_values(ocp.check_parameter_values(parameter_values))


def linear_quadratic_data(ocp: OCP, who: str = "this backend", parameter_values: Any = None) -> LinearQuadraticData:
    """Extract the linear-quadratic structure ``who`` needs, or say why the problem does not have it.

    Computed once per OCP and cached on it (for its own parameter table; another table
    re-evaluates only the per-row terms).

    Raises
    ------
    UnsupportedProblemError
        If the dynamics or reset are not affine (or use the parameters), a cost is not a convex
        quadratic, or a constraint row is nonlinear in the states or controls.
    """

    def build() -> LinearQuadraticData:
        dynamics = ocp.affine_dynamics(who)
        reset = ocp.affine_reset(who)
        costs = quadratic_cost_data(ocp, who)
        table = ocp.parameter_values
        path = affine_rows(ocp, ocp.path_expr, who, "affine_path_constraints", table)
        terminal = affine_rows(ocp, ocp.terminal_rows.expr, who, "affine_terminal_constraints", table)
        fields = {f.name: getattr(costs, f.name) for f in dataclasses.fields(QuadraticCostData)}
        return LinearQuadraticData(**fields, dynamics=dynamics, reset=reset, path=path, terminal_constraints=terminal)

    data = ocp.cached(("lq", "lq_data"), build)
    return data.with_parameter_values(ocp.check_parameter_values(parameter_values))


@dataclass(frozen=True)
class ExpansionData(QuadraticCostData):
    """:class:`QuadraticCostData` of the expansion around an operating point, with the linearized step and reset.

    Attributes
    ----------
    dynamics, reset : AffineModel
        First-order models of the discrete step and of the reset at the operating point.

    Plus the cost data of :class:`QuadraticCostData` (its Hessians taken at the table's first row).
    """

    dynamics: AffineModel
    reset: AffineModel

    def with_parameter_values(self, table: np.ndarray) -> Any:
        """Not for expansions (a Hessian may depend on the table): call :func:`expansion_data` with the table."""
        raise NotImplementedError(
            "an expansion is rebuilt for a new table: call expansion_data(ocp, x_op, u_op, table)"
        )


def expansion_data(ocp: OCP, x_op: Any = None, u_op: Any = None, parameter_values: Any = None) -> ExpansionData:
    """Linearization of the step and reset and quadratic expansion of the costs around ``(x_op, u_op)``.

    Exact for affine dynamics with quadratic costs. Returns an :class:`ExpansionData`, cached
    on the OCP per operating point (for the OCP's own table). A Hessian that depends on the
    parameters is taken at the table's first row (see :meth:`OCP.quadratic_expansion`), so
    another table rebuilds the expansion.
    """
    x_op = np.zeros(ocp.nx) if x_op is None else np.asarray(x_op, dtype=float)
    u_op = np.zeros(ocp.nu) if u_op is None else np.asarray(u_op, dtype=float)
    table = ocp.check_parameter_values(parameter_values)
    own = table is ocp.parameter_values

    def build() -> ExpansionData:
        running, terminal = ocp.quadratic_expansion(x_op, u_op, None if own else table)
        return ExpansionData(
            dt=ocp.dt,
            running=running,
            terminal=terminal,
            parameter_values=table,
            **QuadraticCostData._cost_rows(running, terminal, table),
            dynamics=ocp.linearize(x_op, u_op),
            reset=ocp.linearize_reset(x_op),
        )

    if not own:  # a Hessian may depend on the table: another table is expanded afresh, not kept
        return build()
    return ocp.cached(("lq", "expansion", x_op.tobytes(), u_op.tobytes()), build)
