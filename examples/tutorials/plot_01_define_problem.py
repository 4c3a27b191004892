"""
Define your own problem
=======================

A problem is an :class:`ocp_toolbox.OCP`: the model written once in CasADi symbols. Every
backend reads it from there, so this page writes a cart-pole from scratch, asks the OCP what
structure it has, solves it with the backends that take it and runs them in closed loop.
"""

# %%
# The model
# ---------
# A cart of mass ``M`` on a rail carries a pole with a point mass ``m`` at distance ``l``;
# the state is ``[p, theta, v, omega]`` (cart position, pole angle from upright and their
# rates), the control the force ``F`` on the cart. The dynamics are nonlinear but affine in
# ``F``.
import casadi as ca
import numpy as np

import ocp_toolbox as ot
from ocp_toolbox import plotting

x = ca.SX.sym("x", 4)
u = ca.SX.sym("u", 1)
p, theta, v, omega = x[0], x[1], x[2], x[3]
g, M, m, ell = 9.81, 1.0, 0.1, 0.5
s, c = ca.sin(theta), ca.cos(theta)
D = M + m * s**2
p_acc = (u[0] + m * s * (ell * omega**2 - g * c)) / D
theta_acc = (-u[0] * c - m * ell * omega**2 * s * c + (M + m) * g * s) / (ell * D)

# %%
# The problem
# -----------
# Balance the pole upright and bring the cart back to the origin within 2 s (one phase of
# 40 samples, no reset), with the force in a box and the cart on a 0.6 m track (a path
# constraint on every sample). The running cost is a *rate* (the OCP multiplies it by
# ``dt``); the terminal cost is charged at the phase end. The noise enters the two velocity
# channels, the force's channels.
ocp = ot.OCP(
    states=x,
    controls=u,
    dynamics=ca.vertcat(v, omega, p_acc, theta_acc),
    dt=0.05,
    phase_duration=2.0,
    running_cost=p**2 + 2 * (1 - c) + 0.1 * v**2 + 0.1 * omega**2 + 0.01 * u[0] ** 2,
    terminal_cost=10 * (p**2 + 2 * (1 - c) + v**2 + omega**2),
    control_bounds=([-10.0], [10.0]),
    path_constraints=p,
    path_bounds=([-0.6], [0.6]),
    diffusion=np.diag([0.0, 0.0, 0.1, 0.1]),
    discretization="rk4",
    initial_state=[0.0, 0.3, 0.0, 0.0],
    initial_spread=[0.1, 0.1, 0.2, 0.2],
    state_names=("cart position", "pole angle", "cart velocity", "pole rate"),
    state_units=("m", "rad", "m/s", "rad/s"),
    control_names=("force",),
    control_units=("N",),
    name="my-cartpole",
)
print(ocp.describe())

# %%
# What structure it has
# ---------------------
# The structure queries answer with CasADi what a backend needs to know, or raise an
# :class:`~ocp_toolbox.errors.UnsupportedProblemError` saying which part is missing.
f, G = ocp.control_affine("this tutorial")
print("G(x0) =", np.array(G(ocp.initial_state)).ravel())
try:
    ocp.affine_dynamics("osqp-mpc")
except ot.UnsupportedProblemError as exc:
    print("affine_dynamics:", exc)

# %%
# Which backends take it
# ----------------------
# ``check_problem`` is what the backend runs when it is built.
for name in ot.available_solvers():
    try:
        ot.solver_class(name).check_problem(ocp)
        print(f"{name:10s} takes it")
    except ot.UnsupportedProblemError as exc:
        print(f"{name:10s} refuses: {exc}")

# %%
# An open-loop plan
# -----------------
# ``ipopt-ms`` solves the nonlinear problem by multiple shooting; ``lqr`` linearises it
# around the upright rest state (the default operating point, the origin) and ignores the
# box and the track.
ipopt = ot.make_solver("ipopt-ms", ocp)
lqr = ot.make_solver("lqr", ocp)
plan = ipopt.solve(ocp.initial_state)
print("ipopt-ms:", plan.status, f"cost {plan.cost:.4f}", f"{plan.stats['iterations']} iterations")
lq_plan = lqr.solve(ocp.initial_state)
print("lqr     :", lq_plan.status, f"cost {lq_plan.cost:.4f}", f"largest force {np.abs(lq_plan.u).max():.1f} N")
fig = plotting.phase_timeline(ocp, plan, title="ipopt-ms: open-loop plan from the nominal start")

# %%
# In closed loop
# --------------
# Controllers share one call, ``u = ctrl(x, k)``; :func:`ocp_toolbox.simulate` runs any of
# them on the OCP's own model with the same noise draws, and :func:`ocp_toolbox.evaluate`
# computes the same metrics for each.
starts = ocp.sample_initial_states(6, 0)  # uniform in initial_state +- initial_spread, seed 0
for name, solver in (("ipopt-ms", ipopt), ("lqr", lqr)):
    traj = ot.simulate(ocp, solver.controller(), starts, n_phases=1, noise_scale=0.5, seed=0)
    metrics = ot.evaluate(ocp, traj)
    print(
        f"{name:8s} success {metrics['success_rate']:.0%}, mean cost {metrics['cost_mean']:.4f}, "
        f"median call (6 states) {1e6 * metrics['call_time_median']:.0f} us"
    )

# %%
# ``lqr`` asks for forces beyond the box (the simulator clips them to the box it applies), and
# :func:`~ocp_toolbox.evaluate` counts a rollout whose requested controls leave the box as not
# succeeding: its mean cost is over the rollouts that stayed within the box. The receding-horizon
# NLP keeps every request inside it.
fig = plotting.phase_timeline(ocp, traj, title="lqr in closed loop, 6 spread starts, noise 0.5")
