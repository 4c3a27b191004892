"""Time-varying LQR about a trajectory: the iLQR backward pass on any OCP.

:func:`trajectory_lqr` linearizes the discrete step and expands the running and terminal
costs to second order at every sample of a state/control trajectory ``(X, U)`` of one
phase, then runs the Riccati recursion (:func:`ocp_toolbox.lq.riccati.riccati_step`) on the
deviations. The result is the affine feedback::

    u_j = K_j x_j + k_j        (= U_j + k^dev_j + K_j (x_j - X_j))

Two feedforwards: ``feedforward="newton"`` keeps the cost's gradient terms (``k^dev``), which
is what one iLQR iteration would apply: on an affine problem with convex quadratic costs the
expansions are exact, so the law is the problem's Riccati feedback whatever trajectory it
was computed about. ``feedforward="plan"`` drops them (``u_j = U_j + K_j (x_j - X_j)``): the
LQR that tracks the trajectory, right where the trajectory is already optimal for the
constrained problem (an IPOPT plan with the box binding), where the unconstrained gradient
terms would pull the controls off it. Along an unconstrained optimum the two coincide.

Inequalities are ignored, as by the Riccati recursion. Where the cost's curvature is
negative (``1 - cos(theta)`` away from upright) the state Hessian of each stage is projected
onto the positive semidefinite cone (eigenvalues clipped at zero), so that the recursion
stays well posed; this changes nothing on convex problems.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ProblemDefinitionError, UnsupportedProblemError
from ..model.problem import OCP
from .riccati import DIVERGED, QuadraticForm, RiccatiDivergenceError, diverged, riccati_step

__all__ = ["TrajectoryLQR", "trajectory_lqr"]


@dataclass(frozen=True)
class TrajectoryLQR:
    """The feedback of :func:`trajectory_lqr`.

    Attributes
    ----------
    K : ndarray, shape (H, nu, nx)
    k : ndarray, shape (H, nu)
        The affine law ``u_j = K[j] x_j + k[j]`` in absolute coordinates.
    X, U : ndarray
        The trajectory it was computed about, ``(H + 1, nx)`` and ``(H, nu)``.
    values : list of QuadraticForm
        Cost-to-go of the deviation ``x_j - X[j]`` at each step (``H + 1`` forms).
    """

    K: np.ndarray
    k: np.ndarray
    X: np.ndarray
    U: np.ndarray
    values: list[QuadraticForm]

    def control(self, j: int, x: np.ndarray) -> np.ndarray:
        """The unclipped control at step ``j`` for the state(s) ``x``."""
        return np.asarray(x, dtype=float) @ self.K[j].T + self.k[j]


def _expansion_functions(ocp: OCP) -> tuple[ca.Function, ca.Function]:
    """Per-step Jacobians and cost expansions as CasADi functions (kept in the OCP's cache)."""

    def build() -> tuple[ca.Function, ca.Function]:
        x, u, p = ocp.x, ocp.u, ocp.p
        z = ca.vertcat(x, u)
        f = ocp.step(x, u, p)
        l_rate = ocp.running_cost(x, u, p)
        Hl, gl = ca.hessian(l_rate, z)
        step = ca.Function("tvlqr_step", [x, u, p], [f, ca.jacobian(f, x), ca.jacobian(f, u), l_rate, gl, Hl])
        g = ocp.terminal_cost(x, p)
        Hg, gg = ca.hessian(g, x)
        return step, ca.Function("tvlqr_terminal", [x, p], [g, gg, Hg])

    return ocp.cached(("lq", "tvlqr_functions"), build)


def _psd(M: np.ndarray) -> np.ndarray:
    """The nearest positive semidefinite matrix (eigenvalues clipped at zero) of a symmetric ``M``."""
    M = 0.5 * (M + M.T)
    w, V = np.linalg.eigh(M)
    if w.min(initial=0.0) >= 0.0:
        return M
    return (V * np.maximum(w, 0.0)) @ V.T


def trajectory_lqr(ocp: OCP, X: Any, U: Any, feedforward: str = "newton", who: str = "trajectory_lqr") -> TrajectoryLQR:
    """The time-varying LQR of ``ocp`` about the trajectory ``(X, U)`` of its first phase.

    Parameters
    ----------
    ocp : OCP
        A problem with phases; the trajectory covers one phase from its first sample.
    X : array_like, shape (N + 1, nx)
        States at the samples ``0..N`` (e.g. an open-loop plan, or a rollout of a policy).
    U : array_like, shape (N, nu)
        Controls at the samples ``0..N-1``.
    feedforward : {"newton", "plan"}
        Keep the cost's gradient terms (one iLQR step; exact Riccati law on linear-quadratic
        problems) or track ``U`` (for a trajectory that is optimal with constraints binding).
    who : str
        Name used in error messages.

    Returns
    -------
    TrajectoryLQR

    Raises
    ------
    ProblemDefinitionError
        If the trajectory's shape does not fit the problem, or it is not finite.
    UnsupportedProblemError
        If the problem is time-invariant (no phase to cover), or the control Hessian is not
        positive definite (no ``u^T R u`` term with ``R > 0``).
    RiccatiDivergenceError
        If the recursion leaves the finite range.
    """
    if feedforward not in ("newton", "plan"):
        raise ProblemDefinitionError(f"{who}: feedforward must be 'newton' or 'plan'; got {feedforward!r}.")
    if ocp.time_invariant:
        raise UnsupportedProblemError(
            f"{who}: the problem is time-invariant (phase_duration=None), so there is no phase for the trajectory "
            "to cover; linearize about an operating point instead (ocp_toolbox.lq.riccati.LQApproximation)."
        )
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float).reshape(-1, nu) if np.ndim(U) else np.zeros((0, nu))
    if X.shape != (N + 1, nx) or U.shape != (N, nu):
        raise ProblemDefinitionError(
            f"{who}: the trajectory must be X of shape ({N + 1}, {nx}) and U of shape ({N}, {nu}) (one phase of "
            f"{ocp.name!r}); got {X.shape} and {U.shape}."
        )
    if not (np.isfinite(X).all() and np.isfinite(U).all()):
        raise ProblemDefinitionError(f"{who}: the trajectory is not finite; linearize about a finite one.")
    step, terminal = _expansion_functions(ocp)
    dt = ocp.dt
    P = ocp.parameter_values
    mapped = step.map(N)
    F, FX, FU, _, GL, HL = (np.array(v, dtype=float) for v in mapped(X[:N].T, U.T, P[:N].T))
    F = F.T  # (N, nx)
    FX = FX.reshape(nx, N, nx).transpose(1, 0, 2)  # CasADi stacks the mapped Jacobians horizontally
    FU = FU.reshape(nx, N, nu).transpose(1, 0, 2)
    GL = GL.T  # (N, nx + nu)
    HL = HL.reshape(nx + nu, N, nx + nu).transpose(1, 0, 2)
    _, gg, Hg = terminal(X[N], P[N])
    V = QuadraticForm(_psd(np.array(Hg, dtype=float)), np.array(gg, dtype=float).reshape(nx), 0.0)
    K = np.zeros((N, nu, nx))
    kdev = np.zeros((N, nu))
    values = [V]
    for j in range(N - 1, -1, -1):
        H = HL[j] * dt
        h = GL[j] * dt
        Hxx = _psd(H[:nx, :nx])
        defect = F[j] - X[j + 1]  # zero where X is a rollout of U; a shooting plan's residual otherwise
        stage = (Hxx, H[nx:, :nx], H[nx:, nx:], h[:nx], h[nx:], 0.0)
        K[j], kdev[j], V = riccati_step(V, FX[j], FU[j], defect, stage, who)
        if diverged(K[j], kdev[j], V.P):
            raise RiccatiDivergenceError(
                f"{who}: the recursion about the trajectory diverged {N - j} steps before the phase end (beyond "
                f"{DIVERGED:g}); the linearization has an unstable mode the controls cannot reach.",
                step=j,
            )
        values.append(V)
    values.reverse()
    k_abs = U - np.einsum("jux,jx->ju", K, X[:N]) + (kdev if feedforward == "newton" else 0.0)
    return TrajectoryLQR(K, k_abs, X, U, values)
