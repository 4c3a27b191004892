"""Every backend on a problem none was built for: a kinematic car passing a round obstacle (time-invariant).

The car (bicycle model, states ``[px, py, heading, speed]``, controls acceleration and steering)
drives to (4, 0) past a disc of radius 0.6 at (2, 0.1); the clearance binds at the optimum.
Prints which backends take the problem (and why the others refuse it), each one's open-loop
answer and a 4-rollout noisy closed loop, then ``osqp-mpc``'s SQP under each Hessian model,
cold-start guess and iteration limit::

    python benchmarks/check_car_obstacle.py
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import ocp_toolbox as ot

CENTRE, RADIUS = (2.0, 0.1), 0.6


def car_ocp() -> ot.OCP:
    """The car: goal (4, 0), speed 1.5 m/s preferred, acceleration +-2 and steering +-0.5 rad, 3 s horizon."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    wheelbase = 0.5
    dynamics = ca.vertcat(x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), x[3] / wheelbase * ca.tan(u[1]), u[0])
    goal = ca.DM([4.0, 0.0])
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=0.1,
        phase_duration=None,
        horizon=3.0,
        running_cost=ca.sumsqr(x[:2] - goal) + 0.1 * (x[3] - 1.5) ** 2 + 0.1 * ca.sumsqr(u),
        terminal_cost=10 * ca.sumsqr(x[:2] - goal),
        control_bounds=([-2.0, -0.5], [2.0, 0.5]),
        path_constraints=(x[0] - CENTRE[0]) ** 2 + (x[1] - CENTRE[1]) ** 2,
        path_bounds=([RADIUS**2], [np.inf]),
        diffusion=np.diag([0, 0, 0.02, 0.05]),
        discretization="rk4",
        initial_state=[0, 0, 0, 1.0],
        initial_spread=[0.05, 0.05, 0.05, 0.1],
        name="car-obstacle",
    )


def main() -> None:
    ocp = car_ocp()
    print("takes:", ot.available_solvers(ocp))
    for name, why in ot.refused_solvers(ocp).items():
        print(f"refuses {name}: {why[:160]}")
    for name in ot.available_solvers(ocp):
        options = {"qp_solver": "daqp"} if name == "osqp-mpc" else {}
        solver = ot.make_solver(name, ocp, **options)
        sol = solver.solve(ocp.initial_state)
        clearance = np.hypot(sol.x[1:, 0] - CENTRE[0], sol.x[1:, 1] - CENTRE[1]).min()
        print(
            f"{name}: {sol.status}, cost {sol.cost:.8f}, min clearance {clearance:.6f} (bound {RADIUS}), "
            f"violation {sol.stats['violation']:.2e}"
        )
        starts = ocp.sample_initial_states(4, 0)
        traj = ot.simulate(ocp, solver.controller(), starts, n_phases=1, noise_scale=1.0, seed=0)
        m = ot.evaluate(ocp, traj)
        print(
            f"   closed loop: success {m['success_rate']:.2f}, cost {m['cost_mean']}, "
            f"max state violation {m['max_state_violation']:.2e}, statuses {m['statuses']}"
        )
    print("osqp-mpc SQP: hessian, guess, sqp_max_iter -> status, iterations, KKT residual, cost")
    for hessian in ("gauss-newton", "exact"):
        for guess in ("terminal", "hold", "rollout"):
            for limit in (100, 300):
                # SQP's own convergence from each guess: no restart from ipopt-ms's plan (restart_from=None).
                opts = {"qp_solver": "daqp", "hessian": hessian, "initial_guess": guess, "sqp_max_iter": limit}
                opts["restart_from"] = None
                sol = ot.make_solver("osqp-mpc", ocp, **opts).solve(ocp.initial_state)
                print(
                    f"  {hessian}, {guess}, {limit}: {sol.status}, {sol.stats['sqp_iterations']}, "
                    f"{sol.stats['kkt_residual']:.1e}, {sol.cost:.6f}"
                )


if __name__ == "__main__":
    main()
