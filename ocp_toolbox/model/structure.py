"""The structural questions backends ask of an :class:`~ocp_toolbox.model.problem.OCP`, answered with CasADi.

Is the discrete step affine (and with which matrices)? Is the reset affine? Are the
dynamics control-affine, ``xdot = f(x) + G(x) u``? Is the running cost ``q(x, p) + u^T R u``?
Are the costs quadratic (constant Hessian), and what are their parts? What are the
first-order model of the step and the reset, and the second-order expansion of the costs,
around a point? Each question that a backend needs answered yes raises
:class:`~ocp_toolbox.errors.UnsupportedProblemError` when the answer is no, naming the backend
(``who``) and what to use instead.

The functions take the OCP as their first argument; :class:`~ocp_toolbox.model.problem.OCP` offers
each of them as a method of the same name (``ocp.affine_dynamics(who)``), which is how
backends call them. :class:`AffineModel` and :class:`QuadraticCost` are the forms of the answers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from ..errors import UnsupportedProblemError

if TYPE_CHECKING:  # pragma: no cover - only for the annotations
    from .problem import OCP

__all__ = [
    "AffineModel",
    "QuadraticCost",
    "is_affine",
    "affine_parts",
    "has_affine_dynamics",
    "has_affine_reset",
    "affine_dynamics",
    "linearize",
    "affine_reset",
    "linearize_reset",
    "control_affine",
    "control_cost_matrix",
    "quadratic_running_cost",
    "quadratic_terminal_cost",
    "quadratic_expansion",
]


@dataclass(frozen=True)
class AffineModel:
    """Affine map ``x+ = A x + B u + c`` (``B`` is ``(nx, 0)`` for a reset map)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class QuadraticCost:
    """A cost ``1/2 z^T H z + h(p)^T z + c0(p)`` in ``z`` (``[x; u]`` or ``x``).

    ``hessian`` is constant; ``linear`` and ``constant`` are CasADi functions of the
    parameter vector ``p``.
    """

    hessian: np.ndarray
    linear: ca.Function
    constant: ca.Function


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


def has_affine_dynamics(ocp: OCP) -> bool:
    """Whether the discrete step is affine in ``(x, u)``."""
    return is_affine(ocp.step(ocp.x, ocp.u), ca.vertcat(ocp.x, ocp.u))


def has_affine_reset(ocp: OCP) -> bool:
    """Whether the reset map is affine in ``x``."""
    return is_affine(ocp.reset_expr, ocp.x)


def affine_dynamics(ocp: OCP, who: str = "this backend") -> AffineModel:
    """Matrices of the discrete step ``x+ = A x + B u + c``.

    Raises
    ------
    UnsupportedProblemError
        If the discrete step is not affine.
    """
    step = ocp.step(ocp.x, ocp.u)
    if not is_affine(step, ca.vertcat(ocp.x, ocp.u)):
        raise UnsupportedProblemError(
            f"{who} needs linear (affine) dynamics, but the dynamics of {ocp.name!r} are nonlinear; "
            "use a nonlinear backend such as 'ipopt-ms', or linearize the problem."
        )
    return AffineModel(*affine_parts(step, ocp.x, ocp.u))


def linearize(ocp: OCP, x: Any, u: Any) -> AffineModel:
    """First-order model of the discrete step around ``(x, u)``: ``x+ ~ A x + B u + c``."""
    x = ocp.check_state(x, "linearization state")
    u = np.asarray(u, dtype=float).reshape(ocp.nu)
    z = ca.vertcat(ocp.x, ocp.u)
    step = ocp.step(ocp.x, ocp.u)
    J = ca.Function("J", [ocp.x, ocp.u], [ca.jacobian(step, z), step])
    jac, val = J(x, u)
    jac = np.array(jac, dtype=float).reshape(ocp.nx, ocp.nx + ocp.nu)
    A, B = jac[:, : ocp.nx], jac[:, ocp.nx :]
    return AffineModel(A, B, np.array(val, dtype=float).reshape(-1) - A @ x - B @ u)


