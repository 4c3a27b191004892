"""
Nonlinear MPC by the real-time iteration
========================================

``osqp-mpc`` solves an affine-quadratic problem by one condensed QP per call; any other smooth
problem goes through SQP on condensed QPs of its linearisation, and its controller through the
real-time iteration (RTI): one QP per sample about the previous plan shifted, split into a
*preparation* that needs no measurement and a *feedback* that does. This page flies a planar
quadrotor to a hover target with it: one plan beside ``ipopt-ms``'s, a real-time loop written
out, the same closed loop through ``ot.simulate``, and the trajectory. The method is described on
:doc:`../backends/osqp-mpc`.
"""

# %%
# The problem
# -----------
# The registered ``planar-quadrotor``: state ``[x, z, pitch, vx, vz, pitch rate]``, the two rotor
# thrusts in ``0..5`` N, RK4 steps of 0.05 s, a floor ``z >= 0`` and a hover target ``(x, z)``
# given as a parameter (default ``(0, 1)``); its nominal start is at rest at ``(1, 1)``. The
# dynamics are nonlinear (the thrust turns with the pitch); the costs are sums of squares, which
# ``osqp-mpc`` finds in their expressions, so its QPs take a Gauss-Newton Hessian.
import matplotlib.pyplot as plt
import numpy as np

import ocp_toolbox as ot

ocp = ot.make_problem("planar-quadrotor")
print(ocp.describe())
print("backends that take it:", ot.available_solvers(ocp))

# %%
# One plan, beside ``ipopt-ms``
# -----------------------------
# The start is harder than the nominal one: low, tilted and falling towards the floor.
# ``solve`` runs SQP to its KKT tolerance (``kkt_tol``, 1e-6 by default): ``SOLVED`` only there.
# The QPs are solved by DAQP, an active-set solver. ``jit=True`` would compile the linearisation
# to C (faster preparations, at the price of a C compiler and a compilation when the solver is
# built); it is left off here, so this page builds without a compiler.
mpc = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
ipopt = ot.make_solver("ipopt-ms", ocp)
x0 = np.array([1.0, 0.3, 0.3, 0.0, -1.5, 0.0])  # 0.3 m above the floor, falling at 1.5 m/s, tilted
plan = mpc.solve(x0)
reference = ipopt.solve(x0)
print(f"osqp-mpc  {plan.status!s:8s} cost {plan.cost:.8f}")
print(f"ipopt-ms  {reference.status!s:8s} cost {reference.cost:.8f}")
s = plan.stats
print(f"SQP: {s['sqp_iterations']} iterations, KKT residual {s['kkt_residual']:.1e}, {s['hessian']} Hessian")
print(f"largest control difference: {np.abs(plan.u - reference.u).max():.1e} N")

# %%
# A real-time loop
# ----------------
# What a robot runs: measure, call the controller, apply, and, while waiting for the next
# sample, prepare it. The first call from a state runs SQP to convergence; every later call is
# one RTI, reported ``REAL_TIME_ITERATE`` (usable, but one QP about a plan that has not
# converged). ``ctrl.prepare(k)`` linearises and condenses about the shifted plan, so the call at
# ``k`` is the feedback alone: the QP's vectors for the measured state and one QP solve. The
# "robot" is the OCP's own model with the problem's noise on the velocities, drawn as
# ``ot.simulate`` draws it (seed 0).
n_samples = 2 * ocp.N  # 4 s
noise = ot.draw_noise(0, 1, n_samples, ocp.nw)[0] @ (ocp.diffusion * np.sqrt(ocp.dt)).T
ctrl = mpc.controller()
ctrl.reset()
x = x0.copy()
states, controls, statuses, prep, feedback, kkt = [x], [], [], [], [], []
for k in range(n_samples):
    u = ctrl(x, k)  # the feedback (the first call: SQP to convergence)
    stats = ctrl.last_plans[0].stats
    statuses.append(ctrl.last_status[0])
    if "feedback_time" in stats:
        prep.append(stats["preparation_time"])
        feedback.append(stats["feedback_time"])
        kkt.append(stats["kkt_residual_before"])
    x = np.asarray(ocp.step(x, u, ocp.parameter(k))).ravel() + noise[k]  # the plant
    ctrl.prepare(k + 1)  # until the next sample: the preparation of the next call
    states.append(x)
    controls.append(u)
