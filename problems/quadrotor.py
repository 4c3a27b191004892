"""Planar quadrotor: a nonlinear, time-invariant problem with a floor and a parameterised hover target."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ocp_toolbox.model.problem import OCP

__all__ = ["hover_ocp"]


def hover_ocp() -> OCP:
    """Planar quadrotor flying to a hover target.

    State ``[x, z, pitch, vx, vz, pitch rate]``, controls the two rotor thrusts in ``0..5`` N
    (mass 0.5 kg, inertia 0.01 kg m^2, arm 0.15 m). Time-invariant with a 2 s horizon at
    ``dt = 0.05`` s (RK4), a floor ``z >= 0``, the target ``(x, z)`` a parameter (default
    ``(0, 1)``), starts around ``(1, 1)`` at rest. The costs are sums of squares (the tracking
    error and the thrust's deviation from hover), so a Gauss-Newton Hessian is exact at a zero
    residual. Noise on the three velocities.

    Returns
    -------
    OCP
    """
    x, u, target = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("target", 2)
    theta = x[2]
    mass, inertia, arm, g = 0.5, 0.01, 0.15, 9.81
    thrust = u[0] + u[1]
    dynamics = ca.vertcat(
        x[3],
        x[4],
        x[5],
        -thrust * ca.sin(theta) / mass,
        thrust * ca.cos(theta) / mass - g,
        arm * (u[1] - u[0]) / inertia,
    )
    error = ca.vertcat(x[0] - target[0], x[1] - target[1], x[2:])
    hover = u - mass * g / 2
    return OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=0.05,
        phase_duration=None,
        horizon=2.0,
        running_cost=ca.sumsqr(error) + 0.1 * ca.sumsqr(hover),
        terminal_cost=20 * ca.sumsqr(error),
        parameters=target,
        parameter_values=[0.0, 1.0],
        control_bounds=([0.0, 0.0], [5.0, 5.0]),
        path_constraints=x[1],
        path_bounds=([0.0], [np.inf]),
        diffusion=np.diag([0, 0, 0, 0.05, 0.05, 0.05]),
        discretization="rk4",
        initial_state=[1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        initial_spread=[0.2, 0.2, 0.1, 0.0, 0.0, 0.0],
        state_names=("x", "z", "pitch", "vx", "vz", "pitch rate"),
        state_units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
        control_names=("left thrust", "right thrust"),
        control_units=("N", "N"),
        name="planar-quadrotor",
    )
