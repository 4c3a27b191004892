"""Finite-horizon discrete Riccati recursion on an OCP's linear-quadratic approximation.

Shared by the ``lqr`` backend (the analytic reference) and by backends that start from
the linear-quadratic solution (``fbsde`` initialises its affine head with these gains).
It tracks the time-varying reference through the affine terms of the cost, crosses phase
resets inside the horizon (the horizon rule of :class:`~ocp_toolbox.model.layout.HorizonLayout`,
read backwards: terminal cost at each phase end, then the affine reset), and ignores every
inequality. For problems that are affine with quadratic costs (the LIPM) it
is the exact unconstrained optimum; for nonlinear problems it is LQR around an operating point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import UnsupportedProblemError
from ..model.problem import OCP
from ..model.structure import AffineModel
from .tables import expansion_data

__all__ = ["QuadraticForm", "LQApproximation", "RiccatiDivergenceError", "DIVERGED", "diverged", "riccati_step"]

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


def diverged(*arrays: Any) -> bool:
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


def riccati_step(
    W: QuadraticForm,
    A: np.ndarray,
    B: np.ndarray,
    c: np.ndarray,
    stage: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float],
    who: str,
) -> tuple[np.ndarray, np.ndarray, QuadraticForm]:
    """One step of the discrete Riccati recursion: ``(K, k, V)`` from the cost-to-go ``W`` after the step.

    The step is ``x+ = A x + B u + c`` and the stage cost
    ``1/2 [x; u]^T [[Hxx, Hux^T], [Hux, Huu]] [x; u] + hx^T x + hu^T u + r0`` with
    ``stage = (Hxx, Hux, Huu, hx, hu, r0)`` (already times ``dt``). Returns the minimising
    affine law ``u = K x + k`` and the cost-to-go ``V`` before the step. Shared by
    :class:`LQApproximation` (one operating point) and :func:`ocp_toolbox.lq.tvlqr.trajectory_lqr`
    (a linearization per step).

    Raises
    ------
    UnsupportedProblemError
        If the control Hessian ``Huu + B^T W.P B`` is not positive definite.
    """
    Hxx, Hux, Huu, hx, hu, r0 = stage
    Pc = W.P @ c + W.q
    Qxx = Hxx + A.T @ W.P @ A
    Qux = Hux + B.T @ W.P @ A
    Quu = Huu + B.T @ W.P @ B
    qx = hx + A.T @ Pc
    qu = hu + B.T @ Pc
    r = r0 + W.r + 0.5 * c @ W.P @ c + W.q @ c
    try:
        L = np.linalg.cholesky(0.5 * (Quu + Quu.T))
    except np.linalg.LinAlgError as exc:
        raise UnsupportedProblemError(
            f"{who}: the control Hessian of the Riccati recursion is not positive definite; "
            "the problem needs a positive-definite control cost (add u^T R u with R > 0 to the running cost)."
        ) from exc
    sol = np.linalg.solve(L.T, np.linalg.solve(L, np.column_stack([Qux, qu])))
    K, k = -sol[:, :-1], -sol[:, -1]
    P = Qxx + Qux.T @ K
    return K, k, QuadraticForm(0.5 * (P + P.T), qx + Qux.T @ k, r + 0.5 * qu @ k)


class LQApproximation:
    """The OCP's discrete step, reset and costs to first and second order around ``(x_op, u_op)``.

    The numbers come from :func:`ocp_toolbox.lq.tables.expansion_data` (cached on the OCP); the
    recursion reads the horizon rule from :meth:`OCP.horizon_layout`, in reverse.

    Parameters
    ----------
    ocp : OCP
    x_op, u_op : array_like, optional
        Operating point of the linearization (default the origin); irrelevant for affine
        dynamics with quadratic costs, where the approximation is exact.
    who : str
        Name used in error messages.
    parameter_values : array_like, optional
        Parameter table of the costs (default the OCP's own); see :meth:`set_parameter_values`.
    """

    def __init__(
        self,
        ocp: OCP,
        x_op: Any = None,
        u_op: Any = None,
        who: str = "the Riccati recursion",
        parameter_values: Any = None,
    ) -> None:
        self.ocp = ocp
        self.who = who
        self._x_op = np.zeros(ocp.nx) if x_op is None else np.asarray(x_op, dtype=float)
        self._u_op = np.zeros(ocp.nu) if u_op is None else np.asarray(u_op, dtype=float)
        self.set_parameter_values(parameter_values)

    def set_parameter_values(self, parameter_values: Any = None) -> None:
        """Use another parameter table (default the OCP's own): the cost tables are re-evaluated, the gains dropped."""
        ocp = self.ocp
        data = expansion_data(ocp, self._x_op, self._u_op, parameter_values)
        self.data = data
        self.model: AffineModel = data.dynamics
        self.reset_model: AffineModel = data.reset
        dt = ocp.dt
        self._H = data.running.hessian * dt
        self._h = data.running_linear * dt
        self._c = data.running_constant * dt
        self.terminal = [
            QuadraticForm(data.terminal.hessian, data.terminal_linear[i], float(data.terminal_constant[i]))
            for i in range(data.parameter_values.shape[0])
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
        key = (self.ocp.horizon_offset(start_sample), int(horizon))
        if key in self._cache:
            return self._cache[key]
        ocp, A, B, c = self.ocp, self.model.A, self.model.B, self.model.c
        S, s = self.reset_model.A, self.reset_model.c
        nx, nu = ocp.nx, ocp.nu
        layout = ocp.horizon_layout(*key)
        H = key[1]
        zero = QuadraticForm(np.zeros((nx, nx)), np.zeros(nx), 0.0)
        V = self.terminal[layout.final_row] if layout.final_row >= 0 else zero
        K = np.zeros((H, nu, nx))
        kff = np.zeros((H, nu))
        values: list[QuadraticForm] = [V]
        Hxx, Hux, Huu = self._H[:nx, :nx], self._H[nx:, :nx], self._H[nx:, nx:]
        for j in range(H - 1, -1, -1):
            i = int(layout.stage_row[j])
            # The rule in reverse: the reset after step j, then the terminal cost charged before it.
            W = V.compose(S, s) if layout.reset[j] else V
            if layout.terminal_row[j] >= 0:
                W = self.terminal[int(layout.terminal_row[j])] + W
            stage = (Hxx, Hux, Huu, self._h[i, :nx], self._h[i, nx:], self._c[i])
            K[j], kff[j], V = riccati_step(W, A, B, c, stage, self.who)
            if diverged(K[j], kff[j], V.P, V.q, V.r):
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
                if layout.reset[j]:
                    P_next = S.T @ P_next @ S
                if layout.terminal_row[j] >= 0:
                    P_next = self.terminal[int(layout.terminal_row[j])].P + P_next
                total = total + 0.5 * np.trace(P_next @ cov)
        return total
