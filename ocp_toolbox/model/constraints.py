"""Constraint rows of a problem: path constraints ``h(x, u, p)`` and terminal constraints ``h_T(x, p)``.

Both kinds are the same data: an expression with one row per constraint, its bounds, and per
row an optional soft price. :func:`constraint_rows` checks what a user wrote and returns
:class:`ConstraintRows`; :func:`violation` measures how far values leave the bounds (the price of soft rows is
:func:`ocp_toolbox.model.pricing.soft_penalty_of`), once for every layer that needs it.

Where the rows are imposed (the horizon rule, :class:`~ocp_toolbox.model.layout.HorizonLayout`):

- a path-constraint row that does not involve the controls (a *state row*) on the states
  ``x_1..x_H`` of a horizon (``x_0`` is given), with the parameter row of each state;
- a row that involves the controls (a *mixed row*, e.g. ``v + 0.5 u``) on the pairs
  ``(x_j, u_j)``, ``j = 0..H-1``, with the parameter row of the step;
- a terminal-constraint row where the terminal cost is charged: on the state reached at each
  phase end inside the horizon (before the reset) and on the horizon's final state.

A *soft* row may be violated at a price: ``l1 * s + l2 * s**2`` for a violation ``s >= 0``, per
place where it is imposed (no ``dt``), added to the cost of a plan.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ProblemDefinitionError
from .validation import bounds_pair, expression

__all__ = ["ConstraintRows", "Constraints", "constraint_rows", "violation"]


@dataclass(frozen=True)
class ConstraintRows:
    """Rows ``lb <= expr <= ub`` with soft prices.

    Attributes
    ----------
    expr : casadi.SX, shape (n, 1)
    lb, ub : ndarray, shape (n,)
        Bounds (``-inf``/``inf`` for a free side).
    l1, l2 : ndarray, shape (n,)
        Soft prices (0 on hard rows).
    soft : ndarray of bool, shape (n,)
        Which rows are soft.
    mixed : ndarray of bool, shape (n,)
        Which rows involve the controls (path constraints only; all false for terminal ones).
    """

    expr: ca.SX
    lb: np.ndarray
    ub: np.ndarray
    l1: np.ndarray
    l2: np.ndarray
    soft: np.ndarray
    mixed: np.ndarray

    @property
    def n(self) -> int:
        """Number of rows."""
        return int(self.lb.shape[0])

    @property
    def any_soft(self) -> bool:
        """Whether any row is soft."""
        return bool(self.soft.any())


@dataclass(frozen=True, eq=False)
class Constraints:
    """The constraint part of a problem: the control box, the path and terminal rows, compiled.

    Attributes
    ----------
    u_lb, u_ub : ndarray, shape (nu,)
        The control box (``-inf``/``inf`` for none).
    path_rows, terminal_rows : ConstraintRows
    path_constraints : casadi.Function
        ``(x, u, p) -> h``.
    terminal_constraints : casadi.Function
        ``(x, p) -> h_T``.
    """

    u_lb: np.ndarray
    u_ub: np.ndarray
    path_rows: ConstraintRows
    terminal_rows: ConstraintRows
    path_constraints: ca.Function
    terminal_constraints: ca.Function

    @classmethod
    def compile(
        cls,
        bounds: tuple[np.ndarray, np.ndarray],
        path: ConstraintRows,
        terminal: ConstraintRows,
        x: ca.SX,
        u: ca.SX,
        p: ca.SX,
    ) -> Constraints:
        """The part of checked bounds and rows, with their CasADi functions of ``(x, u, p)`` and ``(x, p)``."""
        return cls(
            bounds[0],
            bounds[1],
            path,
            terminal,
            ca.Function("h", [x, u, p], [path.expr], ["x", "u", "p"], ["h"]),
            ca.Function("h_T", [x, p], [terminal.expr], ["x", "p"], ["h_T"]),
        )

    @property
    def has_control_bounds(self) -> bool:
        """Whether any control bound is finite."""
        return bool(np.isfinite(self.u_lb).any() or np.isfinite(self.u_ub).any())


def _soft_prices(soft: Any, n: int, what: str, keyword: str) -> tuple[np.ndarray, np.ndarray]:
    l1, l2 = np.zeros(n), np.zeros(n)
    if soft is None:
        return l1, l2
    if not isinstance(soft, Mapping):
        raise ProblemDefinitionError(
            f"{keyword} must map row indices of {what} to (l1, l2) prices, e.g. {keyword}={{0: (100.0, 10.0)}}; "
            f"got {type(soft).__name__}."
        )
    for row, prices in soft.items():
        if isinstance(row, bool) or not isinstance(row, (int, np.integer)) or not 0 <= int(row) < n:
            rows = f"rows 0..{n - 1}" if n else "no rows"
            raise ProblemDefinitionError(f"{keyword} names row {row!r}, but {what} has {rows}; give existing rows.")
        try:
            a, b = (float(v) for v in prices)
        except (TypeError, ValueError) as exc:
            raise ProblemDefinitionError(
                f"{keyword}[{row}] must be a pair (l1, l2) of prices; got {prices!r}."
            ) from exc
        if not (np.isfinite(a) and np.isfinite(b) and a >= 0 and b >= 0 and a + b > 0):
            raise ProblemDefinitionError(
                f"{keyword}[{row}] = ({a}, {b}): the prices must be finite, non-negative and not both zero "
                "(leave the row out to keep it hard)."
            )
        l1[int(row)], l2[int(row)] = a, b
    return l1, l2


def constraint_rows(
    value: Any,
    bounds: Any,
    soft: Any,
    names: tuple[str, str, str],
    allowed: Mapping[str, ca.SX],
    controls: ca.SX | None = None,
    declared: Mapping[str, ca.SX] | None = None,
) -> ConstraintRows:
    """Check constraint rows as a user wrote them.

    Parameters
    ----------
    value : casadi.SX or None
        The column of constraint expressions (``None``: no rows).
    bounds : pair of array_like or None
        ``(lb, ub)``; required with rows, refused without.
    soft : mapping or None
        Row index -> ``(l1, l2)`` prices of the rows that are soft.
    names : tuple of str
        The keywords they were given as (expression, bounds, soft), for messages.
    allowed : mapping
        Kind -> symbols the expression may use.
    controls : casadi.SX, optional
        The control symbols; rows that use them are *mixed*.
    declared : mapping, optional
        Every kind of symbol the problem declares (for the message on one used where it may not be).

    Raises
    ------
    ProblemDefinitionError
        On a wrong shape, a symbol the rows may not use, bounds without rows (or the reverse), or a
        soft price on a row that does not exist.
    """
    what, bounds_name, soft_name = names
    if value is None:
        if bounds is not None:
            raise ProblemDefinitionError(f"{bounds_name} given without {what}; give both or neither.")
        if soft:
            raise ProblemDefinitionError(f"{soft_name} given without {what}; declare the rows first.")
        value = ca.SX(0, 1)
    expr = expression(value, what, None, allowed, declared)
    if expr.size2() != 1:
        raise ProblemDefinitionError(f"{what} must be a column (n x 1); got shape {expr.shape}.")
    n = expr.size1()
    if n and bounds is None:
        raise ProblemDefinitionError(
            f"{what} given without {bounds_name}; give (lb, ub), with -inf/inf for a free side."
        )
    lb, ub = bounds_pair(bounds, n, bounds_name)
    l1, l2 = _soft_prices(soft, n, what, soft_name)
    mixed = np.array([controls is not None and bool(ca.depends_on(expr[i], controls)) for i in range(n)], dtype=bool)
    for arr in (l1, l2, mixed):
        arr.setflags(write=False)
    soft_rows = (l1 > 0) | (l2 > 0)
    soft_rows.setflags(write=False)
    return ConstraintRows(expr, lb, ub, l1, l2, soft_rows, mixed)


def violation(values: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Amount by which ``values (..., n)`` leave ``[lb, ub]``, per entry (0 inside; NaN stays NaN)."""
    with np.errstate(invalid="ignore"):
        return np.maximum(np.maximum(lb - values, values - ub), 0.0)
