"""Planar point mass against a wall: a linear-quadratic problem with a binding state constraint.

State ``[px, py, vx, vy]`` (position and velocity in the plane), control the acceleration
``[ax, ay]`` in a box, ``p'' = a`` (a double integrator per axis, discretised exactly by
default). The costs pull the mass to a goal that lies *behind* a wall ``px <= wall``
(a path constraint on every sample), so the optimum runs into the wall and slides along it
towards the goal's height: the wall binds from the nominal start. One phase (the horizon),
no reset.

Nominal start: at rest at the origin, the wall 1 m ahead and the goal at ``(1.5, 1.0)``.
Starts are spread +-0.2 m in position and +-0.2 m/s in velocity around it; from every one
of them the wall binds. Noise enters the two velocity channels (``diag(0, 0, s, s)``),
which are the acceleration's channels, as the ``fbsde`` backend requires.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.model.problem import OCP

__all__ = ["wall_ocp"]


def wall_ocp(
    wall: float = 1.0,
    goal: Any = (1.5, 1.0),
    accel_limit: float = 2.0,
    duration: float = 3.0,
    dt: float = 0.05,
    position_weight: float = 1.0,
    velocity_weight: float = 0.1,
    control_weight: float = 0.1,
    terminal_weight: float = 20.0,
    noise_scale: float = 0.1,
    discretization: str = "exact",
) -> OCP:
    """A point mass driven towards a goal behind the wall ``px <= wall``.

    Parameters
    ----------
    wall : float
        Position of the wall in x (m); the path constraint is ``px <= wall`` on every sample.
    goal : (float, float)
        Goal position ``(gx, gy)`` in m; with ``gx > wall`` it lies behind the wall.
    accel_limit : float
        Box ``|ax|, |ay| <= accel_limit`` in m/s^2.
    duration, dt : float
        Horizon (one phase) and sample time in s.
    position_weight, velocity_weight, control_weight : float
        Running cost rate ``wp |p - goal|^2 + wv |v|^2 + wu |a|^2``.
    terminal_weight : float
        Terminal cost ``wT |p - goal|^2 + wT |v|^2``.
    noise_scale : float
        Diffusion ``diag(0, 0, noise_scale, noise_scale)`` on ``[px, py, vx, vy]``.
    discretization : {"exact", "euler", "rk4"}

    Returns
    -------
    OCP
    """
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    p, v = x[0:2], x[2:4]
    g = ca.DM(np.asarray(goal, dtype=float).reshape(2))
    e = p - g
    running = position_weight * ca.sumsqr(e) + velocity_weight * ca.sumsqr(v) + control_weight * ca.sumsqr(u)
    terminal = terminal_weight * (ca.sumsqr(e) + ca.sumsqr(v))
    return OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(v, u),
        dt=dt,
        phase_duration=duration,
        running_cost=running,
        terminal_cost=terminal,
        control_bounds=([-accel_limit] * 2, [accel_limit] * 2),
        path_constraints=x[0:1],
        path_bounds=([-np.inf], [float(wall)]),
        diffusion=np.diag([0.0, 0.0, float(noise_scale), float(noise_scale)]),
        discretization=discretization,
        initial_state=[0.0, 0.0, 0.0, 0.0],
        initial_spread=[0.2, 0.2, 0.2, 0.2],
        state_names=("position x", "position y", "velocity x", "velocity y"),
        state_units=("m", "m", "m/s", "m/s"),
        control_names=("acceleration x", "acceleration y"),
        control_units=("m/s^2", "m/s^2"),
        name="point-mass-wall",
    )
