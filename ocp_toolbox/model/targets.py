"""Where a problem wants to go: the minimiser of its terminal cost, for cold-start guesses.

A solver that starts from nothing but the start state does better, on swing-up problems and
on problems with symmetric costs, from a plan that already heads for the goal: states
interpolated from ``x0`` to the minimiser of the terminal cost. A start at a stationary point of
the costs (a pendulum hanging at rest: ``1 - cos`` has zero slope there) is otherwise a
stationary point of the whole problem, where a local method can stay.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["terminal_minimizer"]


def terminal_minimizer(ocp: Any, p: np.ndarray, max_iter: int = 100, tol: float = 1e-10) -> np.ndarray | None:
    """A local minimiser of the terminal cost ``g(x, p)`` from ``x = 0``, or ``None`` if there is none to find.

    Newton's method with the Hessian's eigenvalues raised to a floor (a descent direction on a
    non-convex ``g``) and a backtracking line search; ``None`` where ``g`` does not depend on the
    state, or where the iteration does not reach a gradient below ``tol`` (relative to ``g``'s
    scale) within ``max_iter`` steps.

    Parameters
    ----------
    ocp : OCP
    p : ndarray, shape (np,)
        The parameter row the terminal cost is charged with.
    """

    def build() -> ca.Function | None:
        x = ocp.x
        g = ocp.terminal_cost_expr
        if not ca.depends_on(g, x):
            return None
        H, grad = ca.hessian(g, x)
        return ca.Function("terminal_newton", [x, ocp.p], [g, grad, H])

    fn = ocp.cached(("model", "terminal newton"), build)
    if fn is None:
        return None

    def at(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        g, grad, H = fn(x, p)
        return float(g), np.asarray(grad, dtype=float).reshape(-1), np.asarray(H, dtype=float)

    x = np.zeros(ocp.nx)
    g, grad, H = at(x)
    for _ in range(max_iter):
        if np.abs(grad).max() <= tol * max(1.0, abs(g)):
            return x if np.isfinite(x).all() else None
        w, V = np.linalg.eigh(0.5 * (H + H.T))
        w = np.maximum(np.abs(w), 1e-8 * max(1.0, np.abs(w).max()))
        step = -(V @ ((V.T @ grad) / w))
        t, g0 = 1.0, g
        while t > 1e-10:
            trial = x + t * step
            g_t = float(fn(trial, p)[0])
            if np.isfinite(g_t) and g_t <= g0 + 1e-4 * t * float(grad @ step):
                break
            t *= 0.5
        x = trial
        g, grad, H = at(x)
    return None
