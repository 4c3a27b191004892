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

import casadi as ca
import numpy as np

import ocp_toolbox as ot
from ocp_toolbox import plotting


def quadrotor_ocp() -> ot.OCP:
    """Planar quadrotor: state [x, z, pitch, vx, vz, pitch rate], controls the two thrusts (0..5 N)."""
    x, u, target = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("target", 2)
    theta = x[2]
    mass, inertia, arm, g = 0.5, 0.01, 0.15, 9.81
    thrust = u[0] + u[1]
    dynamics = ca.vertcat(
        x[3],
        x[4],
        x[5],
        -thrust * ca.sin(theta) / mass,
        thrust * ca.cos(theta) / mass - g,
        arm * (u[1] - u[0]) / inertia,
    )
    error = ca.vertcat(x[0] - target[0], x[1] - target[1], x[2:])
    hover = u - mass * g / 2
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=0.05,
        phase_duration=None,
        horizon=2.0,
        running_cost=ca.sumsqr(error) + 0.1 * ca.sumsqr(hover),
        terminal_cost=20 * ca.sumsqr(error),
        parameters=target,
        parameter_values=[0.0, 1.0],
        control_bounds=([0.0, 0.0], [5.0, 5.0]),
        path_constraints=x[1],
        path_bounds=([0.0], [np.inf]),
        diffusion=np.diag([0, 0, 0, 0.05, 0.05, 0.05]),
        discretization="rk4",
        initial_state=[1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        initial_spread=[0.2, 0.2, 0.1, 0.0, 0.0, 0.0],
        state_names=("x", "z", "pitch", "vx", "vz", "pitch rate"),
        state_units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
        control_names=("left thrust", "right thrust"),
        control_units=("N", "N"),
        name="planar-quadrotor",
    )


def main(out: Path) -> None:
    ocp = quadrotor_ocp()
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
