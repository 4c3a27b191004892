"""Questions about CasADi expressions alone (no problem attached): is an expression affine, and its parts.

The discretisation (the exact zero-order hold needs affine dynamics) and the structural questions
of an OCP (:mod:`ocp_toolbox.model.structure`) both ask them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["is_affine", "affine_parts", "nonsmooth_operations"]


def is_affine(expr: ca.SX, wrt: ca.SX) -> bool:
    """Whether ``expr`` is affine in the symbols ``wrt`` (its Jacobian does not depend on them)."""
    if wrt.size1() == 0 or expr.nnz() == 0:
        return True
    return bool(ca.is_linear(expr, wrt)) or not ca.depends_on(ca.jacobian(expr, wrt), wrt)


def affine_parts(expr: ca.SX, x: ca.SX, u: ca.SX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, c)`` of an expression affine in ``(x, u)``: ``expr = A x + B u + c``."""
    nx, nu = x.size1(), u.size1()
    z = ca.vertcat(x, u)
    J = ca.Function("J", [x, u], [ca.jacobian(expr, z), expr])
    jac, val = J(np.zeros(nx), np.zeros(nu))
    jac = np.array(jac, dtype=float).reshape(expr.size1(), z.size1())
    return jac[:, :nx], jac[:, nx:], np.array(val, dtype=float).reshape(-1)


# Operations whose result is not twice continuously differentiable everywhere (kinks, jumps, branches).
_NONSMOOTH = {
    getattr(ca, name): label
    for name, label in (
        ("OP_FABS", "fabs"),
        ("OP_FMIN", "fmin"),
        ("OP_FMAX", "fmax"),
        ("OP_IF_ELSE_ZERO", "if_else"),
        ("OP_FLOOR", "floor"),
        ("OP_CEIL", "ceil"),
        ("OP_SIGN", "sign"),
        ("OP_COPYSIGN", "copysign"),
        ("OP_FMOD", "fmod"),
        ("OP_REMAINDER", "remainder"),
        ("OP_LT", "<"),
        ("OP_LE", "<="),
        ("OP_EQ", "=="),
        ("OP_NE", "!="),
        ("OP_NOT", "logic_not"),
        ("OP_AND", "logic_and"),
        ("OP_OR", "logic_or"),
    )
    if hasattr(ca, name)
}


def nonsmooth_operations(expr: ca.SX) -> list[str]:
    """The operations in ``expr`` that are not twice differentiable everywhere (``fabs``, ``fmax``, ``if_else``...).

    An empty list means every operation of the expression is smooth where it is defined (``sqrt``
    and ``log`` count as smooth: they are, inside their domains).
    """
    if expr.nnz() == 0:
        return []
    inputs = ca.symvar(expr)
    fn = ca.Function("probe", inputs, [expr]) if inputs else ca.Function("probe", [], [expr])
    found = {_NONSMOOTH[op] for op in (fn.instruction_id(k) for k in range(fn.n_instructions())) if op in _NONSMOOTH}
    return sorted(found)
