"""How an OCP's dynamics ``xdot = f(x, u, p)`` become its discrete step ``x+ = F(x, u, p)``.

Four rules, by the :class:`~ocp_toolbox.model.problem.OCP` keyword ``discretization``:

- ``"euler"``: ``F = x + dt f(x, u)``;
- ``"rk4"``: the classical fourth-order Runge-Kutta step, the control held over the sample;
- ``"exact"``: the zero-order hold of affine dynamics, ``F = Ad x + Bd u + cd`` with the
  matrices from the exponential of the augmented matrix ``[[A, B, c], [0, 0, 0]] dt``;
- ``"discrete"``: the dynamics a user gives are the step itself, ``x+ = F(x, u, p)`` (a model
  identified from data, or discretised by its author).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ProblemDefinitionError
from .symbols import affine_parts, is_affine

__all__ = ["DISCRETIZATIONS", "discrete_step", "expm"]

DISCRETIZATIONS = ("euler", "rk4", "exact", "discrete")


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


def discrete_step(x: ca.SX, u: ca.SX, p: ca.SX, f: ca.SX, dt: float, method: str) -> ca.SX:
    """The discrete step of ``xdot = f(x, u, p)`` over ``dt`` by ``method`` (one of :data:`DISCRETIZATIONS`).

    ``"discrete"``: ``f`` already is the step ``x+ = F(x, u, p)``, returned as it is.

    Raises
    ------
    ProblemDefinitionError
        For ``"exact"`` on dynamics that are not affine in states and controls, or whose matrices
        depend on the parameters.
    """
    if method == "discrete":
        return f
    if method == "euler":
        return x + dt * f
    if method == "rk4":
        fun = ca.Function("f", [x, u, p], [f])
        k1 = fun(x, u, p)
        k2 = fun(x + dt / 2 * k1, u, p)
        k3 = fun(x + dt / 2 * k2, u, p)
        k4 = fun(x + dt * k3, u, p)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # exact: zero-order hold of affine dynamics, through the augmented matrix exponential
    if not is_affine(f, ca.vertcat(x, u)):
        raise ProblemDefinitionError(
            "discretization='exact' needs dynamics affine in states and controls; "
            "use discretization='rk4' (or 'euler') for nonlinear dynamics."
        )
    if p.size1() and ca.depends_on(f, p):
        raise ProblemDefinitionError(
            "discretization='exact' takes the matrix exponential of numbers, but these dynamics depend on the "
            "parameters; use discretization='rk4' (or 'euler'), or give the exact step yourself with "
            "discretization='discrete'."
        )
    A, B, c = affine_parts(f, x, u)
    n, m = x.size1(), u.size1()
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n], M[:n, n : n + m], M[:n, -1] = A, B, c
    E = expm(M * dt)
    Ad, Bd, cd = E[:n, :n], E[:n, n : n + m], E[:n, -1]
    return ca.mtimes(ca.DM(Ad), x) + ca.mtimes(ca.DM(Bd), u) + ca.DM(cd)
