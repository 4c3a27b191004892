"""
Swap solvers by name and compare them
=====================================

Every backend is chosen by name, takes its options as keywords and hands out a controller
with the same call, so comparing them is a loop. This page runs each installed backend in
closed loop on the paper's walking problem (the LIPM) with the same starts and the same noise
draws, and compares them with the same metrics.
"""

# %%
# The problem and the backends
# ----------------------------
import numpy as np

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems import lipm
from solvers.osqp_mpc.backends import qp_solver_names

ocp = lipm.walking_ocp(cop_limit=0.15)  # the LIPM with the CoP box of the paper's walking figures, +-0.15 m
print(ocp.describe())
print("installed backends:", ot.available_solvers())

# %%
# Options are keywords; each backend's page lists them (:doc:`../backends/index`). ``fbsde``
# loads its shipped checkpoint for this problem; the MPCs plan over one step (35 samples).
options = {"fbsde": {"pretrained": True}, "osqp-mpc (daqp)": {"qp_solver": "daqp"}}
names = ot.available_solvers()
if "daqp" in qp_solver_names():  # DAQP comes with the qp extra: pip install -e ".[qp]"
    names.append("osqp-mpc (daqp)")
solvers = {label: ot.make_solver(label.split(" ")[0], ocp, **options.get(label, {})) for label in names}

# %%
# Open loop from the nominal start
# --------------------------------
# ``solve`` plans over the horizon. From the nominal start the box does not bind: the MPCs and
# ``lqr`` find the same plan, and ``fbsde``'s plan (the noiseless rollout of its policy) costs a
# little more.
for label, solver in solvers.items():
    sol = solver.solve(ocp.initial_state)
    outside = np.maximum(np.abs(sol.u) - ocp.u_ub, 0).max()
    print(f"{label:16s} {sol.status!s:9s} cost {sol.cost:.5f}  box exceeded by {outside:.3f} m")

# %%
# Closed loop, same draws
# -----------------------
# Eight starts spread +-0.3 m/s around the nominal velocity, four steps, noise 0.1. ``prepare()`` sets
# up what later calls need (one QP or NLP per phase offset), so no control call pays for it.
starts = ocp.sample_initial_states(8, 0)
runs, rows = {}, []
for label, solver in solvers.items():
    solver.prepare()
    traj = ot.simulate(ocp, solver.controller(), starts, n_phases=4, noise_scale=0.1, seed=0)
    m = ot.evaluate(ocp, traj)
    runs[label] = traj
    rows.append((label, m["success_rate"], m["cost_mean"], m["max_control_violation"], m["call_time_median"]))

print(f"{'solver':16s} {'success':>8s} {'mean cost':>10s} {'box viol.':>10s} {'median call':>12s}")
for label, success, cost, viol, t in rows:
    cost_text = "-" if cost is None else f"{cost:.4f}"
    print(f"{label:16s} {success:8.0%} {cost_text:>10s} {viol:10.3f} {1e6 * t:9.0f} us")

# %%
# ``lqr`` ignores the box: the simulator clips its requests, and the rollouts whose requests
# left the box do not count as successful, so its mean cost is over the easier half of the
# starts and not comparable (the benchmark's ``/ best`` column compares solvers on the rollouts
# that succeed for all of them).
#
# The call time above is per call on the batch of eight states (the MPCs solve one problem
# per state; ``fbsde`` and ``lqr`` evaluate the batch at once). The benchmark
# (:doc:`plot_03_benchmark`) times single-state calls.
#
# The start-to-end velocity map of each step (the paper's Fig. 2 type) shows the backends
# side by side:
fig = plotting.phase_map(ocp, {k: runs[k] for k in runs if k != "osqp-mpc (daqp)"}, states=2)

# %%
# and the walk of one rollout in the world frame, foot by foot:
fig = plotting.world_path(ocp, runs["osqp-mpc"], controls=(0, 1), rollouts=[0], title="osqp-mpc, rollout 0")

# %%
# The same plan from another QP solver
# ------------------------------------
# ``osqp-mpc`` with DAQP solves the same QP: the closed loops agree to the solvers' tolerance.
if "osqp-mpc (daqp)" in runs:
    print("largest control difference:", np.abs(runs["osqp-mpc"].u - runs["osqp-mpc (daqp)"].u).max())
