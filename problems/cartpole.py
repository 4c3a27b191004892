"""Cart-pole: a nonlinear, control-affine problem (pole angle measured from upright).

A cart of mass ``M`` on a rail carries a pole with its mass ``m`` at distance ``l`` from
the pivot. State ``[p, theta, v, omega]``: cart position, pole angle from upright
(positive leaning towards ``+p``), and their rates; control the horizontal force ``F`` on
the cart, in a box. With ``D = M + m sin^2(theta)``::

    p''     = (F + m sin(theta) (l omega^2 - g cos(theta))) / D
    theta'' = (-F cos(theta) - m l omega^2 sin(theta) cos(theta) + (M + m) g sin(theta)) / (l D)

which is affine in ``F``. Two problems, each one phase (the horizon) without reset:

- :func:`stabilization_ocp`: the pole starts 0.3 rad from upright at rest and is to be
  balanced upright with the cart back at the origin (spread +-0.1 in position and angle,
  +-0.2 in the rates; ``initial_angle`` and ``angle_spread`` change the start angles);
- :func:`swing_up_ocp`: the pole starts hanging down (``theta = pi``) and is to be swung
  up and balanced (spread +-0.1 in position and angle, +-0.1 in the rates).

The angle enters the costs as ``1 - cos(theta)`` (zero upright, 2 hanging down), so no
angle wrapping is needed. Noise enters the two velocity channels (``diag(0, 0, s, s)``),
which contain the force's channel ``G(x) = [0, 0, 1/D, -cos(theta)/(l D)]``, as the
``fbsde`` backend requires.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ocp_toolbox.model.problem import OCP

__all__ = ["cartpole_dynamics", "stabilization_ocp", "swing_up_ocp"]


def cartpole_dynamics(
    x: ca.SX, u: ca.SX, g: float = 9.81, cart_mass: float = 1.0, pole_mass: float = 0.1, length: float = 0.5
) -> ca.SX:
    """Continuous-time cart-pole right-hand side ``xdot = f(x, u)``.

    Parameters
    ----------
    x : casadi.SX
        ``[p, theta, v, omega]`` with ``theta`` from upright.
    u : casadi.SX
        Force on the cart.
    g, cart_mass, pole_mass, length : float
        Gravity, cart mass ``M``, pole (point) mass ``m`` and its distance ``l`` from the pivot.

    Returns
    -------
    casadi.SX
        ``(4, 1)``.
    """
    theta, v, omega = x[1], x[2], x[3]
    s, c = ca.sin(theta), ca.cos(theta)
    m, M, ell = pole_mass, cart_mass, length
    D = M + m * s**2
    acc = (u[0] + m * s * (ell * omega**2 - g * c)) / D
    alpha = (-u[0] * c - m * ell * omega**2 * s * c + (M + m) * g * s) / (ell * D)
    return ca.vertcat(v, omega, acc, alpha)


@dataclass(frozen=True)
class _Task:
    """What tells the two cart-pole problems apart: the start, its spread and the running weight on the angle."""

    name: str
    initial_state: tuple[float, float, float, float]
    initial_spread: tuple[float, float, float, float]
    angle_weight: float


#: The swing-up from hanging down at rest; its running weight on the angle is half the stabilisation's.
_SWING_UP = _Task("cartpole-swing-up", (0.0, np.pi, 0.0, 0.0), (0.1, 0.1, 0.1, 0.1), angle_weight=10.0)


def _ocp(
    task: _Task,
    force_limit: float,
    duration: float,
    dt: float,
    noise_scale: float,
    discretization: str,
    g: float,
    cart_mass: float,
    pole_mass: float,
    length: float,
) -> OCP:
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    p, theta, v, omega = x[0], x[1], x[2], x[3]
    wp, wt, wv, ww, wu = 1.0, task.angle_weight, 0.1, 0.1, 0.01
    running = wp * p**2 + wt * (1 - ca.cos(theta)) + wv * v**2 + ww * omega**2 + wu * u[0] ** 2
    tp, tt, tv, tw = 10.0, 100.0, 1.0, 1.0
    terminal = tp * p**2 + tt * (1 - ca.cos(theta)) + tv * v**2 + tw * omega**2
    return OCP(
        states=x,
        controls=u,
        dynamics=cartpole_dynamics(x, u, g=g, cart_mass=cart_mass, pole_mass=pole_mass, length=length),
        dt=dt,
        phase_duration=duration,
        running_cost=running,
        terminal_cost=terminal,
        control_bounds=([-force_limit], [force_limit]),
        diffusion=np.diag([0.0, 0.0, float(noise_scale), float(noise_scale)]),
        discretization=discretization,
        initial_state=task.initial_state,
        initial_spread=task.initial_spread,
        state_names=("cart position", "pole angle from upright", "cart velocity", "pole angular velocity"),
        state_units=("m", "rad", "m/s", "rad/s"),
        control_names=("force",),
        control_units=("N",),
        name=task.name,
    )


def stabilization_ocp(
    initial_angle: float = 0.3,
    angle_spread: float = 0.1,
    force_limit: float = 10.0,
    duration: float = 2.0,
    dt: float = 0.05,
    noise_scale: float = 0.1,
    discretization: str = "rk4",
    g: float = 9.81,
    cart_mass: float = 1.0,
    pole_mass: float = 0.1,
    length: float = 0.5,
) -> OCP:
    """Balance the pole upright from ``initial_angle`` and bring the cart back to the origin.

    Parameters
    ----------
    initial_angle : float
        Nominal start angle from upright in rad (cart at the origin, at rest).
    angle_spread : float
        Half-width of the start angles around ``initial_angle`` (``benchmarks/bench_fbsde_general.py``
        uses ``initial_angle=0, angle_spread=0.4``: the force box binds on the first samples from the
        wider starts).
    force_limit : float
        Box on the force in N.
    duration, dt : float
        Horizon (one phase) and sample time in s.
    noise_scale : float
        Diffusion ``diag(0, 0, noise_scale, noise_scale)`` on ``[p, theta, v, omega]``.
    discretization : {"rk4", "euler"}
    g, cart_mass, pole_mass, length : float
        See :func:`cartpole_dynamics`.

    Returns
    -------
    OCP
    """
    start, spread = (0.0, float(initial_angle), 0.0, 0.0), (0.1, float(angle_spread), 0.2, 0.2)
    task = _Task("cartpole-stabilization", start, spread, angle_weight=20.0)
    return _ocp(task, force_limit, duration, dt, noise_scale, discretization, g, cart_mass, pole_mass, length)


def swing_up_ocp(
    force_limit: float = 10.0,
    duration: float = 3.0,
    dt: float = 0.05,
    noise_scale: float = 0.1,
    discretization: str = "rk4",
    g: float = 9.81,
    cart_mass: float = 1.0,
    pole_mass: float = 0.1,
    length: float = 0.5,
) -> OCP:
    """Swing the pole up from hanging down (``theta = pi``) and balance it with the cart near the origin.

    Parameters
    ----------
    force_limit, duration, dt, noise_scale, discretization, g, cart_mass, pole_mass, length
        As in :func:`stabilization_ocp`; the horizon is 3 s by default (2 s there).

    Returns
    -------
    OCP
    """
    return _ocp(_SWING_UP, force_limit, duration, dt, noise_scale, discretization, g, cart_mass, pole_mass, length)
