"""The linear inverted pendulum (LIPM) walking problem of the seed paper.

Per axis, in the frame of the stance foot: state ``[c, v]``, control the centre of
pressure ``p``, ``c'' = w^2 (c - p)`` with ``w^2 = g / z``. The two axes are decoupled:
``x = [cx, cy, vx, vy]``, ``u = [px, py]``. Costs track the nominal periodic orbit (the
closed-form orbit that starts at ``-L/2`` and ends at ``+L/2`` each step); the reset
between footsteps moves the state into the next foot's frame. Where the paper is loose, the choices
are those of docs/design.md ("The paper's problem").
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.errors import ProblemDefinitionError
from ocp_toolbox.model.problem import OCP

__all__ = ["walking_ocp", "nominal_orbit", "NominalOrbit", "RESETS"]

RESETS = ("fixed_start", "fixed_step")


def _pair(value: Any, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.array([float(arr), float(arr)])
    if arr.shape != (2,):
        raise ProblemDefinitionError(f"{what} must be a number or an (x, y) pair; got {value!r}.")
    if not np.isfinite(arr).all():
        raise ProblemDefinitionError(f"{what} must be finite; got {value!r}.")
    return arr


def _elementwise(fun: Any, values: np.ndarray) -> np.ndarray:
    """``fun`` applied to each entry in plain Python floats (the same bits on every CPU)."""
    return np.array([fun(v) for v in values.reshape(-1).tolist()], dtype=float).reshape(values.shape)


@dataclass(frozen=True)
class NominalOrbit:
    """The LIPM's closed-form periodic orbit per axis (x then y), in the stance-foot frame.

    Attributes
    ----------
    omega : float
        ``w = sqrt(g / z)`` in 1/s.
    step_time : float
    c0, v0 : ndarray, shape (2,)
        Start position ``-L/2`` and velocity ``(L w / 2) coth(w T / 2)`` per axis.
    times : ndarray, shape (N + 1,)
        Sample times ``k dt``.
    states : ndarray, shape (N + 1, 4)
        ``[cx, cy, vx, vy]`` at the sample times.
    """

    omega: float
    step_time: float
    c0: np.ndarray
    v0: np.ndarray
    times: np.ndarray
    states: np.ndarray

    def state(self, t: Any) -> np.ndarray:
        """State ``[cx, cy, vx, vy]`` at time(s) ``t`` (seconds from the step's start)."""
        t = np.asarray(t, dtype=float)[..., None]
        w = self.omega
        # math's cosh/sinh, not numpy's: numpy's vector kernels differ in the last bit between
        # CPUs, and the reference should be the same numbers on every machine.
        cosh, sinh = _elementwise(math.cosh, w * t), _elementwise(math.sinh, w * t)
        c = self.c0 * cosh + self.v0 / w * sinh
        v = self.c0 * w * sinh + self.v0 * cosh
        return np.concatenate([c, v], axis=-1)

    @property
    def start(self) -> np.ndarray:
        """Nominal start state ``[-Lx/2, -Ly/2, v0x, v0y]``."""
        return np.concatenate([self.c0, self.v0])

    @property
    def end(self) -> np.ndarray:
        """Nominal end state ``[+Lx/2, +Ly/2, v0x, v0y]``."""
        return self.states[-1]


def _orbit(g: float, com_height: float, dt: float, step_time: float, step_length: Any) -> NominalOrbit:
    if not (g > 0 and com_height > 0):
        raise ProblemDefinitionError(
            f"g and com_height must be positive (w^2 = g / z > 0, a pendulum, not an oscillator); got g={g}, "
            f"com_height={com_height}."
        )
    if not (dt > 0 and step_time > 0):
        raise ProblemDefinitionError(f"dt and step_time must be positive; got dt={dt}, step_time={step_time}.")
    L = _pair(step_length, "step_length")
    w = math.sqrt(g / com_height)
    c0 = -L / 2
    v0 = (L * w / 2) / math.tanh(w * step_time / 2)
    n = int(round(step_time / dt))
    times = np.arange(n + 1) * dt
    orbit = NominalOrbit(w, float(step_time), c0, v0, times, np.zeros((n + 1, 4)))
    object.__setattr__(orbit, "states", orbit.state(times))
    return orbit


def walking_ocp(
    g: float = 9.81,
    com_height: float = 1.0,
    dt: float = 0.02,
    step_time: float = 0.7,
    step_length: Any = (0.8, 0.8),
    foot_size: Any = (0.15, 0.15),
    cop_limit: Any = None,
    v_min: Any = None,
    noise_scale: float = 1.0,
    reset: str = "fixed_start",
    discretization: str = "euler",
    velocity_spread: float = 0.3,
) -> OCP:
    """The paper's LIPM walking OCP over one footstep.

    Parameters
    ----------
    g, com_height : float
        Gravity (positive) and CoM height; ``w^2 = g / com_height``.
    dt, step_time : float
        Sample time and footstep duration (35 samples by default).
    step_length : float or (float, float)
        Step in x and y (the paper walks along x = y, 0.8 m in each).
    foot_size : float or (float, float)
        Foot length and width; the CoP box is half of it unless ``cop_limit`` is given.
    cop_limit : float or (float, float), optional
        Half-width of the CoP box per axis (``inf`` for no box). The paper's text gives
        0.075 (half the foot), its figures clip at 0.15.
    v_min : float or (float, float), optional
        Velocity state constraint ``vx >= v_min``, ``vy >= v_min`` on every sample.
    noise_scale : float
        Diffusion ``Sigma = noise_scale * diag(0, 0, 1, 1)``.
    reset : {"fixed_start", "fixed_step"}
        ``fixed_start`` (the paper's): each step starts at ``(-Lx/2, -Ly/2)`` with the
        velocity kept (a dynamic step length); ``fixed_step``: ``x -> x - [Lx, Ly, 0, 0]``.
    discretization : {"euler", "exact", "rk4"}
    velocity_spread : float
        Half-width of the uniform spread of start velocities around the nominal (0.3 m/s).

    Returns
    -------
    OCP
    """
    orbit = _orbit(g, com_height, dt, step_time, step_length)
    L = _pair(step_length, "step_length")
    foot = _pair(foot_size, "foot_size")
    if (foot <= 0).any():
        raise ProblemDefinitionError(f"foot_size must be positive; got {foot_size!r}.")
    box = foot / 2 if cop_limit is None else np.asarray(cop_limit, dtype=float) * np.ones(2)
    if box.shape != (2,) or np.isnan(box).any() or (box <= 0).any():
        raise ProblemDefinitionError(
            f"cop_limit must be a positive number or (x, y) pair (inf for no box); got {cop_limit!r}."
        )
    if reset not in RESETS:
        raise ProblemDefinitionError(f"unknown reset {reset!r}; use one of {', '.join(RESETS)}.")
    if not np.isfinite(noise_scale) or noise_scale < 0:
        raise ProblemDefinitionError(f"noise_scale must be a non-negative number; got {noise_scale!r}.")

    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    x_ref = ca.SX.sym("x_ref", 4)
    w2 = g / com_height
    c, v = x[0:2], x[2:4]
    dynamics = ca.vertcat(v, w2 * (c - u))
    Q, R, QN = np.eye(4), 100.0 * np.eye(2), 100.0 * np.eye(4)
    err = x - x_ref
    running = ca.bilin(ca.DM(Q), err, err) + ca.bilin(ca.DM(R), u, u)
    terminal = ca.bilin(ca.DM(QN), err, err)

    if reset == "fixed_start":
        S = np.diag([0.0, 0.0, 1.0, 1.0])
        s = np.concatenate([orbit.c0, [0.0, 0.0]])
    else:
        S = np.eye(4)
        s = np.concatenate([-L, [0.0, 0.0]])

    path = bounds = None
    if v_min is not None:
        vmin = _pair(v_min, "v_min")
        path = v
        bounds = (vmin, np.full(2, np.inf))

    return OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=dt,
        phase_duration=step_time,
        running_cost=running,
        terminal_cost=terminal,
        parameters=x_ref,
        parameter_values=orbit.states,
        control_bounds=(-box, box),
        path_constraints=path,
        path_bounds=bounds,
        diffusion=float(noise_scale) * np.diag([0.0, 0.0, 1.0, 1.0]),
        reset=(S, s),
        discretization=discretization,
        initial_state=orbit.start,
        initial_spread=[0.0, 0.0, velocity_spread, velocity_spread],
        state_names=("CoM x", "CoM y", "CoM velocity x", "CoM velocity y"),
        state_units=("m", "m", "m/s", "m/s"),
        control_names=("CoP x", "CoP y"),
        control_units=("m", "m"),
        name="lipm-walking",
    )


_OCP_KEYWORDS = tuple(inspect.signature(walking_ocp).parameters)


def nominal_orbit(**keywords: Any) -> NominalOrbit:
    """The closed-form periodic orbit for the same keywords as :func:`walking_ocp`.

    Only ``g``, ``com_height``, ``dt``, ``step_time`` and ``step_length`` shape the orbit;
    the other keywords are accepted (and checked by name) so one dict serves both calls.
    """
    unknown = [k for k in keywords if k not in _OCP_KEYWORDS]
    if unknown:
        raise ProblemDefinitionError(
            f"nominal_orbit got unknown keyword(s) {unknown}; "
            f"it takes those of walking_ocp: {', '.join(_OCP_KEYWORDS)}."
        )
    defaults = {k: p.default for k, p in inspect.signature(walking_ocp).parameters.items()}
    kw = {**defaults, **keywords}
    return _orbit(kw["g"], kw["com_height"], kw["dt"], kw["step_time"], kw["step_length"])
