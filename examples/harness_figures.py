"""Write the four figure types of the shared harness to PNG, with the controllers that need no solver set-up.

Run:  python examples/harness_figures.py [--out DIR]      (default DIR: harness-figures/)

The LQR controller (blind to the CoP box, clipped by the simulator) and the zero-CoP open-loop nominal
walk the paper's LIPM; the figures are the paper's types: start/end map (Fig. 2), walking in the local
and world frames (Fig. 4), a velocity against its constraint (Fig. 5) and compute times (Fig. 6).
The same functions draw any problem, open loop too: the last figure is an MPC plan of the point mass
against its wall (``ot.make_problem("point-mass-wall")``), labelled from that OCP's names and units.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems import lipm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("harness-figures"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    ocp = lipm.walking_ocp(cop_limit=0.15, v_min=1.0)
    velocity_x = 2  # the LIPM's state the paper's Figs. 2 and 5 show
    lqr = ot.make_solver("lqr", ocp).controller()
    starts = ocp.sample_initial_states(64, seed := 0)
    noiseless = ot.simulate(ocp, lqr, starts, n_phases=1, seed=seed)
    noisy = ot.simulate(ocp, lqr, starts, n_phases=1, noise_scale=0.1, seed=seed)
    walk = ot.simulate(ocp, lqr, ocp.initial_state, n_phases=20, noise_scale=0.1, seed=seed)
    nominal = ot.simulate(ocp, ot.ConstantController(ocp), ocp.initial_state, n_phases=20)
    long = ot.simulate(ocp, lqr, ocp.sample_initial_states(8, 1), n_phases=8, noise_scale=0.1, seed=seed)

    wall = ot.make_problem("point-mass-wall")
    plan = ot.make_solver("osqp-mpc", wall).solve(wall.initial_state)  # runs into the wall, slides along it

    figures = {
        "phase_map.png": plotting.phase_map(ocp, {"noiseless": noiseless, "noise 0.1": noisy}, states=velocity_x),
        "walking_local.png": plotting.phase_timeline(ocp, walk, states=(0, 2), controls=(0,), title="LQR, noise 0.1"),
        # The CoP (controls 0, 1) is a point in the CoM's plane: drawn, with its box as the foot.
        "walking_world.png": plotting.world_path(ocp, walk, controls=(0, 1), title="LQR, 20 steps, noise 0.1"),
        "velocity_constraint.png": plotting.constraint_band(
            ocp, {"LQR (blind to the constraint)": long}, states=velocity_x
        ),
        "call_times.png": plotting.call_time_distribution(
            {"lqr (batch 1)": walk.call_time, "zero CoP": nominal.call_time}, budget=ocp.dt
        ),
        "point_mass_plan.png": plotting.phase_timeline(wall, plan),
    }
    for name, fig in figures.items():
        fig.savefig(args.out / name, dpi=110)
        print(f"wrote {args.out / name}")


if __name__ == "__main__":
    main()
