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
from ..model.timing import in_samples, whole_samples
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
    n_phases: int | None = None,
    noise_scale: float = 0.0,
    seed: int | None = 0,
    *,
    duration: float | None = None,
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
        The plant: its discrete model, reset map and diffusion.
    controller : Controller
        Called as ``controller(x, k)`` with ``x`` the batch ``(B, nx)`` (or one state per
        call with ``batched=False``) and ``k`` the global sample index; ``reset()`` first.
    x0 : array_like, shape (nx,) or (B, nx)
        Start state(s), at the start of phase 0.
    n_phases : int, optional
        Number of phases to simulate (default 1, unless ``duration`` is given). For a
        time-invariant OCP: number of blocks of its default horizon (``ocp.N`` samples each, so
        ``K = n_phases * N`` samples), with no reset and no terminal cost between blocks.
    duration : float, optional
        The closed loop's length in seconds, instead of ``n_phases``: ``K = duration / dt``
        samples, a whole number. A phased OCP runs whole phases (``duration`` a multiple of
        ``phase_duration``); a time-invariant one runs ``K`` samples as one block, whatever its
        default horizon (a 3 s loop of a problem with a 2 s horizon needs no rebuild).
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
        One controller call per sample on the whole batch (default), or a controller of its own
        per rollout (:meth:`~ocp_toolbox.Controller.fresh`: it shares the solver, not the
        per-rollout state; a callable that is not a Controller is deep-copied) called on single
        states (isolates failures and per-rollout state; ``call_time`` is then the mean
        single-state call time). The ``controller`` itself is then not called.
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
    P, block = loop_blocks(ocp, n_phases, duration)
    if not np.isfinite(noise_scale) or noise_scale < 0:
        raise InvalidInputError(f"noise_scale must be a non-negative number; got {noise_scale!r}.")
    solver = getattr(controller, "solver", None)
    if parameter_values is None and getattr(solver, "ocp", None) is ocp:  # the table the controller was given
        parameter_values = solver.parameter_values
    plant = _Plant.of(ocp, X0.shape[0], P * block, noise_scale, seed, noise, parameter_values)
    plant.clip_controls, plant.divergence_bound, plant.block = clip_controls, float(divergence_bound), block
    loop = _Loop.empty(X0.shape[0], P, block, ocp.nx, ocp.nu)
    samples = progress_bar(
        range(P * block), desc=f"simulate {type(controller).__name__}", unit="sample", leave=False, progress=progress
    )
    loop.run(plant, _callers(controller, X0.shape[0], batched), X0.copy(), samples, stop_on_failure)
    return loop.trajectory(
        n_phases=P,
        phase_length=block,
        dt=ocp.dt,
        noise_scale=float(noise_scale),
        seed=seed,
        controller_name=getattr(controller, "name", type(controller).__name__),
        divergence_bound=float(divergence_bound),
        parameter_values=plant.table,
    )


