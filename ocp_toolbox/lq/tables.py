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
class LinearQuadraticData(QuadraticCostData):
    """The numbers of an affine OCP with quadratic costs and path constraints affine in the state.

    Attributes
    ----------
    dynamics : AffineModel
        ``x+ = A x + B u + c``.
    reset : AffineModel
        ``x+ = S x + s`` (in ``A`` and ``c``).
    path : casadi.Function
        ``p -> (dh/dx, h(0, p))``.
    path_jacobian : ndarray, shape (rows, nh, nx)
        ``dh/dx`` per parameter row (constant in ``x``).
    path_offset : ndarray, shape (rows, nh)
        ``h(0, p)`` per parameter row.
    path_jacobian_varies : bool
        Whether ``dh/dx`` depends on the parameters (then a new parameter table changes the
        constraint matrix of a QP, not only its vectors).
    path_offset_varies : bool
        Whether ``h(0, p)`` depends on the parameters.

    Plus the cost data of :class:`QuadraticCostData`.
    """

    dynamics: AffineModel
    reset: AffineModel
    path: ca.Function
    path_jacobian: np.ndarray
    path_offset: np.ndarray
    path_jacobian_varies: bool = False
    path_offset_varies: bool = False

    def _row_updates(self, table: np.ndarray) -> dict[str, Any]:
        return {**super()._row_updates(table), **self._path_rows(self.path, table)}

    @staticmethod
    def _path_rows(path: ca.Function, table: np.ndarray) -> dict[str, np.ndarray]:
        values = [path(p) for p in table]
        nh, nx = path.size1_out(0), path.size2_out(0)
        return {
            "path_jacobian": np.array([np.array(J, dtype=float).reshape(nh, nx) for J, _ in values]).reshape(
                table.shape[0], nh, nx
            ),
            "path_offset": np.array([np.array(h0, dtype=float).reshape(nh) for _, h0 in values]).reshape(
                table.shape[0], nh
            ),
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
        If the dynamics or reset are not affine, a cost is not a convex quadratic, or a path
        constraint is nonlinear in the state.
    """

    def build() -> LinearQuadraticData:
        dynamics = ocp.affine_dynamics(who)
        reset = ocp.affine_reset(who)
        costs = quadratic_cost_data(ocp, who)
        jac = ca.jacobian(ocp.path_expr, ocp.x)
        if ocp.nh and ca.depends_on(jac, ocp.x):
            raise refusal(who, "affine_path_constraints", f"h(x, p) of {ocp.name!r} is nonlinear in x")
        zero = ca.DM.zeros(ocp.nx)
        path = ca.Function(
            "h_affine", [ocp.p], [ca.substitute(jac, ocp.x, zero), ca.substitute(ocp.path_expr, ocp.x, zero)]
        )
        fields = {f.name: getattr(costs, f.name) for f in dataclasses.fields(QuadraticCostData)}
        return LinearQuadraticData(
            **fields,
            dynamics=dynamics,
            reset=reset,
            path=path,
            path_jacobian_varies=bool(ocp.nh and ocp.np and ca.depends_on(jac, ocp.p)),
            path_offset_varies=bool(ocp.nh and ocp.np and ca.depends_on(ocp.path_expr, ocp.p)),
            **LinearQuadraticData._path_rows(path, ocp.parameter_values),
        )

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