def affine_reset(ocp: OCP, who: str = "this backend") -> AffineModel:
    """The reset as ``x+ = S x + s``, returned as ``AffineModel(S, B=(nx, 0), s)``.

    Raises
    ------
    UnsupportedProblemError
        If the reset map is not affine.
    """
    if not has_affine_reset(ocp):
        raise UnsupportedProblemError(
            f"{who} needs an affine reset map, but the reset of {ocp.name!r} is nonlinear; "
            "use 'ipopt-ms', or give the reset as (S, s)."
        )
    return linearize_reset(ocp, np.zeros(ocp.nx))


def linearize_reset(ocp: OCP, x: Any) -> AffineModel:
    """First-order model of the reset around ``x``: ``x+ ~ S x + s`` (exact for affine resets)."""
    x = ocp.check_state(x, "linearization state")
    J = ca.Function("J", [ocp.x], [ca.jacobian(ocp.reset_expr, ocp.x), ocp.reset_expr])
    jac, val = J(x)
    S = np.array(jac, dtype=float).reshape(ocp.nx, ocp.nx)
    return AffineModel(S, np.zeros((ocp.nx, 0)), np.array(val, dtype=float).reshape(-1) - S @ x)


def control_affine(ocp: OCP, who: str = "this backend") -> tuple[ca.Function, ca.Function]:
    """Continuous dynamics as ``xdot = f(x) + G(x) u``; returns CasADi functions ``f(x)`` and ``G(x)``.

    Raises
    ------
    UnsupportedProblemError
        If the dynamics are nonlinear in the controls.
    """
    f = ocp.dynamics_expr
    G = ca.jacobian(f, ocp.u)
    if ca.depends_on(G, ocp.u):
        raise UnsupportedProblemError(
            f"{who} needs control-affine dynamics xdot = f(x) + G(x) u, but the dynamics of {ocp.name!r} "
            "are nonlinear in the controls; use 'ipopt-ms'."
        )
    drift = ca.substitute(f, ocp.u, ca.DM.zeros(ocp.nu))
    return (
        ca.Function("drift", [ocp.x], [drift], ["x"], ["f"]),
        ca.Function("G", [ocp.x], [G], ["x"], ["G"]),
    )


def control_cost_matrix(ocp: OCP, who: str = "this backend") -> np.ndarray:
    """``R`` such that the running cost is ``q(x, p) + u^T R u``, ``R`` symmetric positive definite.

    Raises
    ------
    UnsupportedProblemError
        If the running cost has another form (x-u cross terms, a linear term in ``u``, a
        curvature in ``u`` that depends on the state) or ``R`` is not positive definite.
    """
    lu = ca.gradient(ocp.running_cost_expr, ocp.u)
    H = ca.jacobian(lu, ocp.u)
    zero_u = ca.substitute(lu, ocp.u, ca.DM.zeros(ocp.nu))
    if ca.depends_on(H, ca.vertcat(ocp.x, ocp.u, ocp.p)) or ca.depends_on(
        ca.vertcat(zero_u, ca.SX(1)), ca.vertcat(ocp.x, ocp.p)
    ):
        raise UnsupportedProblemError(
            f"{who} needs a running cost of the form q(x, p) + u^T R u (quadratic in u, no x-u cross terms, "
            f"no linear term in u), which {ocp.name!r} does not have."
        )
    linear = np.array(ca.evalf(zero_u), dtype=float).reshape(-1)
    if np.abs(linear).max(initial=0.0) > 0:
        raise UnsupportedProblemError(
            f"{who} needs a running cost q(x, p) + u^T R u without a linear term in u; {ocp.name!r} has one."
        )
    R = 0.5 * np.array(ca.evalf(H), dtype=float).reshape(ocp.nu, ocp.nu)
    if ocp.nu and np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
        raise UnsupportedProblemError(
            f"{who} needs a positive-definite control weight R; the running cost of {ocp.name!r} has "
            f"R with eigenvalues {np.linalg.eigvalsh(R)}. Add a strictly positive u^T R u term."
        )
    return R


