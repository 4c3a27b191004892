"""How an OCP's continuous dynamics ``xdot = f(x, u)`` become its discrete step ``x+ = F(x, u)``.

Three rules, by the :class:`~ocp_toolbox.model.problem.OCP` keyword ``discretization``:

- ``"euler"``: ``F = x + dt f(x, u)``;
- ``"rk4"``: the classical fourth-order Runge-Kutta step, the control held over the sample;
- ``"exact"``: the zero-order hold of affine dynamics, ``F = Ad x + Bd u + cd`` with the
  matrices from the exponential of the augmented matrix ``[[A, B, c], [0, 0, 0]] dt``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ProblemDefinitionError
from .symbols import affine_parts, is_affine

__all__ = ["DISCRETIZATIONS", "discrete_step", "expm"]

DISCRETIZATIONS = ("euler", "rk4", "exact")


def expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (accurate to ~1e-15 here)."""
    norm = np.linalg.norm(M, 1)
    squarings = max(0, int(np.ceil(np.log2(norm))) + 4) if norm > 0 else 0
    A = M / (2.0**squarings)
    term = np.eye(M.shape[0])
    result = term.copy()
    for k in range(1, 30):
        term = term @ A / k
        result = result + term
        if np.linalg.norm(term, 1) < 1e-18 * np.linalg.norm(result, 1):
            break
    for _ in range(squarings):
        result = result @ result
    return result


def discrete_step(x: ca.SX, u: ca.SX, f: ca.SX, dt: float, method: str) -> ca.SX:
    """The discrete step of ``xdot = f(x, u)`` over ``dt`` by ``method`` (one of :data:`DISCRETIZATIONS`).

    Raises
    ------
    ProblemDefinitionError
        For ``"exact"`` on dynamics that are not affine in states and controls.
    """
    if method == "euler":
        return x + dt * f
    if method == "rk4":
        fun = ca.Function("f", [x, u], [f])
        k1 = fun(x, u)
        k2 = fun(x + dt / 2 * k1, u)
        k3 = fun(x + dt / 2 * k2, u)
        k4 = fun(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # exact: zero-order hold of affine dynamics, through the augmented matrix exponential
    if not is_affine(f, ca.vertcat(x, u)):
        raise ProblemDefinitionError(
            "discretization='exact' needs dynamics affine in states and controls; "
            "use discretization='rk4' (or 'euler') for nonlinear dynamics."
        )
    A, B, c = affine_parts(f, x, u)
    n, m = x.size1(), u.size1()
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n], M[:n, n : n + m], M[:n, -1] = A, B, c
    E = expm(M * dt)
    Ad, Bd, cd = E[:n, :n], E[:n, n : n + m], E[:n, -1]
    return ca.mtimes(ca.DM(Ad), x) + ca.mtimes(ca.DM(Bd), u) + ca.DM(cd)
