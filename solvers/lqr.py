"""Backend ``lqr``: finite-horizon discrete LQR (Riccati) on the problem's linearization.

The analytic reference the other backends are checked against. It tracks the
time-varying reference through the affine terms of the cost, crosses phase resets inside
the horizon (terminal cost at each phase end, then the affine reset), and ignores every
inequality: control box and path constraints alike. For problems that are affine with
quadratic costs (the LIPM) it is the exact unconstrained optimum; for nonlinear problems it
is LQR around ``operating_point``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.errors import SolverOptionError, UnsupportedProblemError
from ocp_toolbox.problem import OCP, AffineModel
from ocp_toolbox.solver import Controller, Solution, Solver, check_options, safe_control
from ocp_toolbox.status import Status

__all__ = ["LQRSolver", "LQRController", "QuadraticForm"]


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


_OPTIONS = {"mode": "receding", "operating_point": None}


class LQRSolver(Solver):
    """Finite-horizon discrete LQR with affine terms, across phase resets.

    Parameters
    ----------
    ocp : OCP
    horizon : int, optional
        Horizon in samples (default one phase).
    mode : {"receding", "shrinking"}
        Closed-loop policy of :meth:`controller`: ``receding`` applies the first gain of the
        ``horizon``-step problem from the current phase sample; ``shrinking`` applies the
        optimal policy of the remainder of the current phase (one Riccati pass, the exact
        one-phase optimal feedback).
    operating_point : tuple (x, u), optional
        Where to linearize a nonlinear problem (default the origin); irrelevant for affine
        dynamics with quadratic costs.
    """

    name = "lqr"
    description = "finite-horizon discrete LQR (Riccati) on the linearization; ignores inequalities"

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon)
        opts = check_options(self.name, options, _OPTIONS)
        if opts["mode"] not in ("receding", "shrinking"):
            raise SolverOptionError(f"lqr: mode must be 'receding' or 'shrinking'; got {opts['mode']!r}.")
        self.mode = opts["mode"]
        point = opts["operating_point"]
        if point is None:
            point = (np.zeros(ocp.nx), np.zeros(ocp.nu))
        try:
            x_op, u_op = (np.asarray(v, dtype=float) for v in point)
        except (TypeError, ValueError) as exc:
            raise SolverOptionError("lqr: operating_point must be a pair (x, u) of arrays.") from exc
        if u_op.shape != (ocp.nu,):
            raise SolverOptionError(f"lqr: operating_point u must have shape ({ocp.nu},); got {u_op.shape}.")
        self.model: AffineModel = ocp.linearize(x_op, u_op)
        self.reset_model = ocp.linearize_reset(x_op)
        running, terminal = ocp.quadratic_expansion(x_op, u_op)
        nx = ocp.nx
        self._H = running.hessian * ocp.dt
        self._h = np.array([np.array(running.linear(ocp.parameter(i))).reshape(-1) for i in range(ocp.N + 1)]) * ocp.dt
        self._c = np.array([float(running.constant(ocp.parameter(i))) for i in range(ocp.N + 1)]) * ocp.dt
        self._terminal = [
            QuadraticForm(
                terminal.hessian,
                np.array(terminal.linear(ocp.parameter(i))).reshape(nx),
                float(terminal.constant(ocp.parameter(i))),
            )
            for i in range(ocp.N + 1)
        ]
        self._gain_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, list[QuadraticForm]]] = {}

    # ---------------------------------------------------------------- Riccati
    def backward_pass(self, start_sample: int, horizon: int) -> tuple[np.ndarray, np.ndarray, list[QuadraticForm]]:
        """Gains ``u_j = K[j] x_j + k[j]`` and value forms ``V_j`` of the ``horizon``-step problem.

        Returns
        -------
        K : ndarray, shape (H, nu, nx)
        k : ndarray, shape (H, nu)
        values : list of QuadraticForm, length H + 1
            ``values[j]`` prices the state at step ``j`` (after any reset) to the horizon's end.
        """
        key = (int(start_sample) % self.ocp.N, int(horizon))
        if key in self._gain_cache:
            return self._gain_cache[key]
        ocp, A, B, c = self.ocp, self.model.A, self.model.B, self.model.c
        S, s = self.reset_model.A, self.reset_model.c
        nx, nu, N = ocp.nx, ocp.nu, ocp.N
        layout = ocp.horizon_layout(*key)
        H = key[1]
        zero = QuadraticForm(np.zeros((nx, nx)), np.zeros(nx), 0.0)
        V = zero if layout.ends_on_phase_end else self._terminal[layout.final_sample]
        K = np.zeros((H, nu, nx))
        kff = np.zeros((H, nu))
        values: list[QuadraticForm] = [V]
        Hxx, Hux, Huu = self._H[:nx, :nx], self._H[nx:, :nx], self._H[nx:, nx:]
        for j in range(H - 1, -1, -1):
            i = int(layout.sample[j])
            if layout.phase_end[j]:
                W = self._terminal[N] + (V.compose(S, s) if j < H - 1 else V)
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
                    "lqr: the control Hessian of the Riccati recursion is not positive definite; "
                    "the problem needs a positive-definite control cost (add u^T R u with R > 0 to the running cost)."
                ) from exc
            sol = np.linalg.solve(L.T, np.linalg.solve(L, np.column_stack([Qux, qu])))
            K[j], kff[j] = -sol[:, :nx], -sol[:, nx]
            P = Qxx + Qux.T @ K[j]
            V = QuadraticForm(0.5 * (P + P.T), qx + Qux.T @ kff[j], r + 0.5 * qu @ kff[j])
            values.append(V)
        values.reverse()
        result = (K, kff, values)
        self._gain_cache[key] = result
        return result

    def value(self, x0: Any, start_sample: int = 0, noise_scale: float = 0.0) -> Any:
        """Optimal expected cost-to-go of the horizon from ``x0`` (``(nx,)`` or ``(B, nx)``).

        With ``noise_scale > 0`` the discrete noise ``Sigma * noise_scale * dW``,
        ``dW ~ N(0, dt I)``, adds ``1/2 tr(W_j Sigma Sigma^T) dt noise_scale^2`` per step,
        where ``W_j`` is the Hessian of the cost-to-go after step ``j`` (exact for linear-quadratic problems).
        """
        x0 = self.ocp.check_state(x0, batch=True)
        _, _, values = self.backward_pass(start_sample, self.horizon)
        total = values[0](x0)
        if noise_scale:
            layout = self.ocp.horizon_layout(start_sample, self.horizon)
            cov = self.ocp.diffusion @ self.ocp.diffusion.T * self.ocp.dt * float(noise_scale) ** 2
            S = self.reset_model.A
            for j in range(self.horizon):
                P_next = values[j + 1].P
                if layout.phase_end[j]:
                    P_next = self._terminal[self.ocp.N].P + (S.T @ P_next @ S if j < self.horizon - 1 else P_next)
                total = total + 0.5 * np.trace(P_next @ cov)
        return total

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        K, kff, _ = self.backward_pass(start_sample, self.horizon)
        ocp = self.ocp
        layout = ocp.horizon_layout(start_sample, self.horizon)
        X = np.empty((self.horizon + 1, ocp.nx))
        U = np.empty((self.horizon, ocp.nu))
        X[0] = x0
        for j in range(self.horizon):
            U[j] = K[j] @ X[j] + kff[j]
            nxt = np.array(ocp.step(X[j], U[j])).reshape(-1)
            if layout.phase_end[j] and j < self.horizon - 1:
                nxt = np.array(ocp.reset(nxt)).reshape(-1)
            X[j + 1] = nxt
        _, cost = ocp.plan_cost(x0, U, start_sample)
        return Solution(X, U, cost, Status.SOLVED, time.perf_counter() - t0, start_sample=start_sample)

    def controller(self) -> LQRController:
        """Time-varying linear feedback (vectorised over a batch)."""
        return LQRController(self)


class LQRController(Controller):
    """``u = K(k) x + k(k)``, gains precomputed for every phase sample."""

    def __init__(self, solver: LQRSolver) -> None:
        self.ocp = solver.ocp
        N = self.ocp.N
        if solver.mode == "shrinking":
            K, kff, _ = solver.backward_pass(0, N)
        else:
            pairs = [solver.backward_pass(i, solver.horizon) for i in range(N)]
            K = np.stack([p[0][0] for p in pairs])
            kff = np.stack([p[1][0] for p in pairs])
        self.K, self.k = K, kff
        self._solved = (Status.SOLVED,)

    def __call__(self, x: Any, k: int) -> np.ndarray:
        i = int(k) % self.ocp.N
        xs = np.asarray(x, dtype=float)
        u = xs @ self.K[i].T + self.k[i]
        bad = ~np.isfinite(xs).all(axis=-1)
        if bad.any():  # a non-finite state gets the documented safe control, flagged
            u[bad] = safe_control(self.ocp)
            rows = np.atleast_1d(bad)
            self.last_status = tuple(Status.INVALID_INPUT if b else Status.SOLVED for b in rows)
        else:
            self.last_status = self._solved * (1 if xs.ndim == 1 else xs.shape[0])
        return u