def _quadratic(ocp: OCP, expr: ca.SX, z: ca.SX, what: str, who: str, psd: bool) -> QuadraticCost:
    grad = ca.gradient(expr, z)
    H = ca.jacobian(grad, z)
    if ca.depends_on(H, ca.vertcat(z, ocp.p)):
        raise UnsupportedProblemError(
            f"{who} needs a quadratic {what} with a constant Hessian; the {what} of {ocp.name!r} is not "
            "quadratic (or its curvature depends on parameters). Use 'ipopt-ms'."
        )
    hessian = np.array(ca.evalf(H), dtype=float).reshape(z.size1(), z.size1())
    hessian = 0.5 * (hessian + hessian.T)
    if psd and z.size1() and np.linalg.eigvalsh(hessian).min() < -1e-10 * max(1.0, np.abs(hessian).max()):
        raise UnsupportedProblemError(
            f"{who} needs a convex {what} (positive semi-definite Hessian); the {what} of {ocp.name!r} has "
            f"Hessian eigenvalues down to {np.linalg.eigvalsh(hessian).min():.3g}."
        )
    zero = ca.DM.zeros(z.size1())
    linear = ca.Function("h", [ocp.p], [ca.substitute(grad, z, zero)], ["p"], ["h"])
    constant = ca.Function("c0", [ocp.p], [ca.substitute(expr, z, zero)], ["p"], ["c0"])
    return QuadraticCost(hessian, linear, constant)


def quadratic_running_cost(ocp: OCP, who: str = "this backend", psd: bool = True) -> QuadraticCost:
    """The running cost *rate* as ``1/2 z^T H z + h(p)^T z + c0(p)`` with ``z = [x; u]``.

    Raises
    ------
    UnsupportedProblemError
        If it is not quadratic with a constant Hessian (or, with ``psd``, not convex).
    """
    return _quadratic(ocp, ocp.running_cost_expr, ca.vertcat(ocp.x, ocp.u), "running cost", who, psd)


def quadratic_terminal_cost(ocp: OCP, who: str = "this backend", psd: bool = True) -> QuadraticCost:
    """The terminal cost as ``1/2 x^T H x + h(p)^T x + c0(p)``.

    Raises
    ------
    UnsupportedProblemError
        If it is not quadratic with a constant Hessian (or, with ``psd``, not convex).
    """
    return _quadratic(ocp, ocp.terminal_cost_expr, ocp.x, "terminal cost", who, psd)


def quadratic_expansion(ocp: OCP, x: Any, u: Any, parameter_values: Any = None) -> tuple[QuadraticCost, QuadraticCost]:
    """Second-order Taylor expansions of running and terminal cost around ``(x, u)``, in absolute coordinates.

    Exact for quadratic costs. Returned in the same form as :func:`quadratic_running_cost`;
    a Hessian that depends on the parameters is taken at the first row of
    ``parameter_values`` (default :attr:`OCP.parameter_values`).
    """
    table = ocp.check_parameter_values(parameter_values)
    xs = ocp.check_state(x, "expansion state")
    us = np.asarray(u, dtype=float).reshape(ocp.nu)

    def expand(expr: ca.SX, z: ca.SX, zbar: np.ndarray) -> QuadraticCost:
        grad = ca.gradient(expr, z)
        H = ca.jacobian(grad, z)
        Hfun = ca.Function("H", [z, ocp.p], [H, grad, expr])

        def parts(p: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
            Hv, gv, ev = Hfun(ca.DM(zbar), p)
            lin = gv - ca.mtimes(Hv, ca.DM(zbar))
            const = ev - ca.dot(gv, ca.DM(zbar)) + 0.5 * ca.dot(ca.DM(zbar), ca.mtimes(Hv, ca.DM(zbar)))
            return Hv, lin, const

        p = ocp.p
        Hv, lin, const = parts(p)
        hess = ca.Function("H", [p], [Hv])(table[0]) if ocp.np else ca.evalf(Hv)
        hess = np.array(hess, dtype=float).reshape(z.size1(), z.size1())
        return QuadraticCost(0.5 * (hess + hess.T), ca.Function("h", [p], [lin]), ca.Function("c0", [p], [const]))

    z = ca.vertcat(ocp.x, ocp.u)
    return (
        expand(ocp.running_cost_expr, z, np.concatenate([xs, us])),
        expand(ocp.terminal_cost_expr, ocp.x, xs),
    )
