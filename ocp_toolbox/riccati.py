"""Finite-horizon discrete Riccati recursion on an OCP's linear-quadratic approximation.

Shared by the ``lqr`` backend (the analytic reference) and by backends that start from
the linear-quadratic solution (``fbsde`` initialises its affine head with these gains).
It tracks the time-varying reference through the affine terms of the cost, crosses phase
resets inside the horizon (terminal cost at each phase end, then the affine reset), and
ignores every inequality. For problems that are affine with quadratic costs (the LIPM) it
is the exact unconstrained optimum; for nonlinear problems it is LQR around an operating point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import UnsupportedProblemError
from .problem import OCP, AffineModel

__all__ = ["QuadraticForm", "LQApproximation", "RiccatiDivergenceError", "DIVERGED"]

#: Magnitude beyond which a number of the recursion (or of a state simulated under its policy) is taken
#: as diverged. Far above any meaningful gain, cost or state, and far enough below the float range that
#: the products formed from such numbers (``A^T P A``, ``K x``, ``x^T Q x``) cannot overflow.
DIVERGED = 1e100


class RiccatiDivergenceError(UnsupportedProblemError):
    """The Riccati recursion diverged: its gains or value forms left the finite range (:data:`DIVERGED`).

    This happens over long horizons when the linearization has an unstable mode that the controls
    cannot reach. ``step`` is the horizon step at which the recursion stopped.
    """

    def __init__(self, message: str, step: int) -> None:
        super().__init__(message)
        self.step = step


def _diverged(*arrays: Any) -> bool:
    """Whether any entry is non-finite or beyond :data:`DIVERGED` in magnitude."""
    return any(not np.all(np.abs(np.asarray(a, dtype=float)) <= DIVERGED) for a in arrays)


@dataclass
class QuadraticForm:
    """``1/2 x^T P x + q^T x + r``."""

    P: np.ndarray
    q: np.ndarray
    r: float

    def __call__(self, x: np.ndarray) -> Any:
        return 0.5 * np.einsum("...i,ij,...j->...", x, self.P, x) + x @ self.q + self.r

    def __add__(self, other: QuadraticForm) -> QuadraticForm:
        return QuadraticForm(self.P + other.P, self.q + other.q, self.r + other.r)

    def compose(self, M: np.ndarray, m: np.ndarray) -> QuadraticForm:
        """The form of ``y -> self(M y + m)``."""
        Pm = self.P @ m
        return QuadraticForm(M.T @ self.P @ M, M.T @ (Pm + self.q), self.r + 0.5 * m @ Pm + self.q @ m)


class LQApproximation:
    """The OCP's discrete step, reset and costs to first and second order around ``(x_op, u_op)``.

    Parameters
    ----------
    ocp : OCP
    x_op, u_op : array_like, optional
        Operating point of the linearization (default the origin); irrelevant for affine
        dynamics with quadratic costs, where the approximation is exact.
    who : str
        Name used in error messages.
    """

    def __init__(self, ocp: OCP, x_op: Any = None, u_op: Any = None, who: str = "the Riccati recursion") -> None:
        self.ocp = ocp
        self.who = who
        x_op = np.zeros(ocp.nx) if x_op is None else np.asarray(x_op, dtype=float)
        u_op = np.zeros(ocp.nu) if u_op is None else np.asarray(u_op, dtype=float)
        self.model: AffineModel = ocp.linearize(x_op, u_op)
        self.reset_model: AffineModel = ocp.linearize_reset(x_op)
        running, terminal = ocp.quadratic_expansion(x_op, u_op)
        nx, N, dt = ocp.nx, ocp.N, ocp.dt
        self._H = running.hessian * dt
        self._h = np.array([np.array(running.linear(ocp.parameter(i))).reshape(-1) for i in range(N + 1)]) * dt
        self._c = np.array([float(running.constant(ocp.parameter(i))) for i in range(N + 1)]) * dt
        self.terminal = [
            QuadraticForm(
                terminal.hessian,
                np.array(terminal.linear(ocp.parameter(i))).reshape(nx),
                float(terminal.constant(ocp.parameter(i))),
            )
            for i in range(N + 1)
        ]
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, list[QuadraticForm]]] = {}

    def backward_pass(self, start_sample: int, horizon: int) -> tuple[np.ndarray, np.ndarray, list[QuadraticForm]]:
        """Gains ``u_j = K[j] x_j + k[j]`` and value forms ``V_j`` of the ``horizon``-step problem.

        Returns
        -------
        K : ndarray, shape (H, nu, nx)
        k : ndarray, shape (H, nu)
        values : list of QuadraticForm, length H + 1
            ``values[j]`` prices the state at step ``j`` (after any reset) to the horizon's end.

        Raises
        ------
        UnsupportedProblemError
            If the control Hessian of the recursion is not positive definite.
        RiccatiDivergenceError
            If the gains or value forms leave the finite range (:data:`DIVERGED`); the recursion stops
            there, before any product with such numbers is formed.
        """
        key = (int(start_sample) % self.ocp.N, int(horizon))
        if key in self._cache:
            return self._cache[key]
        ocp, A, B, c = self.ocp, self.model.A, self.model.B, self.model.c
        S, s = self.reset_model.A, self.reset_model.c
        nx, nu, N = ocp.nx, ocp.nu, ocp.N
        layout = ocp.horizon_layout(*key)
        H = key[1]
        zero = QuadraticForm(np.zeros((nx, nx)), np.zeros(nx), 0.0)
        V = zero if layout.ends_on_phase_end else self.terminal[layout.final_sample]
        K = np.zeros((H, nu, nx))
        kff = np.zeros((H, nu))
        values: list[QuadraticForm] = [V]
        Hxx, Hux, Huu = self._H[:nx, :nx], self._H[nx:, :nx], self._H[nx:, nx:]
        for j in range(H - 1, -1, -1):
            i = int(layout.sample[j])
            if layout.phase_end[j]:
                W = self.terminal[N] + (V.compose(S, s) if j < H - 1 else V)
            else:
                W = V
            Pc = W.P @ c + W.q
            Qxx = Hxx + A.T @ W.P @ A
            Qux = Hux + B.T @ W.P @ A
            Quu = Huu + B.T @ W.P @ B
            qx = self._h[i, :nx] + A.T @ Pc
            qu = self._h[i, nx:] + B.T @ Pc
            r = self._c[i] + W.r + 0.5 * c @ W.P @ c + W.q @ c
            try:
                L = np.linalg.cholesky(0.5 * (Quu + Quu.T))
            except np.linalg.LinAlgError as exc:
                raise UnsupportedProblemError(
                    f"{self.who}: the control Hessian of the Riccati recursion is not positive definite; "
                    "the problem needs a positive-definite control cost (add u^T R u with R > 0 to the running cost)."
                ) from exc
            sol = np.linalg.solve(L.T, np.linalg.solve(L, np.column_stack([Qux, qu])))
            K[j], kff[j] = -sol[:, :nx], -sol[:, nx]
            P = Qxx + Qux.T @ K[j]
            V = QuadraticForm(0.5 * (P + P.T), qx + Qux.T @ kff[j], r + 0.5 * qu @ kff[j])
            if _diverged(K[j], kff[j], V.P, V.q, V.r):
                raise RiccatiDivergenceError(
                    f"{self.who}: the Riccati recursion diverged {H - j} steps before the end of the "
                    f"{H}-step horizon from phase sample {key[0]} (gains or cost-to-go beyond {DIVERGED:g}); "
                    "the linearization has an unstable mode the controls cannot reach. Shorten the horizon "
                    "or use 'ipopt-ms'.",
                    step=j,
                )
            values.append(V)
        values.reverse()
        result = (K, kff, values)
        self._cache[key] = result
        return result

    def value(self, x0: Any, start_sample: int, horizon: int, noise_scale: float = 0.0) -> Any:
        """Optimal expected cost-to-go of the ``horizon``-step problem from ``x0`` (``(nx,)`` or ``(B, nx)``).

        With ``noise_scale > 0`` the discrete noise ``Sigma * noise_scale * dW``,
        ``dW ~ N(0, dt I)``, adds ``1/2 tr(W_j Sigma Sigma^T) dt noise_scale^2`` per step,
        where ``W_j`` is the Hessian of the cost-to-go after step ``j`` (exact for linear-quadratic problems).
        """
        ocp = self.ocp
        x0 = ocp.check_state(x0, batch=True)
        _, _, values = self.backward_pass(start_sample, horizon)
        total = values[0](x0)
        if noise_scale:
            layout = ocp.horizon_layout(start_sample, horizon)
            cov = ocp.diffusion @ ocp.diffusion.T * ocp.dt * float(noise_scale) ** 2
            S = self.reset_model.A
            for j in range(horizon):
                P_next = values[j + 1].P
                if layout.phase_end[j]:
                    P_next = self.terminal[ocp.N].P + (S.T @ P_next @ S if j < horizon - 1 else P_next)
                total = total + 0.5 * np.trace(P_next @ cov)
        return total
