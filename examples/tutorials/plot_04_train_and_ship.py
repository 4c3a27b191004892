"""
Train and ship an FBSDE policy
==============================

The ``fbsde`` backend learns a feedback policy (an LSTM over the samples of a phase) from
sampled stochastic rollouts of the problem. This page trains one for a few seconds, checks it
in closed loop against the MPC and the shipped policy, saves it, exports one policy step to
ONNX and runs the deployment loop in onnxruntime.
"""

# %%
# Training
# --------
# On a linear-quadratic problem such as the LIPM the policy starts at the clipped Riccati
# feedback (``skip_init="auto"``) and training shapes it where the box binds, so a short run
# is already close to the optimum. The shipped checkpoints took 600 iterations of 256 rollouts
# (about 50 s); here 40 iterations of 128 and a short value fit.
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import ocp_toolbox as ot
from problems import lipm

ocp = lipm.walking_ocp(cop_limit=0.15)
fb = ot.make_solver("fbsde", ocp)
t0 = time.perf_counter()
history = fb.train(
    iterations=40, batch_size=128, seed=0, progress=False, value_fit_iterations=100, value_fit_samples=2048
)
print(f"trained in {time.perf_counter() - t0:.1f} s")

fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(history["iteration"], history["cost"], "o-", label="mean realised cost of the batch")
ax.plot(history["iteration"], history["loss"], "s--", label="loss")
ax.set_xlabel("iteration")
ax.set_title("fbsde training, LIPM with CoP box +-0.15")
_ = ax.legend()

# %%
# In closed loop
# --------------
# The same sixteen spread starts and noise draws for the new policy, the shipped one and the
# receding-horizon MPC.
starts = ocp.sample_initial_states(16, 0)
contenders = {
    "trained here": fb,
    "shipped": ot.make_solver("fbsde", ocp, pretrained=True),
    "osqp-mpc (H=60)": ot.make_solver("osqp-mpc", ocp, horizon=60),
}
for label, solver in contenders.items():
    m = ot.evaluate(ocp, ot.simulate(ocp, solver.controller(), starts, n_phases=4, noise_scale=0.1, seed=0))
    print(f"{label:16s} success {m['success_rate']:.0%}  mean cost {m['cost_mean']:.4f}")

# %%
# Saving and loading
# ------------------
# A checkpoint holds the weights, the options, the training record and the problem's
# fingerprint; loading it for another problem is a ``CheckpointError``.
work = Path(tempfile.mkdtemp(prefix="fbsde-tutorial-"))
fb.save(work / "policy.npz")
again = ot.make_solver("fbsde", ocp, checkpoint=work / "policy.npz")
x = ocp.initial_state
print("same control after loading:", np.allclose(again.controller()(x, 0), fb.controller()(x, 0)))

# %%
# Exporting one policy step to ONNX
# ---------------------------------
# :func:`solvers.fbsde.onnx_export.export_onnx` writes the step the controller runs (LSTM cell,
# value-gradient head, ``-1/2 R^{-1} G^T``, the clip to the box and the safe fallback) as a
# float64 ONNX graph with inputs the states ``x`` ``(B, nx)``, the recurrent state ``s``
# ``(B, 2 hidden)``, the sample index ``k`` and a ``restart`` flag, and outputs the control
# ``u``, the next recurrent state ``s_next`` and a ``safe_fallback`` flag per row. It needs the
# ``onnx`` extra (``pip install -e ".[onnx]"``); without it this page stops here.
import importlib.util  # noqa: E402

from solvers.fbsde.onnx_export import export_onnx  # noqa: E402

HAVE_ONNX = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime"))
if HAVE_ONNX:
    import onnxruntime as ort

    path = export_onnx(fb, work / "policy.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    print({key: meta[key] for key in ("N", "nx", "nu", "hidden", "dt")})
    print([(i.name, i.shape, i.type) for i in sess.get_inputs()])
    print([(o.name, o.shape, o.type) for o in sess.get_outputs()])
else:
    print('onnx/onnxruntime are not installed: pip install -e ".[onnx]" to export and run the policy')

# %%
# The deployment loop
# -------------------
# What a robot runs: measure, call the model with the recurrent state it returned last time,
# apply the control. The graph restarts the recurrent state itself at every phase start
# (``k mod N == 0``); ``restart`` only matters for a first call in the middle of a phase. Here
# the "robot" is the OCP's own discrete model (``ocp.step``), with the reset into the next
# foot's frame at every phase end, for four steps.


def deploy(sess: "ort.InferenceSession", x0: np.ndarray, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Run the exported policy on the OCP's model; the states (n_samples + 1, nx) and controls (n_samples, nu)."""
    meta = sess.get_modelmeta().custom_metadata_map
    N, hidden = int(meta["N"]), int(meta["hidden"])
    x = np.array([x0], dtype=np.float64)  # (1, nx): a batch of one state
    s = np.zeros((1, 2 * hidden))  # the recurrent state, carried from call to call
    states, controls = [x[0].copy()], []
    for k in range(n_samples):
        feed = {"x": x, "s": s, "k": np.array(k, dtype=np.int64), "restart": np.array(k == 0)}
        u, s, fallback = sess.run(None, feed)
        controls.append(u[0])
        x = np.array(ocp.step(x[0], u[0], ocp.parameter(k % ocp.N))).reshape(1, -1)  # the plant
        if (k + 1) % N == 0:
            x = np.array(ocp.reset(x[0], ocp.parameter(ocp.N))).reshape(1, -1)  # the next foot's frame
        states.append(x[0].copy())
    return np.array(states), np.array(controls)


x0 = ocp.initial_state + [0.0, 0.0, -0.2, 0.1]  # a slow start in x, a fast one in y
if HAVE_ONNX:
    states, controls = deploy(sess, x0, 4 * ocp.N)

    # The same four steps through the Python controller give the same controls:
    traj = ot.simulate(ocp, fb.controller(), x0, n_phases=4)
    print("largest difference to fb.controller():", np.abs(traj.u[0] - controls).max())

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    t = ocp.dt * np.arange(4 * ocp.N + 1)
    axes[0].plot(t, states[:, 2], label="velocity x")
    axes[0].plot(t, states[:, 3], label="velocity y")
    axes[0].set_ylabel("CoM velocity [m/s]")
    axes[0].legend()
    axes[1].step(t[:-1], controls[:, 0], where="post", label="CoP x")
    axes[1].step(t[:-1], controls[:, 1], where="post", label="CoP y")
    axes[1].axhline(ocp.u_ub[0], ls="--", c="k", lw=0.8)
    axes[1].axhline(ocp.u_lb[0], ls="--", c="k", lw=0.8)
    axes[1].set_ylabel("CoP [m]")
    axes[1].set_xlabel("time [s]")
    axes[1].legend()
    fig.suptitle("The ONNX policy in the deployment loop, four steps")
