"""Pendulum swing-up: a nonlinear, control-affine problem (angle measured from upright).

``theta'' = (g / l) sin(theta) - b theta' + u / (m l^2)``; the pendulum starts hanging
down (``theta = pi``) and is to be brought upright (``theta = 0``) within the horizon,
with the torque bounded. It has no phases beyond the one horizon and no reset; noise
enters the velocity channel, so the torque channel lies in the diffusion's range.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ocp_toolbox.model.problem import OCP

__all__ = ["swing_up_ocp"]


def swing_up_ocp(
    g: float = 9.81,
    length: float = 1.0,
    mass: float = 1.0,
    damping: float = 0.1,
    torque_limit: float = 5.0,
    duration: float = 3.0,
    dt: float = 0.05,
    noise_scale: float = 0.1,
    discretization: str = "rk4",
) -> OCP:
    """A torque-limited pendulum swing-up OCP.

    Parameters
    ----------
    g, length, mass, damping : float
        Gravity, rod length, point mass and viscous damping.
    torque_limit : float
        Box on the torque (``inf`` for none).
    duration, dt : float
        Horizon (one phase) and sample time.
    noise_scale : float
        Diffusion ``diag(0, noise_scale)`` on ``[theta, theta']``.
    discretization : {"rk4", "euler"}

    Returns
    -------
    OCP
    """
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    theta, omega = x[0], x[1]
    dynamics = ca.vertcat(omega, g / length * ca.sin(theta) - damping * omega + u / (mass * length**2))
    # 1 - cos(theta) is zero upright and 2 hanging down: a smooth angle cost without wrapping.
    running = 10.0 * (1 - ca.cos(theta)) + 0.1 * omega**2 + 0.05 * u**2
    terminal = 100.0 * (1 - ca.cos(theta)) + 10.0 * omega**2
    return OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=dt,
        phase_duration=duration,
        running_cost=running,
        terminal_cost=terminal,
        control_bounds=([-torque_limit], [torque_limit]),
        diffusion=np.diag([0.0, float(noise_scale)]),
        discretization=discretization,
        initial_state=[np.pi, 0.0],
        initial_spread=[0.1, 0.1],
        state_names=("angle from upright", "angular velocity"),
        state_units=("rad", "rad/s"),
        control_names=("torque",),
        control_units=("N m",),
        name="pendulum-swing-up",
    )
