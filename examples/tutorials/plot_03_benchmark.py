"""
Run and read a benchmark
========================

``ocp-toolbox bench`` runs problems x solvers x scenarios x seeds from a TOML configuration
through the same simulator and evaluator, and writes a report, the metrics (JSON and CSV) and
figures. The main job runs the registered default (``ocp-toolbox bench --print-config`` shows
it; it takes a few minutes); this page runs a small configuration of the same form.
"""

# %%
# A configuration
# ---------------
# Three backends on the LIPM with the CoP box of the paper's walking figures, two scenarios
# (noiseless and noisy) and a sweep over the simulated noise scale; three rollouts of three
# steps per cell. Every key is checked: a misspelt one is a ``ConfigError`` naming it and its
# line.
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

CONFIG = """
[run]
seeds = [0]
rollouts = 3             # start states per cell
n_phases = 3             # footsteps per rollout
latency_phases = 1       # footsteps of the single-rollout run that times the controller call
speed_baseline = "osqp-mpc"

[problems.lipm]
factory = "lipm"
options = { cop_limit = 0.15 }

[solvers]
names = ["lqr", "osqp-mpc", "fbsde"]

[solvers.options.osqp-mpc]
horizon = 60

[solvers.options.fbsde]
pretrained = true

[[scenarios]]
name = "noiseless"
noise_scale = 0.0

[[scenarios]]
name = "noise 0.1"
noise_scale = 0.1

[[sweeps]]
name = "robustness"
parameter = "noise_scale"
values = [0.0, 0.1, 0.2]
"""
work = Path(tempfile.mkdtemp(prefix="bench-tutorial-"))
_ = (work / "tiny.toml").write_text(CONFIG)

# %%
# Running it
# ----------
# From a shell: ``ocp-toolbox bench --config tiny.toml --out tiny-out`` (``--jobs N`` runs
# cells in worker processes with the same metrics). Here the same command runs through the
# interpreter of this build; it exits 1 if a cell failed, after writing everything else.
cmd = [sys.executable, "-m", "ocp_toolbox", "bench", "--config", "tiny.toml", "--out", "tiny-out", "--quiet"]
done = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
print(done.stdout.strip() or done.stderr.strip())
out = work / "tiny-out"
print(sorted(p.name for p in out.iterdir()))

# %%
# The report
# ----------
# ``report.md`` has one table per problem and scenario and one per sweep. A rollout *succeeds*
# when it stays finite, bounded and within every constraint (the path constraints on the
# states, the control box on the *requested* controls); ``cost`` is over the successful
# rollouts, ``/ best`` compares solvers on the rollouts that succeed for all of them. ``lqr``
# ignores the box, so its requests that leave it count against its success rate.
print((out / "report.md").read_text())

# %%
# The metrics
# -----------
# ``metrics.json`` holds every cell's row whole (the same metrics as :func:`ocp_toolbox.evaluate`
# returns, plus the cell's key and timings); ``metrics.csv`` the scalar columns, for a table.
metrics = json.loads((out / "metrics.json").read_text())
print(metrics["meta"].keys())
print(sorted(metrics["cells"][0].keys())[:20], "...")
table = pd.read_csv(out / "metrics.csv")
columns = [c for c in ("scenario", "solver", "success_rate", "cost_mean", "call_time_median") if c in table.columns]
print(table[columns].to_string(index=False))

# %%
# The figures
# -----------
# The robustness sweep and the time per control call, as the benchmark wrote them:
for name in ("robustness.png", "call_times.png"):
    image = plt.imread(out / name)
    fig, ax = plt.subplots(figsize=(8, 8 * image.shape[0] / image.shape[1]))
    ax.imshow(image)
    ax.set_axis_off()
    ax.set_title(name)
