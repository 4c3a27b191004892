"""The problems of the peer comparison: the paper's LIPM, a time-invariant LQ box problem, the cart-pole.

The LQ box problem (:func:`mass_spring_ocp`) is defined here rather than registered in ``problems/``:
it exists for this comparison (the problem TinyMPC and python-control's MPC examples are made for),
and keeping it beside the benchmark leaves the registry's problem list as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

import ocp_toolbox as ot

__all__ = ["ProblemSpec", "PROBLEMS", "LINEAR_TOL", "NONLINEAR_TOL", "mass_spring_ocp", "discrete_are", "make"]


def discrete_are(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, iterations: int = 100000) -> np.ndarray:
    """The stabilising solution ``P`` of ``P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA`` (fixed-point iteration).

    Parameters
    ----------
    A, B : ndarray
        The discrete model ``x+ = A x + B u``.
    Q, R : ndarray
        Stage weights of ``x'Qx + u'Ru``.
    iterations : int
        Most iterations of the recursion (it stops when ``P`` no longer changes, relative 1e-14).

    Returns
    -------
    ndarray
        ``P``, symmetric.
    """
    P = Q.copy()
    for _ in range(iterations):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        nxt = Q + A.T @ P @ (A - B @ K)
        nxt = 0.5 * (nxt + nxt.T)
        if np.abs(nxt - P).max() <= 1e-14 * max(1.0, np.abs(P).max()):
            return nxt
        P = nxt
    return P


def mass_spring_ocp(
    stiffness: float = 1.0,
    damping: float = 0.1,
    force_limit: float = 0.5,
    dt: float = 0.1,
    duration: float = 0.5,
    state_weight: float = 1.0,
    control_weight: float = 0.1,
    noise_scale: float = 1.0,
) -> ot.OCP:
    """Two unit masses on springs, the force on the first in a box: time-invariant, linear-quadratic.

    States ``[p1, p2, v1, v2]``: mass 1 is tied to a wall and to mass 2 by springs of stiffness
    ``k``, with damping ``c`` on each mass; the force ``F`` acts on mass 1, ``|F| <= force_limit``.
    Zero-order hold (``discretization="exact"``). Running cost rate
    ``state_weight |x|^2 + control_weight F^2``; terminal cost ``x' P x`` with ``P`` the
    infinite-horizon cost-to-go of the discrete stage cost ``dt * (running cost)`` (the usual MPC
    terminal weight, and the terminal weight TinyMPC builds in for ``rho = 0``). No phases
    (``phase_duration=None``); the default horizon ``duration`` (5 samples) is only the block
    :func:`ocp_toolbox.simulate` counts in ``n_phases`` here: the comparison gives every controller
    30 samples. The nominal start displaces mass 1 by 1 m, so the force box binds for the first
    samples and again as the masses swing back; starts are spread +-0.3 in every state.

    Parameters
    ----------
    stiffness, damping : float
        Spring stiffness ``k`` and damping ``c``.
    force_limit : float
        Box on the force.
    dt, duration : float
        Sample time and default horizon (s); the horizon is also the block of a closed loop.
    state_weight, control_weight : float
        Weights of the running cost rate.
    noise_scale : float
        Diffusion ``diag(0, 0, s, s)``: noise on the two velocities (simulated at a fraction of it).

    Returns
    -------
    ot.OCP
    """
    k, c = float(stiffness), float(damping)
    Ac = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-2 * k, k, -c, 0], [k, -k, 0, -c]], dtype=float)
    Bc = np.array([[0.0], [0.0], [1.0], [0.0]])
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    running = state_weight * ca.sumsqr(x) + control_weight * ca.sumsqr(u)
    common = dict(
        states=x,
        controls=u,
        dynamics=ca.mtimes(ca.DM(Ac), x) + ca.mtimes(ca.DM(Bc), u),
        dt=dt,
        phase_duration=None,
        horizon=duration,
        running_cost=running,
        control_bounds=([-force_limit], [force_limit]),
        diffusion=np.diag([0.0, 0.0, float(noise_scale), float(noise_scale)]),
        discretization="exact",
        initial_state=[1.0, 0.0, 0.0, 0.0],
        initial_spread=[0.3, 0.3, 0.3, 0.3],
        state_names=("position 1", "position 2", "velocity 1", "velocity 2"),
        state_units=("m", "m", "m/s", "m/s"),
        control_names=("force",),
        control_units=("N",),
        name="mass-spring-box",
    )
    # The terminal weight from the discrete model and the stage cost of a first definition without it.
    first = ot.OCP(**common)
    model = first.affine_dynamics("mass_spring_ocp")
    H = first.quadratic_running_cost("mass_spring_ocp").hessian  # of the rate 1/2 z'Hz, z = [x; u]
    nx = first.nx
    P = discrete_are(model.A, model.B, 0.5 * dt * H[:nx, :nx], 0.5 * dt * H[nx:, nx:])
    return ot.OCP(**common, terminal_cost=ca.bilin(ca.DM(P), x, x))


@dataclass(frozen=True)
class ProblemSpec:
    """One problem of the comparison: how it is built, its horizon and closed loop, what is exact on it.

    Attributes
    ----------
    key : str
        The command-line name (``lipm``, ``lq``, ``cartpole``).
    title : str
        What the report calls it.
    horizon : int
        The MPC horizon in samples, the same for every controller.
    steps : int
        Closed-loop samples per rollout (whole blocks of the OCP's ``N``).
    noise : float
        The noise scale of the noisy rollouts (times the OCP's diffusion).
    linear : bool
        Linear-quadratic: exact MPCs must agree to :data:`LINEAR_TOL`, else to :data:`NONLINEAR_TOL`.
    fbsde : bool
        A pretrained ``fbsde`` checkpoint ships for this problem.
    quick_steps : int
        ``steps`` under ``--quick``.
    start_scale : float
        The starts beside the nominal one are drawn from the OCP's start box shrunk by this factor.
        The LIPM's: 0.8, so that every start is recoverable (from 0.3 m/s below the nominal velocity in
        both axes the CoP box +-0.075 cannot stop the walker falling back: the CoP saturates and every
        controller applies the same controls), while the box still binds (it does from about 0.1 m/s off).
    """

    key: str
    title: str
    horizon: int
    steps: int
    noise: float
    linear: bool
    fbsde: bool
    quick_steps: int
    start_scale: float = 1.0

    def build(self) -> ot.OCP:
        """The OCP."""
        return make(self.key)


def make(key: str) -> ot.OCP:
    """The OCP of a problem key (``lipm``, ``lq``, ``cartpole``).

    Parameters
    ----------
    key : str

    Returns
    -------
    ot.OCP
    """
    if key == "lipm":
        return ot.make_problem("lipm")
    if key == "lq":
        return mass_spring_ocp()
    if key == "cartpole":
        return ot.make_problem("cartpole-stabilization")
    raise KeyError(key)


#: Relative closed-loop cost agreement required of exact MPCs on a linear-quadratic problem: each
#: solves the same convex QP to its solver's tolerance (IPOPT 1e-8, OSQP eps 1e-7, DAQP exact).
LINEAR_TOL = 1e-6
#: The same on a nonlinear problem: IPOPT's tol 1e-8 against SQP's kkt_tol 1e-6 on a nonconvex NLP
#: (benchmarks/bench_rti.py holds the SQP optimum to ipopt-ms's at this level).
NONLINEAR_TOL = 1e-5

PROBLEMS: dict[str, ProblemSpec] = {
    "lipm": ProblemSpec("lipm", "LIPM walking (the paper's), CoP box +-0.075", 60, 140, 0.05, True, True, 35, 0.6),
    "lq": ProblemSpec("lq", "mass-spring LQ, force box +-0.5 (time-invariant)", 30, 30, 0.1, True, False, 5),
    "cartpole": ProblemSpec("cartpole", "cart-pole stabilisation (nonlinear)", 40, 40, 1.0, False, False, 40),
}