states, controls = np.array(states), np.array(controls)
print({str(st): statuses.count(st) for st in dict.fromkeys(statuses)})
print("end state:", np.round(states[-1], 3))

# %%
# The stats of each RTI call say how long its two phases took on the machine that built this
# page (``jit=True`` shortens the preparation), and give the KKT residual of the plan the
# previous call linearised about: no sample's iteration converges, but the residual shrinks as
# the quadrotor settles.
print(f"median preparation {1e3 * np.median(prep):.2f} ms, median feedback {1e3 * np.median(feedback):.3f} ms")
print(f"KKT residual before the call: {np.nanmax(kkt):.2g} at most, {kkt[-1]:.2g} at the end")

# %%
# The same closed loop through ``ot.simulate``
# --------------------------------------------
# ``ot.simulate`` runs the same plant with the same noise draws; it does not call
# ``ctrl.prepare``, so each of its calls prepares itself, with the same result. ``ipopt-ms`` in
# closed loop (one NLP to convergence per sample, warm started) faces the same draws.
traj = ot.simulate(ocp, mpc.controller(), x0, n_phases=2, noise_scale=1.0, seed=0)
print(f"largest state difference to the loop above: {np.abs(traj.x[0] - states).max():.1e}")
closed_ipopt = ot.simulate(ocp, ipopt.controller(), x0, n_phases=2, noise_scale=1.0, seed=0)
runs = {"osqp-mpc (RTI)": traj, "ipopt-ms": closed_ipopt}
for label, run in runs.items():
    m = ot.evaluate(ocp, run)
    print(
        f"{label:15s} success {m['success_rate']:.0%}  cost {m['cost_mean']:.5f}  "
        f"lowest z {run.x[0, :, 1].min():.3f} m  statuses {run.statuses()}"
    )

# %%
# The trajectory
# --------------
# The path in the vertical plane and the pitch of both closed loops (the two lie on top of each
# other), the RTI's thrusts against their box (both rotors at full thrust to stop the fall), and
# the KKT residual the RTI carries along the loop.
t = ocp.dt * np.arange(n_samples + 1)
fig, axes = plt.subplots(2, 2, figsize=(9, 6))
for label, run in runs.items():
    axes[0, 0].plot(run.x[0, :, 0], run.x[0, :, 1], label=label)
axes[0, 0].plot(*ocp.parameter(0), "k*", ms=10, label="target")
axes[0, 0].set_xlabel("x [m]")
axes[0, 0].set_ylabel("z [m]")
axes[0, 0].axhline(0.0, c="k", lw=0.8)  # the floor
axes[0, 0].set_ylim(-0.1, 1.3)
axes[0, 0].legend(loc="upper right")
for label, run in runs.items():
    axes[0, 1].plot(t, run.x[0, :, 2], label=label)
axes[0, 1].set_xlabel("time [s]")
axes[0, 1].set_ylabel("pitch [rad]")
axes[1, 0].step(t[:-1], controls[:, 0], where="post", label="left")
axes[1, 0].step(t[:-1], controls[:, 1], where="post", label="right")
axes[1, 0].axhline(ocp.u_ub[0], ls="--", c="k", lw=0.8)
axes[1, 0].axhline(ocp.u_lb[0], ls="--", c="k", lw=0.8)
axes[1, 0].set_xlabel("time [s]")
axes[1, 0].set_ylabel("thrust [N]")
axes[1, 0].legend()
axes[1, 1].semilogy(t[1 : 1 + len(kkt)], kkt)
axes[1, 1].set_xlabel("time [s]")
axes[1, 1].set_ylabel("KKT residual before the call")
fig.suptitle("Planar quadrotor, osqp-mpc by the real-time iteration (noise seed 0)")
fig.tight_layout()
