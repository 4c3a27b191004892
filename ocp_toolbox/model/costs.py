"""The cost part of a problem: running cost rate and terminal cost, compiled and questioned.

:class:`Costs` holds the two cost expressions and their compiled functions, and answers the
structural questions about them: is the running cost ``q(x, p) + u^T R u`` (and its ``R``), are
the costs quadratic with constant Hessians (and their parts), what is their second-order
expansion around a point, and their least-squares split.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .least_squares import LeastSquaresSplit, split_least_squares
from .parts import ProblemPart
from .structure import QuadraticCost, refusal

__all__ = ["Costs", "costs_part"]


@dataclass(frozen=True, eq=False)
class Costs(ProblemPart):
    """The running cost rate ``l(x, u, p)`` and the terminal cost ``g(x, p)``, and their compiled functions.

    Attributes
    ----------
    running_cost_expr, terminal_cost_expr : casadi.SX
    running_cost : casadi.Function
        ``(x, u, p) -> l``.
    stage_cost : casadi.Function
        ``(x, u, p) -> dt * l``.
    terminal_cost : casadi.Function
        ``(x, p) -> g``.
    """

    running_cost_expr: ca.SX
    terminal_cost_expr: ca.SX
    running_cost: ca.Function
    stage_cost: ca.Function
    terminal_cost: ca.Function

    def control_cost_matrix(self, who: str) -> np.ndarray:
        """``R`` of a running cost ``q(x, p) + u^T R u`` with ``R`` positive definite; refused otherwise."""
        nu = self.u.size1()
        lu = ca.gradient(self.running_cost_expr, self.u)
        H = ca.jacobian(lu, self.u)
        zero_u = ca.substitute(lu, self.u, ca.DM.zeros(nu))
        if ca.depends_on(H, ca.vertcat(self.x, self.u, self.p)) or ca.depends_on(
            ca.vertcat(zero_u, ca.SX(1)), ca.vertcat(self.x, self.p)
        ):
            raise refusal(
                who,
                "separable_control_cost",
                f"the running cost of {self.name!r} is not quadratic in u, has x-u cross terms or a curvature in u "
                "that depends on the state",
            )
        linear = np.array(ca.evalf(zero_u), dtype=float).reshape(-1)
        if np.abs(linear).max(initial=0.0) > 0:
            detail = f"the running cost of {self.name!r} has a linear term in u"
            raise refusal(who, "separable_control_cost", detail)
        R = 0.5 * np.array(ca.evalf(H), dtype=float).reshape(nu, nu)
        if nu and np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
            raise refusal(
                who,
                "separable_control_cost",
                f"the running cost of {self.name!r} has R with eigenvalues {np.linalg.eigvalsh(R)}",
                "add a strictly positive u^T R u term",
            )
        return R

    def quadratic(self, terminal: bool, who: str, psd: bool) -> QuadraticCost:
        """The running cost rate in ``z = [x; u]`` (or, with ``terminal``, the terminal cost in ``x``) as a quadratic.

        Refused where the Hessian is not constant (or, with ``psd``, not positive semi-definite).
        """
        if terminal:
            expr, z, what = self.terminal_cost_expr, self.x, "terminal cost"
        else:
            expr, z, what = self.running_cost_expr, ca.vertcat(self.x, self.u), "running cost"
        grad = ca.gradient(expr, z)
        H = ca.jacobian(grad, z)
        if ca.depends_on(H, ca.vertcat(z, self.p)):
            raise refusal(
                who,
                "quadratic_costs",
                f"the {what} of {self.name!r} is not quadratic (or its curvature depends on parameters)",
            )
        hessian = np.array(ca.evalf(H), dtype=float).reshape(z.size1(), z.size1())
        hessian = 0.5 * (hessian + hessian.T)
        if psd and z.size1() and np.linalg.eigvalsh(hessian).min() < -1e-10 * max(1.0, np.abs(hessian).max()):
            raise refusal(
                who,
                "convex_costs",
                f"the {what} of {self.name!r} has Hessian eigenvalues down to {np.linalg.eigvalsh(hessian).min():.3g}",
            )
        zero = ca.DM.zeros(z.size1())
        linear = ca.Function("h", [self.p], [ca.substitute(grad, z, zero)], ["p"], ["h"])
        constant = ca.Function("c0", [self.p], [ca.substitute(expr, z, zero)], ["p"], ["c0"])
        return QuadraticCost(hessian, linear, constant)

    def quadratic_pair(self, psd: bool, who: str = "this backend") -> tuple[QuadraticCost, QuadraticCost]:
        """Running and terminal cost as quadratics (:meth:`quadratic`), or the refusal of the first that is not."""
        return self.quadratic(False, who, psd), self.quadratic(True, who, psd)

    def expansion(self, xs: np.ndarray, us: np.ndarray, p0: np.ndarray) -> tuple[QuadraticCost, QuadraticCost]:
        """Second-order expansions of both costs around checked ``(xs, us)``, Hessians taken at parameters ``p0``."""
        p = self.p

        def expand(expr: ca.SX, z: ca.SX, zbar: np.ndarray) -> QuadraticCost:
            grad = ca.gradient(expr, z)
            Hfun = ca.Function("H", [z, p], [ca.jacobian(grad, z), grad, expr])
            Hv, gv, ev = Hfun(ca.DM(zbar), p)
            lin = gv - ca.mtimes(Hv, ca.DM(zbar))
            const = ev - ca.dot(gv, ca.DM(zbar)) + 0.5 * ca.dot(ca.DM(zbar), ca.mtimes(Hv, ca.DM(zbar)))
            hess = ca.Function("H", [p], [Hv])(p0) if p.size1() else ca.evalf(Hv)
            hess = np.array(hess, dtype=float).reshape(z.size1(), z.size1())
            return QuadraticCost(0.5 * (hess + hess.T), ca.Function("h", [p], [lin]), ca.Function("c0", [p], [const]))

        z = ca.vertcat(self.x, self.u)
        return (
            expand(self.running_cost_expr, z, np.concatenate([xs, us])),
            expand(self.terminal_cost_expr, self.x, xs),
        )

    def least_squares(self) -> tuple[LeastSquaresSplit, LeastSquaresSplit]:
        """The running cost's least-squares split in ``[x; u]`` and the terminal cost's in ``x`` (computed)."""
        running = split_least_squares(self.running_cost_expr, ca.vertcat(self.x, self.u))
        return running, split_least_squares(self.terminal_cost_expr, self.x)


def costs_part(name: str, x: ca.SX, u: ca.SX, p: ca.SX, running: ca.SX, terminal: ca.SX, dt: float) -> Costs:
    """Compile the checked cost expressions of a problem into :class:`Costs`."""
    return Costs(
        name=name,
        x=x,
        u=u,
        p=p,
        running_cost_expr=running,
        terminal_cost_expr=terminal,
        running_cost=ca.Function("l", [x, u, p], [running], ["x", "u", "p"], ["l"]),
        stage_cost=ca.Function("stage_cost", [x, u, p], [dt * running], ["x", "u", "p"], ["cost"]),
        terminal_cost=ca.Function("g", [x, p], [terminal], ["x", "p"], ["g"]),
    )
