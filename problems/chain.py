"""The hanging chain of masses: the nonlinear-MPC benchmark whose state grows with the number of masses.

``M`` point masses joined in a row by ``M - 1`` springs (Wirth, Ferreau, Diehl et al.; the chain of
acados's and HPIPM's papers): mass 0 is fixed at the origin, masses ``1..M-2`` move freely under
the springs and gravity, and the last mass is the controlled end, moved by its velocity ``u``
(3 controls, in a box). The state is the positions of masses ``1..M-1`` and the velocities of
masses ``1..M-2``: ``nx = 6 M - 9`` (``M = 3``: 9 states; ``M = 8``: 39). A spring between
positions ``a`` and ``b`` pulls with ``D (1 - L / |b - a|) (b - a)``; a free mass accelerates by
the difference of its two springs' forces over ``m``, plus gravity.

The task is to bring the chain back to rest after a disturbance: the rest state (the end mass at
``end``, every velocity zero, every force balanced; :func:`rest_state`, computed by Newton's
method on the force balance) is the target of a quadratic cost on the positions, the
velocities and the end's velocity; a wall ``y >= wall`` holds every mass on one side (a path
row per mass, on the states alone); the start is the rest state after the end has been pushed
with the velocity ``push`` for ``push_steps`` samples (:func:`disturbed_start`). Time-invariant:
the horizon is ``horizon`` seconds (no phases). Noise enters the free masses' velocities.

Default numbers as in the benchmark's usual statement: ``m = 0.033`` kg, ``D = 1`` N/m,
``L = 0.033`` m, ``dt = 0.2`` s, the end at ``(1, 0, 0)`` m, the wall at ``y = -0.01`` m, RK4.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.errors import ProblemDefinitionError
from ocp_toolbox.model.problem import OCP

__all__ = ["chain_dynamics", "disturbed_start", "hanging_chain_ocp", "rest_state"]

GRAVITY = np.array([0.0, 0.0, -9.81])


def chain_dynamics(masses: int, mass: float, stiffness: float, rest_length: float) -> ca.Function:
    """``(x, u) -> dx/dt`` of the chain of ``masses`` masses (see the module notes for the state's layout)."""
    M = int(masses)
    nx = 6 * M - 9
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", 3)
    n_pos = 3 * (M - 1)
    pos = [ca.SX.zeros(3)] + [x[3 * i : 3 * i + 3] for i in range(M - 1)]  # masses 0..M-1 (0 fixed)
    vel = [x[n_pos + 3 * i : n_pos + 3 * i + 3] for i in range(M - 2)]  # masses 1..M-2
    force = []
    for i in range(M - 1):  # spring i joins mass i and mass i + 1
        d = pos[i + 1] - pos[i]
        force.append(stiffness * (1 - rest_length / ca.norm_2(d)) * d)
    acc = [(force[i + 1] - force[i]) / mass + ca.DM(GRAVITY) for i in range(M - 2)]
    dx = ca.vertcat(*vel, u, *acc)
    return ca.Function("chain", [x, u], [dx], ["x", "u"], ["dx"])


def rest_state(
    masses: int, end: Any = (1.0, 0.0, 0.0), mass: float = 0.033, stiffness: float = 1.0, rest_length: float = 0.033
) -> np.ndarray:
    """The chain at rest with its last mass at ``end``: every velocity zero, every free mass's forces balanced.

    Found by Newton's method on the free masses' accelerations from a straight chain; the force
    balance holds to about 1e-12 (``chain_dynamics(...)(rest, 0)`` is zero).

    Raises
    ------
    ProblemDefinitionError
        If Newton's method does not find a rest (e.g. an end further than the springs reach).
    """
    M = int(masses)
    if M < 3:
        raise ProblemDefinitionError(f"hanging-chain needs at least 3 masses (one free); got masses={masses!r}.")
    end = np.asarray(end, dtype=float).reshape(3)
    f = chain_dynamics(M, mass, stiffness, rest_length)
    free = ca.SX.sym("free", 3 * (M - 2))  # positions of masses 1..M-2
    x = ca.vertcat(free, ca.DM(end), ca.SX.zeros(3 * (M - 2)))
    accelerations = f(x, ca.SX.zeros(3))[3 * (M - 1) :]
    newton = ca.rootfinder("chain_rest", "newton", ca.Function("balance", [free], [accelerations]), {"abstol": 1e-13})
    line = np.outer(np.arange(1, M - 1) / (M - 1), end).reshape(-1)  # a straight chain between its ends
    try:
        positions = np.array(newton(line)).reshape(-1)
    except RuntimeError as exc:
        raise ProblemDefinitionError(
            f"hanging-chain: no rest state found for masses={M}, end={end.tolist()} ({exc}); bring the end closer "
            "to the fixed mass or soften the springs."
        ) from exc
    return np.concatenate([positions, end, np.zeros(3 * (M - 2))])


def disturbed_start(ocp: OCP, rest: np.ndarray, push: Any, steps: int) -> np.ndarray:
    """The rest state after the end has moved with the velocity ``push`` for ``steps`` samples of ``ocp``'s step."""
    x = np.asarray(rest, dtype=float)
    u = np.asarray(push, dtype=float).reshape(3)
    p = ocp.parameter_values[0]
    for _ in range(int(steps)):
        x = np.array(ocp.step(x, u, p)).reshape(-1)
    return x


def hanging_chain_ocp(
    masses: int = 5,
    horizon: float = 4.0,
    dt: float = 0.2,
    mass: float = 0.033,
    stiffness: float = 1.0,
    rest_length: float = 0.033,
    end: Any = (1.0, 0.0, 0.0),
    wall: float = -0.01,
    speed_limit: float = 1.0,
    position_weight: float = 1.0,
    velocity_weight: float = 0.01,
    control_weight: float = 0.01,
    terminal_weight: float = 1.0,
    push: Any = (-1.0, 1.0, 1.0),
    push_steps: int = 2,
    noise_scale: float = 0.05,
    discretization: str = "rk4",
) -> OCP:
    """The chain of ``masses`` masses brought back to rest after a push (see the module notes).

    Parameters
    ----------
    masses : int
        ``M >= 3``; ``nx = 6 M - 9``, ``nu = 3``.
    horizon, dt : float
        Horizon and sample time in s (time-invariant: no phases); the default 20 samples.
    mass, stiffness, rest_length : float
        Each mass (kg), each spring's stiffness (N/m) and rest length (m).
    end : (float, float, float)
        The end mass's position at rest (m); the rest state follows (:func:`rest_state`).
    wall : float
        Every mass stays at ``y >= wall`` (m): one path row per mass, on the states alone.
    speed_limit : float
        Box ``|u_i| <= speed_limit`` on the end's velocity (m/s).
    position_weight, velocity_weight, control_weight : float
        Running cost rate ``wp |pos - pos_rest|^2 + wv |vel|^2 + wu |u|^2``.
    terminal_weight : float
        Terminal cost ``wT (|pos - pos_rest|^2 + |vel|^2)``.
    push, push_steps :
        The disturbance: the end moved with velocity ``push`` (m/s) for ``push_steps`` samples from rest.
    noise_scale : float
        Diffusion on the free masses' velocities.
    discretization : {"rk4", "euler"}

    Returns
    -------
    OCP
    """
    M = int(masses)
    rest = rest_state(M, end, mass, stiffness, rest_length)
    nx, n_pos = 6 * M - 9, 3 * (M - 1)
    f = chain_dynamics(M, mass, stiffness, rest_length)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", 3)
    e = x - ca.DM(rest)
    pos_err, vel = e[:n_pos], x[n_pos:]
    running = position_weight * ca.sumsqr(pos_err) + velocity_weight * ca.sumsqr(vel) + control_weight * ca.sumsqr(u)
    terminal = terminal_weight * (ca.sumsqr(pos_err) + ca.sumsqr(vel))
    ys = ca.vertcat(*[x[3 * i + 1] for i in range(M - 1)])  # y of masses 1..M-1
    diffusion = np.zeros((nx, 3 * (M - 2)))
    diffusion[n_pos:, :] = float(noise_scale) * np.eye(3 * (M - 2))
    names = [f"mass {i} {c}" for i in range(1, M) for c in "xyz"] + [
        f"mass {i} v{c}" for i in range(1, M - 1) for c in "xyz"
    ]
    spec: dict[str, Any] = dict(
        states=x,
        controls=u,
        dynamics=f(x, u),
        dt=dt,
        phase_duration=None,
        horizon=horizon,
        running_cost=running,
        terminal_cost=terminal,
        control_bounds=([-speed_limit] * 3, [speed_limit] * 3),
        path_constraints=ys,
        path_bounds=([float(wall)] * (M - 1), [np.inf] * (M - 1)),
        diffusion=diffusion,
        discretization=discretization,
        initial_spread=np.concatenate([np.zeros(n_pos), np.full(3 * (M - 2), 0.05)]),
        state_names=names,
        state_units=["m"] * n_pos + ["m/s"] * (3 * (M - 2)),
        control_names=("end velocity x", "end velocity y", "end velocity z"),
        control_units=("m/s", "m/s", "m/s"),
        name="hanging-chain",
    )
    # The start is the push simulated with the problem's own step: built once at rest to take that step from.
    at_rest = OCP(**spec, initial_state=rest)
    return OCP(**spec, initial_state=disturbed_start(at_rest, rest, push, push_steps))
