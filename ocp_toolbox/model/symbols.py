"""Questions about CasADi expressions alone (no problem attached): is an expression affine, and its parts.

The discretisation (the exact zero-order hold needs affine dynamics) and the structural questions
of an OCP (:mod:`ocp_toolbox.model.structure`) both ask them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["is_affine", "affine_parts"]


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
