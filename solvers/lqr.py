"""Backend ``lqr``: finite-horizon discrete LQR (Riccati) on the problem's linearization.

The analytic reference the other backends are checked against. It tracks the
time-varying reference through the affine terms of the cost, crosses phase resets inside
the horizon (terminal cost at each phase end, then the affine reset), and ignores every
inequality: control box and path constraints alike. For problems that are affine with
quadratic costs (the LIPM) it is the exact unconstrained optimum; for nonlinear problems it
is LQR around ``operating_point``.

On a nonlinear problem the linear policy can drive the model far from the linearization
(the cart-pole swing-up, from hanging down, reaches ``|x| ~ 1e288`` and then NaN within 22
steps). The plan's forward simulation therefore stops when a state is non-finite or
beyond :data:`~ocp_toolbox.lq.riccati.DIVERGED`, and the solve is reported
``Status.NUMERICAL_ERROR`` with the safe control as its plan. The same happens when the
Riccati recursion itself diverges (:class:`~ocp_toolbox.lq.riccati.RiccatiDivergenceError`).

On a time-invariant OCP (``phase_duration=None``) the receding-horizon gain is the same at
every sample. :meth:`LQRSolver.set_parameter_values` re-evaluates the cost tables and
recomputes the Riccati gains (of the solver and of its controllers, existing ones included).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ocp_toolbox.contract.capabilities import Capabilities
from ocp_toolbox.contract.controllers import Controller
from ocp_toolbox.contract.options import SolverOptions, doc
from ocp_toolbox.contract.solution import Solution, plan_violation, safe_control, safe_solution, solver_stats
from ocp_toolbox.contract.solver import Solver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.lq.riccati import DIVERGED, LQApproximation, QuadraticForm, RiccatiDivergenceError
from ocp_toolbox.model.problem import OCP
from ocp_toolbox.model.structure import AffineModel

__all__ = ["LQRSolver", "LQRController", "LQROptions", "QuadraticForm"]


@dataclass(frozen=True)
class LQROptions(SolverOptions):
    """Options of ``lqr`` (see :class:`LQRSolver`)."""

    mode: Literal["receding", "shrinking"] = doc(
        "receding",
        "Closed-loop policy of controller(): 'receding' applies the first gain of the horizon-step problem from "
        "the current phase sample; 'shrinking' the optimal policy of the rest of the current phase (one Riccati "
        "pass, the exact one-phase optimal feedback; needs phases).",
    )
    operating_point: tuple[Any, Any] | None = doc(
        None,
        "Where to linearize a nonlinear problem, a pair (x, u) of arrays; None: the origin. Irrelevant for "
        "affine dynamics with quadratic costs.",
    )

    unsupported = {
        "warm_start": "the LQR plan is computed in closed form (one Riccati pass); there is no iterate to start from.",
        "solver_options": "lqr has no underlying solver: the Riccati recursion is the toolbox's own.",
    }


class LQRSolver(Solver):
    """Finite-horizon discrete LQR with affine terms, across phase resets.

    Parameters
    ----------
    ocp : OCP
    horizon : int, optional
        Horizon in samples (default one phase).
    **options
        The fields of :class:`LQROptions`: ``mode`` (``"receding"`` or ``"shrinking"``) and
        ``operating_point``. ``mode="shrinking"`` needs phases; a time-invariant OCP takes
        ``receding`` only.

    Notes
    -----
    ``stats`` has the shared keys with ``iterations`` 0 and ``solver_status`` ``""`` (there is
    no iterative solver), ``solver_time`` the Riccati pass (cached per phase offset, see
    :meth:`prepare`), and ``violation`` that of the path constraints the plan ignores.
    """

    name = "lqr"
    description = "finite-horizon discrete LQR (Riccati) on the linearization; ignores inequalities"
    Options = LQROptions
    options: LQROptions
    # The Riccati recursion ignores every inequality; the plan and controller say so in their docs.
    capabilities = Capabilities(
        parametric_models=False,  # the model is linearised at the table's first row
        path_constraints="ignored",
        terminal_constraints="ignored",
        control_bounds="ignored",
        batch="vectorised",
    )
    logger = logging.getLogger("ocp_toolbox.solvers.lqr")

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        self.mode = self.options.mode
        if self.mode == "shrinking" and ocp.time_invariant:
            raise SolverOptionError(
                f"lqr: mode='shrinking' applies the optimal policy of the rest of the current phase, but "
                f"{ocp.name!r} is time-invariant (no phases); use mode='receding'."
            )
        point = self.options.operating_point
        if point is None:
            point = (np.zeros(ocp.nx), np.zeros(ocp.nu))
        try:
            x_op, u_op = (np.asarray(v, dtype=float) for v in point)
        except (TypeError, ValueError) as exc:
            raise SolverOptionError("lqr: operating_point must be a pair (x, u) of arrays.") from exc
        if u_op.shape != (ocp.nu,):
            raise SolverOptionError(f"lqr: operating_point u must have shape ({ocp.nu},); got {u_op.shape}.")
        self.lq = LQApproximation(ocp, x_op, u_op, who=self.name)
        self.model: AffineModel = self.lq.model
        self.reset_model: AffineModel = self.lq.reset_model
        given = (
            "the given operating_point" if self.options.operating_point is not None else "x = 0, u = 0 (the default)"
        )
        model = self.model
        #: Said with a failed solve where the operating point is the likely cause: a linearisation that is not
        #: finite there (a division by a norm that is zero), or a point where the model is not at rest (F(x, u) != x).
        self.operating_point_note = ""
        if not all(np.isfinite(a).all() for a in (model.A, model.B, model.c)):
            self.operating_point_note = (
                f" The model's linearisation at {given} has numbers that are not finite (e.g. a division by a norm "
                f"that is zero there): pass operating_point=(x, u) at a point where {ocp.name!r} is defined, e.g. "
                "its rest state and the control that holds it there."
            )
        else:
            drift = model.A @ x_op + model.B @ u_op + model.c - x_op  # F(x_op, u_op) - x_op
            if np.abs(drift).max() > 1e-9 * max(1.0, float(np.abs(x_op).max())):
                self.operating_point_note = (
                    f" The model is linearised at {given}, where it is not at rest (largest |F(x, u) - x| = "
                    f"{np.abs(drift).max():.3g}): pass operating_point=(x, u) of a rest state."
                )

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """New cost tables, Riccati caches dropped; controllers recompute their gains at their next call."""
        self.lq.set_parameter_values(table)

    # ---------------------------------------------------------------- Riccati
    def backward_pass(self, start_sample: int, horizon: int) -> tuple[np.ndarray, np.ndarray, list[QuadraticForm]]:
        """Gains ``u_j = K[j] x_j + k[j]`` and value forms of the ``horizon``-step problem.

        See :meth:`ocp_toolbox.lq.riccati.LQApproximation.backward_pass`.
        """
        return self.lq.backward_pass(start_sample, horizon)

    def value(self, x0: Any, start_sample: int = 0, noise_scale: float = 0.0) -> Any:
        """Optimal expected cost-to-go of the horizon from ``x0`` (``(nx,)`` or ``(B, nx)``).

        See :meth:`ocp_toolbox.lq.riccati.LQApproximation.value` (noise term included for ``noise_scale > 0``).
        """
        return self.lq.value(x0, start_sample, self.horizon, noise_scale)

    def _prepare(self, offsets: list[int]) -> str:
        """Run the Riccati passes of ``offsets`` now (they are cached), so no later call pays for them."""
        passes = [(i, self.horizon) for i in offsets]
        if self.mode == "shrinking":
            passes += [(i, self.ocp.N - i) for i in offsets]
        for start, horizon in passes:
            try:
                self.backward_pass(start, horizon)
            except RiccatiDivergenceError:
                continue  # that offset answers with the safe plan; nothing to cache
        return f"{len(passes)} Riccati passes"

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        ocp = self.ocp
        try:
            K, kff, _ = self.backward_pass(start_sample, self.horizon)
        except RiccatiDivergenceError as exc:
            return self._failed(
                x0, start_sample, t0, str(exc) + self.operating_point_note, {"riccati_diverged_at": exc.step}
            )
        riccati_time = time.perf_counter() - t0  # the recursion is this backend's solver (cached after prepare)
        U = np.empty((self.horizon, ocp.nu))

        def control(j: int, x: np.ndarray) -> np.ndarray:
            U[j] = K[j] @ x + kff[j]
            return U[j]

        def link(j: int, x: np.ndarray) -> np.ndarray:
            # Stop before a diverged state enters another product (K x would overflow, then give NaN).
            if not np.all(np.abs(x) <= DIVERGED):
                raise _DivergedError(j, "not finite" if not np.isfinite(x).all() else f"beyond {DIVERGED:g}")
            return x

        try:
            X, cost = ocp.rollout(x0, control, start_sample, self.horizon, self.parameter_values, link=link)
        except _DivergedError as exc:
            note = (
                f"the LQR policy diverged on the model of {ocp.name!r}: the state after step {exc.step} is {exc.what} "
                "(the linearization does not hold along the plan)"
            )
            return self._failed(x0, start_sample, t0, note, {"diverged_at": exc.step})
        stats = solver_stats(
            solver_time=riccati_time, violation=plan_violation(ocp, X, U, start_sample, self.parameter_values)
        )
        return Solution(X, U, cost, Status.SOLVED, time.perf_counter() - t0, stats, start_sample=start_sample)

    def _failed(self, x0: np.ndarray, start_sample: int, t0: float, why: str, stats: dict[str, Any]) -> Solution:
        """A ``NUMERICAL_ERROR`` solution: the safe plan (see :func:`~ocp_toolbox.contract.solution.safe_solution`)."""
        return safe_solution(self, x0, start_sample, Status.NUMERICAL_ERROR, why, stats, t0)

    def controller(self) -> LQRController:
        """Time-varying linear feedback (vectorised over a batch)."""
        return LQRController(self)


class _DivergedError(Exception):
    """The LQR plan's state left the finite range after step ``step``."""

    def __init__(self, step: int, what: str) -> None:
        super().__init__(step, what)
        self.step, self.what = step, what


