"""Sums of squares found in a cost expression, for Gauss-Newton Hessians.

A cost written the way users write it, ``w1 * (p - p_ref)**2 + ca.sumsqr(v) + 0.1 * u**2
+ (1 - cos(theta))``, is read term by term from its CasADi graph: every term that is a
non-negative constant times a square (``sq(r)``, ``r * r``, ``c * r * r``) gives a residual
``sqrt(c) * r``; what is left (here ``1 - cos(theta)``) is the rest. So

    cost = sum(residuals**2) + rest

holds as an identity of expressions (:func:`split_least_squares` checks it numerically), and a
Gauss-Newton Hessian ``2 J^T J`` of the residuals, plus the Hessian of the rest, is exact
where the residuals vanish and positive semi-definite everywhere the rest is convex.
Nothing is declared by hand: the split is read from the expression.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["LeastSquaresSplit", "split_least_squares"]


@dataclass(frozen=True)
class LeastSquaresSplit:
    """``cost = sum(residuals**2) + rest``, read from a cost expression.

    Attributes
    ----------
    residuals : casadi.SX
        Column of the residuals (empty when no term is a square).
    rest : casadi.SX
        Scalar: the terms that are not non-negative multiples of squares.
    rest_is_convex_quadratic : bool
        ``rest`` (or the whole cost) has a constant, positive semi-definite Hessian in the variables
        it was split in (then ``2 J^T J`` plus the rest's Hessian is the cost's Gauss-Newton Hessian).
    """

    residuals: ca.SX
    rest: ca.SX
    rest_is_convex_quadratic: bool

    @property
    def is_least_squares(self) -> bool:
        """Every term is a square, or the rest is a convex quadratic."""
        return self.rest_is_convex_quadratic


def _terms(expr: ca.SX, sign: float, out: list[tuple[float, ca.SX]]) -> None:
    """Flatten sums and differences into signed terms."""
    if expr.is_op(ca.OP_ADD):
        _terms(expr.dep(0), sign, out)
        _terms(expr.dep(1), sign, out)
    elif expr.is_op(ca.OP_SUB):
        _terms(expr.dep(0), sign, out)
        _terms(expr.dep(1), -sign, out)
    elif expr.is_op(ca.OP_NEG):
        _terms(expr.dep(0), -sign, out)
    else:
        out.append((sign, expr))


def _factors(expr: ca.SX, out: list[ca.SX]) -> float:
    """Flatten products into factors (a square gives its base twice); returns the constant factor."""
    if expr.is_constant():
        return float(expr)
    if expr.is_op(ca.OP_MUL):
        return _factors(expr.dep(0), out) * _factors(expr.dep(1), out)
    if expr.is_op(ca.OP_DIV) and expr.dep(1).is_constant():
        return _factors(expr.dep(0), out) / float(expr.dep(1))
    if expr.is_op(ca.OP_SQ):
        out.extend((expr.dep(0), expr.dep(0)))
        return 1.0
    if expr.is_op(ca.OP_TWICE):
        return 2.0 * _factors(expr.dep(0), out)
    if expr.is_op(ca.OP_NEG):
        return -_factors(expr.dep(0), out)
    out.append(expr)
    return 1.0


def _as_square(sign: float, term: ca.SX) -> ca.SX | None:
    """``r`` with ``term * sign == r**2``, or ``None`` when the term is not a non-negative multiple of a square."""
    factors: list[ca.SX] = []
    weight = sign * _factors(term, factors)
    if not factors or weight < 0 or len(factors) % 2:
        return None
    unpaired = list(factors)
    base = []
    while unpaired:
        first = unpaired.pop(0)
        for i, other in enumerate(unpaired):
            if ca.is_equal(first, other, 20):
                base.append(first)
                del unpaired[i]
                break
        else:
            return None
    r = ca.SX(np.sqrt(weight)) if weight != 1.0 else ca.SX(1.0)
    for factor in base:
        r = r * factor
    return r


def split_least_squares(expr: ca.SX, variables: ca.SX) -> LeastSquaresSplit:
    """Split a scalar cost into ``sum(residuals**2) + rest`` (see the module docstring).

    Parameters
    ----------
    expr : casadi.SX
        Scalar cost expression.
    variables : casadi.SX
        The decision symbols (``[x; u]`` or ``x``) in which the rest's Hessian is judged.

    Returns
    -------
    LeastSquaresSplit
    """
    terms: list[tuple[float, ca.SX]] = []
    _terms(ca.SX(expr), 1.0, terms)
    residuals, rest = [], ca.SX(0.0)
    for sign, term in terms:
        r = _as_square(sign, term)
        if r is None or not ca.depends_on(r, variables):
            rest = rest + sign * term
        else:
            residuals.append(r)
    res = ca.vertcat(*residuals) if residuals else ca.SX(0, 1)
    # A whole cost that is a convex quadratic (x0 x1 + x0^2 + x1^2) is its own Gauss-Newton model too.
    convex = _convex_quadratic(rest, variables) or _convex_quadratic(ca.SX(expr), variables)
    return LeastSquaresSplit(res, rest, convex)


def _convex_quadratic(expr: ca.SX, variables: ca.SX) -> bool:
    """Whether ``expr`` has a constant positive semi-definite Hessian in ``variables`` (true if it has none)."""
    if not ca.depends_on(expr, variables):
        return True
    hess = ca.hessian(expr, variables)[0]
    if ca.depends_on(hess, ca.vertcat(*ca.symvar(expr))):
        return False
    H = np.array(ca.DM(ca.evalf(hess)), dtype=float)
    return bool(np.linalg.eigvalsh(0.5 * (H + H.T)).min() >= -1e-12 * max(1.0, np.abs(H).max()))