def loop_blocks(ocp: OCP, n_phases: Any, duration: Any) -> tuple[int, int]:
    """The closed loop's blocks: ``(P, samples per block)`` from ``n_phases`` or ``duration`` (seconds).

    Raises
    ------
    InvalidInputError
        On both given, a count that is not a positive integer, or a duration that is not a
        whole number of samples (of phases, on a phased problem); the message converts.
    """
    unit = "phases" if not ocp.time_invariant else "blocks of the default horizon"
    each = f"{ocp.N} samples = {ocp.N * ocp.dt:g} s each on {ocp.name!r}"
    if duration is None:
        n_phases = 1 if n_phases is None else n_phases
        if isinstance(n_phases, bool) or not isinstance(n_phases, (int, np.integer)) or n_phases < 1:
            raise InvalidInputError(
                f"n_phases must be a positive integer: the number of {unit} to simulate ({each}); got "
                f"{n_phases!r}. For a length in seconds, pass duration= instead."
            )
        return int(n_phases), ocp.N
    if n_phases is not None:
        raise InvalidInputError(
            f"give n_phases= (a count of {unit}) or duration= (seconds), not both; got n_phases={n_phases!r} "
            f"and duration={duration!r}."
        )
    if isinstance(duration, bool) or not isinstance(duration, (int, float, np.integer, np.floating)):
        raise InvalidInputError(f"duration must be a number of seconds; got {duration!r}.")
    if not (np.isfinite(duration) and duration > 0):
        raise InvalidInputError(f"duration must be a positive number of seconds; got {duration!r}.")
    K = whole_samples(duration, ocp.dt)
    if K is None or K < 1:
        nearest = max(1, round(duration / ocp.dt)) * ocp.dt
        raise InvalidInputError(
            f"duration must be a whole number of samples: {in_samples(duration, ocp.dt)}; "
            f"pass e.g. duration={nearest:g}."
        )
    if ocp.time_invariant:
        return 1, K
    if K % ocp.N:
        lo, hi = max(1, K // ocp.N), K // ocp.N + 1
        raise InvalidInputError(
            f"a phased problem runs whole phases ({each}); duration={float(duration):g} s is {K / ocp.N:.4g} phases: "
            f"pass duration={lo * ocp.N * ocp.dt:g} or {hi * ocp.N * ocp.dt:g} (n_phases={lo} or {hi})."
        )
    return K // ocp.N, ocp.N


#: Who answers which rows of a sample: a controller, the index of its rows, and their mask.
_Caller = tuple[Any, Any, np.ndarray]


def _callers(controller: Any, B: int, batched: bool) -> list[_Caller]:
    """The controller for the whole batch (reset), or a controller of its own for each rollout."""
    if batched:
        if hasattr(controller, "reset"):
            controller.reset()
        return [(controller, slice(None), np.ones(B, dtype=bool))]
    single = np.eye(B, dtype=bool)
    return [(_fresh(controller), b, single[b]) for b in range(B)]


def _fresh(controller: Any) -> Any:
    """An independent, reset controller for one rollout (:meth:`Controller.fresh`)."""
    fresh = getattr(controller, "fresh", None)
    if fresh is not None:
        return fresh()
    twin = copy.deepcopy(controller)  # a plain callable cannot say what it shares: all of it is copied
    if hasattr(twin, "reset"):
        twin.reset()
    return twin


def _codes(codes: tuple[Status, ...], rows: int) -> int | list[int]:
    """The status codes of one call on ``rows`` rows (``SOLVED`` where the controller reports none per row)."""
    if len(codes) != rows:
        return Status.SOLVED.code
    first = codes[0]
    return first.code if codes.count(first) == rows else [c.code for c in codes]


@dataclass
class _Plant:
    """What the closed loop steps: the OCP's model at the plant's parameter table, its noise, its limits."""

    ocp: OCP
    table: np.ndarray
    step: Callable[[np.ndarray, np.ndarray, int], np.ndarray]
    reset: Callable[[np.ndarray], np.ndarray]
    noise: np.ndarray | None  # time-major scaled increments (K, B, nx), or None for the noiseless system
    clip_controls: bool = True
    divergence_bound: float = 100.0
    block: int = 1  # samples per phase (a time-invariant problem's block), where phase ends are recorded

    @classmethod
    def of(
        cls, ocp: OCP, B: int, K: int, noise_scale: float, seed: int | None, noise: Any, parameter_values: Any
    ) -> _Plant:
        """The plant of ``B`` rollouts over ``K`` samples: the given draws, or ``seed``'s where there is noise."""
        sigma = ocp.diffusion * float(noise_scale) * np.sqrt(ocp.dt)
        if noise is not None:
            noise = np.asarray(noise, dtype=float)
            if noise.shape != (B, K, ocp.nw):
                raise InvalidInputError(f"noise must have shape (B, K, nw) = {(B, K, ocp.nw)}; got {noise.shape}.")
        elif noise_scale > 0 and np.any(sigma):
            noise = draw_noise(seed, B, K, ocp.nw)
        table = ocp.check_parameter_values(parameter_values)
        step, reset = _model(ocp, table)
        return cls(ocp, table, step, reset, None if noise is None else np.swapaxes(noise, 0, 1) @ sigma.T)


@dataclass
class _Loop:
    """The closed loop's time-major buffers (each sample writes one contiguous slab) and its failures."""

    x: np.ndarray
    u_app: np.ndarray
    u_req: np.ndarray
    status: np.ndarray
    call_time: np.ndarray
    phase_start: np.ndarray
    phase_end: np.ndarray
    offset: np.ndarray
    failed_at: np.ndarray
    failure: list[str | None]
    active: np.ndarray
    left_bound: np.ndarray

    @classmethod
    def empty(cls, B: int, P: int, N: int, nx: int, nu: int) -> _Loop:
        """Buffers for ``B`` rollouts of ``P`` phases of ``N`` samples, nothing written yet."""
        K = P * N
        return cls(
            x=np.full((K + 1, B, nx), np.nan),
            u_app=np.full((K, B, nu), np.nan),
            u_req=np.full((K, B, nu), np.nan),
            status=np.full((K, B), -1, dtype=np.int16),
            call_time=np.zeros(K),
            phase_start=np.full((P, B, nx), np.nan),
            phase_end=np.full((P, B, nx), np.nan),
            offset=np.zeros((P + 1, B, nx)),
            failed_at=np.full(B, -1),
            failure=[None] * B,
            active=np.ones(B, dtype=bool),
            left_bound=np.zeros(B, dtype=bool),
        )

    def fail(self, rows: np.ndarray, k: int, why: str) -> None:
        """End the active rollouts among ``rows`` (a mask) at sample ``k``, saying ``why``."""
        for b in np.flatnonzero(rows & self.active):
            self.active[b] = False
            self.failed_at[b] = k
            self.failure[b] = why

    def run(
        self,
        plant: _Plant,
        callers: list[_Caller],
        current: np.ndarray,
        samples: Any,
        stop_on_failure: bool,
    ) -> None:
        """Over ``samples`` (a bar over ``range(K)``): the controls (:meth:`controls`), their checks, the step."""
        N = plant.block
        self.x[0] = current
        for k in samples:
            if k % N == 0:
                self.phase_start[k // N, self.active] = current[self.active]
            out = self.controls(callers, current, k)
            finite = np.isfinite(out).all(axis=1)
            if not finite.all():
                self.fail(~finite, k, "controller returned a non-finite control")
            if stop_on_failure:
                codes = self.status[k]
                unusable = ~np.isin(codes, _USABLE_CODES) & (codes >= 0)
                for code in np.unique(codes[unusable & self.active]):
                    self.fail(unusable & (codes == code), k, f"controller reported '{Status.from_code(code)}'")
            if not self.active.any():
                break
            self.advance(plant, out, current, k)
            if not self.active.any():
                break
        samples.close()  # a loop left by break would leave a forced bar open

    def controls(self, callers: list[_Caller], current: np.ndarray, k: int) -> np.ndarray:
        """The controls of sample ``k``, NaN where a caller failed; records statuses, call time and failures.

        Every caller is asked the same way, the one controller on the whole batch or a rollout's
        own controller on its state. Failed rows of a batch are still asked (with their last finite
        state), so that batched controllers keep row identities; a failed rollout's own controller
        is not. A controller that raises, or answers in the wrong shape, fails its rows, not the run.
        """
        out = np.full(self.u_app.shape[1:], np.nan)
        times = []
        for ctrl, rows, mask in callers:
            if not self.active[mask].any():
                continue
            x = current[rows]
            expected = (*x.shape[:-1], out.shape[1])
            t0 = time.perf_counter()
            try:
                u = np.asarray(ctrl(x, k), dtype=float)
            except Exception as exc:  # a faulty controller fails its rollouts, not the run
                times.append(time.perf_counter() - t0)
                self.fail(mask, k, f"controller raised {type(exc).__name__}: {exc}")
                continue
            times.append(time.perf_counter() - t0)
            if u.shape != expected:
                self.fail(mask, k, f"controller returned shape {u.shape}, expected {expected}")
                continue
            out[rows] = u
            self.status[k, rows] = _codes(getattr(ctrl, "last_status", ()), 1 if x.ndim == 1 else x.shape[0])
        self.call_time[k] = float(np.mean(times)) if times else 0.0
        return out

    def advance(self, plant: _Plant, out: np.ndarray, current: np.ndarray, k: int) -> None:
        """Apply sample ``k``'s controls to the active rollouts: step, noise, reset at a phase end, divergence."""
        ocp, N = plant.ocp, plant.block
        active = self.active
        rows: Any = slice(None) if active.all() else np.flatnonzero(active)
        applied = np.clip(out, ocp.u_lb, ocp.u_ub) if plant.clip_controls else out
        self.u_req[k, rows] = out[rows]
        self.u_app[k, rows] = applied[rows]
        moved = plant.step(current[rows], applied[rows], ocp.sample_row(k))
        if plant.noise is not None:
            moved += plant.noise[k, rows]
        if (k + 1) % N == 0:
            p = k // N
            self.phase_end[p, rows] = moved
            if not ocp.time_invariant:  # a block of a time-invariant problem ends without a reset
                after = plant.reset(moved)
                self.offset[p + 1, rows] = self.offset[p, rows] + (moved - after)
                moved = after
        self.x[k + 1, rows] = moved
        bound = plant.divergence_bound
        diverged = ~(np.abs(moved) <= bound).all(axis=1)
        if diverged.any():
            mask = np.zeros(active.shape[0], dtype=bool)
            mask[np.arange(active.shape[0])[rows][diverged]] = True
            self.left_bound |= mask & active
            self.fail(mask, k + 1, f"state left |x| <= {bound:g} (diverged)")
        current[rows] = np.where(diverged[:, None], current[rows], moved)

    def trajectory(self, **meta: Any) -> Trajectory:
        """The :class:`Trajectory` of these buffers (batch-major views), with its descriptive fields ``meta``."""

        def batch_major(a: np.ndarray) -> np.ndarray:
            return np.swapaxes(a, 0, 1)  # a view: copying ~100 MB here would cost more than the loop

        return Trajectory(
            x=batch_major(self.x),
            u=batch_major(self.u_app),
            u_requested=batch_major(self.u_req),
            success=self.active.copy(),
            call_time=self.call_time,
            phase_start=batch_major(self.phase_start),
            phase_end=batch_major(self.phase_end),
            frame_offset=batch_major(self.offset),
            status=batch_major(self.status),
            failed_at=self.failed_at,
            failure=self.failure,
            diverged=self.left_bound,
            **meta,
        )
