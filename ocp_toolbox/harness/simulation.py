"""One closed-loop simulator for every backend.

:func:`simulate` drives any :class:`~ocp_toolbox.contract.controllers.Controller` through
phases of an OCP: the OCP's own discrete model plus Euler-Maruyama noise from its diffusion, the
reset map at each phase end, one start state or a batch. The noise of rollout ``b`` comes from
``(seed, b)`` alone, so two controllers simulated with the same seed face the same draws,
and the first rollouts of a large batch are those of a small one.

A time-invariant OCP (``phase_duration=None``) has no phases: ``n_phases`` then counts
blocks of its default horizon (``ocp.N`` samples each) with no reset between them, and the
``phase_*`` fields of the :class:`Trajectory` describe those blocks.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..contract.controllers import Controller
from ..contract.status import Status
from ..errors import InvalidInputError
from ..model.pricing import map_rows
from ..model.problem import OCP
from ..progress import ProgressOption, progress_bar

__all__ = ["Trajectory", "simulate", "draw_noise"]

_USABLE_CODES = np.array([s.code for s in Status if s.success])


@dataclass
class Trajectory:
    """Batched closed-loop rollouts (``B`` rollouts, ``P`` phases of ``N`` samples, ``K = P N``).

    For a time-invariant OCP the "phases" are blocks of its default horizon (``N`` samples):
    nothing is reset between them (``phase_end[:, p]`` equals ``phase_start[:, p + 1]``,
    ``frame_offset`` stays zero).

    Attributes
    ----------
    x : ndarray, shape (B, K + 1, nx)
        States in the problem's frame: ``x[:, k]`` is in the frame of phase ``k // N``
        (after the reset at phase starts, so ``x[:, K]`` is the start of the next phase).
    u : ndarray, shape (B, K, nu)
        Controls as applied (clipped to the control box when ``clip_controls``).
    u_requested : ndarray, shape (B, K, nu)
        Controls as the controller returned them.
    success : ndarray of bool, shape (B,)
        Rollout completed: no controller failure, no divergence.
    call_time : ndarray, shape (K,)
        Wall time of each controller call in seconds (for per-rollout calls, the mean over rollouts).
    phase_start, phase_end : ndarray, shape (B, P, nx)
        State at each phase's first sample, and at its end before the reset.
    frame_offset : ndarray, shape (B, P + 1, nx)
        Accumulated ``x_before_reset - x_after_reset``: for a translation reset (a footstep),
        the origin of phase ``p``'s frame in the world frame. ``world = x + frame_offset``.
    status : ndarray of int, shape (B, K)
        :attr:`Status.code` of each controller call (see :meth:`statuses`).
    failed_at : ndarray of int, shape (B,)
        Sample index where a rollout failed, -1 if it did not.
    failure : list of str or None
        Why each rollout failed.
    diverged : ndarray of bool, shape (B,)
        The rollout's state left ``|x_i| <= divergence_bound`` (it was stopped there).
    divergence_bound : float
        The bound the rollouts were held to.
    parameter_values : ndarray or None
        The parameter table the plant ran with (see ``simulate(parameter_values=...)``).
    """

    x: np.ndarray
    u: np.ndarray
    u_requested: np.ndarray
    success: np.ndarray
    call_time: np.ndarray
    phase_start: np.ndarray
    phase_end: np.ndarray
    frame_offset: np.ndarray
    status: np.ndarray
    failed_at: np.ndarray
    failure: list[str | None]
    n_phases: int
    phase_length: int
    dt: float
    noise_scale: float
    seed: int | None
    controller_name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    diverged: np.ndarray | None = None
    divergence_bound: float = float("inf")
    parameter_values: np.ndarray | None = None

    @property
    def batch_size(self) -> int:
        """Number of rollouts ``B``."""
        return self.x.shape[0]

    @property
    def n_samples(self) -> int:
        """Number of control samples ``K``."""
        return self.u.shape[1]

    def world_states(self) -> np.ndarray:
        """States in the world frame, ``x + frame_offset`` of each sample's phase, ``(B, K + 1, nx)``."""
        phase = np.minimum(np.arange(self.x.shape[1]) // self.phase_length, self.frame_offset.shape[1] - 1)
        return self.x + self.frame_offset[:, phase]

    def statuses(self) -> dict[str, int]:
        """How many controller calls ended in each :class:`Status`."""
        codes, counts = np.unique(self.status, return_counts=True)
        return {str(Status.from_code(c)): int(n) for c, n in zip(codes, counts) if c >= 0}


def draw_noise(seed: int | None, batch: int, n_samples: int, n_channels: int) -> np.ndarray:
    """Standard normal draws ``(batch, n_samples, n_channels)``; rollout ``b`` uses the stream ``(seed, b)``."""
    if seed is None:
        rng = np.random.default_rng()
        return rng.standard_normal((batch, n_samples, n_channels))
    return np.stack(
        [np.random.default_rng([int(seed), b]).standard_normal((n_samples, n_channels)) for b in range(batch)]
    )


def _model(
    ocp: OCP, table: np.ndarray
) -> tuple[Callable[[np.ndarray, np.ndarray, int], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """Batched numpy versions of the OCP's discrete step (at a sample's parameter row) and reset.

    An affine model that does not use the parameters is applied as matrices; any other through
    one mapped CasADi call per sample (:func:`~ocp_toolbox.model.pricing.map_rows`), with the
    parameter row of the sample for the step and of the phase end for the reset.
    """
    plain = ocp.features.parameter_free_model
    if plain and ocp.has_affine_dynamics:
        m = ocp.affine_dynamics()
        At, Bt, c = m.A.T.copy(), m.B.T.copy(), m.c

        def step(x: np.ndarray, u: np.ndarray, row: int) -> np.ndarray:
            return x @ At + u @ Bt + c

    else:

        def step(x: np.ndarray, u: np.ndarray, row: int) -> np.ndarray:
            return map_rows(ocp.step, x, u, np.broadcast_to(table[row], (x.shape[0], ocp.np)))

    if plain and ocp.has_affine_reset:
        r = ocp.affine_reset()
        St, s = r.A.T.copy(), r.c

        def reset(x: np.ndarray) -> np.ndarray:
            return x @ St + s

    else:

        def reset(x: np.ndarray) -> np.ndarray:
            return map_rows(ocp.reset, x, np.broadcast_to(table[ocp.end_row], (x.shape[0], ocp.np)))

    return step, reset


def simulate(
    ocp: OCP,
    controller: Controller,
    x0: Any,
    n_phases: int = 1,
    noise_scale: float = 0.0,
    seed: int | None = 0,
    *,
    noise: np.ndarray | None = None,
    clip_controls: bool = True,
    divergence_bound: float = 100.0,
    batched: bool = True,
    stop_on_failure: bool = False,
    progress: ProgressOption = False,
    parameter_values: Any = None,
) -> Trajectory:
    """Run ``controller`` in closed loop on ``ocp``.

    Parameters
    ----------
    ocp : OCP
    controller : Controller
        Called as ``controller(x, k)`` with ``x`` the batch ``(B, nx)`` (or one state per
        call with ``batched=False``) and ``k`` the global sample index; ``reset()`` first.
    x0 : array_like, shape (nx,) or (B, nx)
        Start state(s), at the start of phase 0.
    n_phases : int
        Number of phases to simulate. For a time-invariant OCP: number of blocks of its default
        horizon (``ocp.N`` samples each, so ``K = n_phases * N`` samples), with no reset and no
        terminal cost between blocks.
    noise_scale : float
        Multiplies the OCP's diffusion (0: the noiseless system).
    seed : int or None
        Seed of the noise; rollout ``b`` draws from the stream ``(seed, b)``.
    noise : ndarray, shape (B, K, nw), optional
        Standard normal draws to use instead of ``seed`` (scaled by ``sqrt(dt)`` here).
    clip_controls : bool
        Apply controls clipped to the OCP's control box (a CoP cannot leave the foot); the
        requested controls are kept in ``u_requested``.
    divergence_bound : float
        A rollout whose state leaves ``|x_i| <= divergence_bound`` is marked failed and stopped.
    batched : bool
        One controller call per sample on the whole batch (default), or a deep copy of the
        controller per rollout called on single states (isolates failures and per-rollout state;
        ``call_time`` is then the mean single-state call time).
    stop_on_failure : bool
        End a rollout (as failed) when the controller reports a status that is not usable
        (e.g. ``SAFE_FALLBACK`` after a failed solve); by default the closed loop goes on with
        the controller's fallback control and the status is recorded.
    progress : bool, "auto" or None
        A progress bar over samples: ``False`` (default) none, ``True`` always, ``None``/``"auto"``
        only when stderr is a terminal. Off by default because the benchmark and ``reproduce``
        call this inside their own bars.
    parameter_values : array_like, optional
        The parameter table of the plant (where the model uses parameters: a mass, a wind);
        default the table of the controller's solver where it was built on this OCP
        (``controller.solver.parameter_values``, what :meth:`~ocp_toolbox.Solver.set_parameter_values`
        gave it), else the OCP's own. A table other than the controller's simulates a model mismatch.

    Returns
    -------
    Trajectory
    """
    if not isinstance(ocp, OCP):
        raise InvalidInputError(f"simulate expects an ocp_toolbox.OCP; got {type(ocp).__name__}.")
    if not callable(controller):
        raise InvalidInputError(
            f"controller must be callable as controller(x, k); got {type(controller).__name__}. "
            "Use e.g. ot.make_solver('lqr', ocp).controller()."
        )
    X0 = ocp.check_state(x0, batch=True)
    X0 = X0.reshape(1, -1) if X0.ndim == 1 else X0
    if isinstance(n_phases, bool) or not isinstance(n_phases, (int, np.integer)) or n_phases < 1:
        raise InvalidInputError(f"n_phases must be a positive integer; got {n_phases!r}.")
    if not np.isfinite(noise_scale) or noise_scale < 0:
        raise InvalidInputError(f"noise_scale must be a non-negative number; got {noise_scale!r}.")
    B, nx, nu, N = X0.shape[0], ocp.nx, ocp.nu, ocp.N
    P = int(n_phases)
    K = P * N
    sigma = ocp.diffusion * float(noise_scale) * np.sqrt(ocp.dt)
    if noise is not None:
        noise = np.asarray(noise, dtype=float)
        if noise.shape != (B, K, ocp.nw):
            raise InvalidInputError(f"noise must have shape (B, K, nw) = {(B, K, ocp.nw)}; got {noise.shape}.")
    elif noise_scale > 0 and np.any(sigma):
        noise = draw_noise(seed, B, K, ocp.nw)
    solver = getattr(controller, "solver", None)
    if parameter_values is None and getattr(solver, "ocp", None) is ocp:  # the table the controller was given
        parameter_values = solver.parameter_values
    plant = ocp.check_parameter_values(parameter_values)
    step, reset = _model(ocp, plant)

    # Time-major buffers: each sample writes one contiguous slab (transposed once at the end).
    x = np.full((K + 1, B, nx), np.nan)
    u_app = np.full((K, B, nu), np.nan)
    u_req = np.full((K, B, nu), np.nan)
    status = np.full((K, B), -1, dtype=np.int16)
    call_time = np.zeros(K)
    phase_start = np.full((P, B, nx), np.nan)
    phase_end = np.full((P, B, nx), np.nan)
    offset = np.zeros((P + 1, B, nx))
    failed_at = np.full(B, -1)
    failure: list[str | None] = [None] * B
    active = np.ones(B, dtype=bool)
    left_bound = np.zeros(B, dtype=bool)
    noise_t = None if noise is None else np.swapaxes(noise, 0, 1) @ sigma.T

    controllers = [copy.deepcopy(controller) for _ in range(B)] if not batched else [controller]
    for c in controllers:
        if hasattr(c, "reset"):
            c.reset()

    def fail(rows: np.ndarray, k: int, why: str) -> None:
        for b in np.flatnonzero(rows & active):
            active[b] = False
            failed_at[b] = k
            failure[b] = why

    current = X0.copy()
    x[0] = current
    iterator = progress_bar(
        range(K), desc=f"simulate {type(controller).__name__}", unit="sample", leave=False, progress=progress
    )
    solved = Status.SOLVED.code
    single = np.eye(B, dtype=bool) if not batched else None
    for k in iterator:
        if k % N == 0:
            phase_start[k // N, active] = current[active]
        # Failed rows keep their last finite state, so batched controllers keep row identities.
        if batched:
            t0 = time.perf_counter()
            try:
                out = np.asarray(controller(current, k), dtype=float)
            except Exception as exc:  # a faulty controller fails its rollouts, not the run
                call_time[k] = time.perf_counter() - t0
                fail(active, k, f"controller raised {type(exc).__name__}: {exc}")
                break
            call_time[k] = time.perf_counter() - t0
            if out.shape != (B, nu):
                fail(active, k, f"controller returned shape {out.shape}, expected {(B, nu)}")
                break
            codes = getattr(controller, "last_status", ())
            if len(codes) == B:
                first = codes[0]
                status[k] = first.code if codes.count(first) == B else [c.code for c in codes]
            else:
                status[k] = solved
        else:
            out = np.full((B, nu), np.nan)
            times = []
            for b in np.flatnonzero(active):
                t0 = time.perf_counter()
                try:
                    ub = np.asarray(controllers[b](current[b], k), dtype=float)
                except Exception as exc:
                    times.append(time.perf_counter() - t0)
                    fail(single[b], k, f"controller raised {type(exc).__name__}: {exc}")
                    continue
                times.append(time.perf_counter() - t0)
                if ub.shape != (nu,):
                    fail(single[b], k, f"controller returned shape {ub.shape}, expected {(nu,)}")
                    continue
                out[b] = ub
                codes = getattr(controllers[b], "last_status", ())
                status[k, b] = codes[0].code if len(codes) == 1 else solved
            call_time[k] = float(np.mean(times)) if times else 0.0
        finite = np.isfinite(out).all(axis=1)
        if not finite.all():
            fail(~finite, k, "controller returned a non-finite control")
        if stop_on_failure:
            unusable = ~np.isin(status[k], _USABLE_CODES) & (status[k] >= 0)
            for code in np.unique(status[k][unusable & active]):
                fail(unusable & (status[k] == code), k, f"controller reported '{Status.from_code(code)}'")
        if not active.any():
            break
        rows: Any = slice(None) if active.all() else np.flatnonzero(active)
        applied = np.clip(out, ocp.u_lb, ocp.u_ub) if clip_controls else out
        u_req[k, rows] = out[rows]
        u_app[k, rows] = applied[rows]
        moved = step(current[rows], applied[rows], ocp.sample_row(k))
        if noise_t is not None:
            moved += noise_t[k, rows]
        if (k + 1) % N == 0:
            p = k // N
            phase_end[p, rows] = moved
            if not ocp.time_invariant:  # a block of a time-invariant problem ends without a reset
                after = reset(moved)
                offset[p + 1, rows] = offset[p, rows] + (moved - after)
                moved = after
        x[k + 1, rows] = moved
        diverged = ~(np.abs(moved) <= divergence_bound).all(axis=1)
        if diverged.any():
            mask = np.zeros(B, dtype=bool)
            mask[np.arange(B)[rows][diverged]] = True
            left_bound |= mask & active
            fail(mask, k + 1, f"state left |x| <= {divergence_bound:g} (diverged)")
        current[rows] = np.where(diverged[:, None], current[rows], moved)
        if not active.any():
            break
    iterator.close()  # a loop left by break would leave a forced bar open

    def batch_major(a: np.ndarray) -> np.ndarray:
        return np.swapaxes(a, 0, 1)  # a view: copying ~100 MB here would cost more than the loop

    return Trajectory(
        x=batch_major(x),
        u=batch_major(u_app),
        u_requested=batch_major(u_req),
        success=active.copy(),
        call_time=call_time,
        phase_start=batch_major(phase_start),
        phase_end=batch_major(phase_end),
        frame_offset=batch_major(offset),
        status=batch_major(status),
        failed_at=failed_at,
        failure=failure,
        n_phases=P,
        phase_length=N,
        dt=ocp.dt,
        noise_scale=float(noise_scale),
        seed=seed,
        controller_name=getattr(controller, "name", type(controller).__name__),
        diverged=left_bound,
        divergence_bound=float(divergence_bound),
        parameter_values=plant,
    )