class LQRController(Controller):
    """``u = K(k) x + k(k)``, gains precomputed for every phase sample (one set for a time-invariant OCP).

    A phase sample whose gains do not exist (the Riccati recursion diverged there, see
    :class:`~ocp_toolbox.lq.riccati.RiccatiDivergenceError`) gets :func:`~ocp_toolbox.safe_control`
    with ``Status.NUMERICAL_ERROR``; a state that is not finite, or beyond
    :data:`~ocp_toolbox.lq.riccati.DIVERGED`, gets it with ``Status.INVALID_INPUT``. The
    controller never returns a NaN control. After :meth:`LQRSolver.set_parameter_values`
    the gains are recomputed at the next call.
    """

    def __init__(self, solver: LQRSolver) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        self._period = self.ocp.n_offsets
        self._by_sample = self.ocp.parameter_trajectory  # gains per global sample of a reference trajectory
        self._safe = safe_control(self.ocp)
        self._solved = (Status.SOLVED,)
        self._gains()

    def _log(self) -> logging.Logger:
        return self.solver.logger

    def _gains(self) -> None:
        solver = self.solver
        self._version = solver.parameter_version
        N, nx, nu = self._period, self.ocp.nx, self.ocp.nu
        K, kff = np.zeros((N, nu, nx)), np.zeros((N, nu))
        #: Whether phase sample ``i`` has gains (``False`` where the Riccati recursion diverged).
        self.has_gains = np.ones(N, dtype=bool)
        if solver.mode == "shrinking":
            first = 0  # the first phase sample whose remaining-phase problem has gains
            while first < N:
                try:
                    Kt, kt, _ = solver.backward_pass(first, N - first)
                except RiccatiDivergenceError as exc:
                    first += exc.step + 1  # the tail after the divergence is a problem of its own
                    continue
                K[first:], kff[first:] = Kt, kt
                break
            self.has_gains[:first] = False
        else:
            for i in range(N):
                try:
                    Ki, ki, _ = solver.backward_pass(i, solver.horizon)
                except RiccatiDivergenceError:
                    self.has_gains[i] = False
                    continue
                K[i], kff[i] = Ki[0], ki[0]
        self.K, self.k = K, kff

    def __call__(self, x: Any, k: int) -> np.ndarray:
        if self._version != self.solver.parameter_version:
            self._gains()
        i = min(int(k), self._period - 1) if self._by_sample else int(k) % self._period
        xs = np.asarray(x, dtype=float)
        rows = 1 if xs.ndim == 1 else xs.shape[0]
        if not self.has_gains[i]:
            self.last_status = (Status.NUMERICAL_ERROR,) * rows
            self.log_fallback(Status.NUMERICAL_ERROR, "no Riccati gains at this phase sample", k, "; the safe control")
            return self._safe.copy() if xs.ndim == 1 else np.tile(self._safe, (rows, 1))
        # One comparison catches NaN, inf and diverged states alike, before they enter K x.
        bad = ~(np.abs(xs) <= DIVERGED).all(axis=-1)
        if not bad.any():
            self.last_status = self._solved * rows
            return xs @ self.K[i].T + self.k[i]
        # Such a state gets the documented safe control, flagged.
        bad = np.atleast_1d(bad)
        u = np.where(bad[:, None], 0.0, np.atleast_2d(xs)) @ self.K[i].T + self.k[i]
        u[bad] = self._safe
        self.last_status = tuple(Status.INVALID_INPUT if b else Status.SOLVED for b in bad)
        self.log_fallback(Status.INVALID_INPUT, "the state is not finite or diverged", k, "; the safe control")
        return u.reshape(-1) if xs.ndim == 1 else u
