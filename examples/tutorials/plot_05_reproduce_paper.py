"""
Reproduce the paper
===================

``ocp-toolbox reproduce`` rebuilds the experiments of Dai et al. (arXiv 2107.07931,
section V) and writes each claim of the paper beside the measured figure; its full output,
from a run made while this site was built, is on :doc:`../paper`. This page rebuilds one of
them by hand from the toolbox's pieces: the paper's Fig. 2, the start-to-end velocity map of
one footstep, beside the exact one-step optimum.
"""

# %%
# The command
# -----------
# ``ocp-toolbox reproduce --out reproduce-out`` (about 15 s with the shipped policies;
# ``--retrain`` trains them afresh first, a few minutes) writes the figures, ``summary.md`` and
# ``numbers.json``; a part that cannot be done (a backend not installed) is listed in the
# summary and the command exits 1. The experiments live beside the problem,
# ``problems/lipm/reproduce.py``, registered as ``dai2021``.
#
# Fig. 2 by hand
# --------------
# 64 start velocities spread evenly over the nominal +-0.3 m/s on both axes, one footstep with
# the shipped policy, noiseless and at noise 0.1 (the simulations' scale: at the paper's scale
# even optimal control diverges), with the CoP box +-0.15 of the paper's figures.
import numpy as np

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems import lipm

ocp = lipm.walking_ocp(cop_limit=0.15)
policy = ot.make_solver("fbsde", ocp, pretrained=True)
offsets = np.linspace(-1.0, 1.0, 64)[:, None] * ocp.initial_spread[2:]
starts = np.tile(ocp.initial_state, (64, 1))
starts[:, 2:] += offsets
runs = {
    "noiseless": ot.simulate(ocp, policy.controller(), starts, n_phases=1, noise_scale=0.0, seed=0),
    "noise 0.1": ot.simulate(ocp, policy.controller(), starts, n_phases=1, noise_scale=0.1, seed=0),
}
fig = plotting.phase_map(ocp, runs, states=2, title="Fig. 2: start and end velocity of one step, box +-0.15")

# %%
# The paper's claim: starts "map to a very small interval" near the nominal velocity. The
# exact one-step optimum from the same starts (``osqp-mpc`` planning over exactly one step,
# open loop) says how small it can be.
optimum = ot.make_solver("osqp-mpc", ocp, horizon=ocp.N).solve(starts)
end = runs["noiseless"].phase_end[:, 0, 2]
noisy = runs["noise 0.1"].phase_end[:, 0, 2]
best = optimum.x[:, -1, 2]
print(f"nominal velocity          {ocp.initial_state[2]:.4f} m/s")
print(f"start velocities          std {np.std(starts[:, 2]):.4f}")
print(f"policy, noiseless: end    std {np.std(end):.4f}, mean {np.mean(end):.4f}")
print(f"exact one-step optimum    std {np.std(best):.4f}, mean {np.mean(best):.4f}")
print(f"policy, noise 0.1: end    std {np.std(noisy):.4f}, mean {np.mean(noisy):.4f}")
cost = ot.evaluate(ocp, runs["noiseless"])["cost_mean"]
print(f"policy cost / optimum     {cost / np.mean(optimum.cost):.4f}")
