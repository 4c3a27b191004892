"""A problem the toolbox was not built for: a planar quadrotor flying to a hover target.

Time-invariant (``phase_duration=None``), nonlinear, a floor constraint (``z >= 0``), a
parameterised target. Prints what each backend does with it (solve, or refuse with the
reason), a noisy closed loop through ``ot.simulate``/``ot.evaluate``, the target changed at
run time with ``set_parameter_values``, and writes the plan as a figure.

    python examples/planar_quadrotor.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems.quadrotor import hover_ocp


def main(out: Path) -> None:
    ocp = hover_ocp()
    out.mkdir(parents=True, exist_ok=True)
    print("fingerprint", ocp.fingerprint())
    starts = ocp.sample_initial_states(3, 0)
    for name in ot.available_solvers():
        try:
            solver = ot.make_solver(name, ocp, horizon=20)
        except ot.UnsupportedProblemError as exc:
            print(f"{name}: refuses: {exc}")
            continue
        sol = solver.solve(ocp.initial_state)
        traj = ot.simulate(ocp, solver.controller(), starts, n_phases=2, noise_scale=1.0, seed=0)
        m = ot.evaluate(ocp, traj)
        end = traj.x[:, -1, :2].mean(axis=0)
        print(
            f"{name}: plan {sol.status}, cost {sol.cost:.4f}; closed loop success {m['success_rate']:.0%}, "
            f"mean cost {m['cost_mean']:.4f}, mean end position ({end[0]:.3f}, {end[1]:.3f})"
        )
        if name == "ipopt-ms":
            plotting.phase_timeline(ocp, sol).savefig(out / "quadrotor_plan.png", dpi=100)
            solver.set_parameter_values([0.5, 1.5])
            moved = ot.simulate(ocp, solver.controller(), ocp.initial_state, n_phases=2)
            print(f"  after set_parameter_values([0.5, 1.5]): end position {np.round(moved.x[0, -1, :2], 3)}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "quadrotor-out"))
