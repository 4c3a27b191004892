"""Harness benchmark: wall time of 1024 rollouts x 20 phases with the lqr controller, and the simulator's own overhead.

Run:  python benchmarks/bench_harness.py [--repeats 5] [--rollouts 1024] [--phases 20]

The overhead per control call is the simulate() wall time minus the time spent inside the
controller, divided by the number of (batched) controller calls, measured with the zero-CoP
controller (which does almost nothing) and with lqr. Medians over repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

import ocp_toolbox as ot
from problems import lipm


def timed(ocp: ot.OCP, ctrl: ot.Controller, x0, phases: int) -> tuple[float, float, int]:
    t0 = time.perf_counter()
    traj = ot.simulate(ocp, ctrl, x0, n_phases=phases, noise_scale=0.1, seed=0)
    wall = time.perf_counter() - t0
    return wall, float(traj.call_time.sum()), traj.n_samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rollouts", type=int, default=1024)
    parser.add_argument("--phases", type=int, default=20)
    args = parser.parse_args()
    ocp = lipm.walking_ocp()
    x0 = ocp.sample_initial_states(args.rollouts, 0)
    controllers = {"lqr": ot.make_solver("lqr", ocp).controller(), "zero CoP": ot.ConstantController(ocp)}
    print(
        f"{args.rollouts} rollouts x {args.phases} phases ({args.phases * ocp.N} samples), noise 0.1, "
        f"median of {args.repeats} runs"
    )
    print(
        f"{'controller':<10} {'wall [s]':>9} {'in controller [s]':>18} {'overhead/call [us]':>19} "
        f"{'overhead/rollout-sample [ns]':>29}"
    )
    for name, ctrl in controllers.items():
        runs = [timed(ocp, ctrl, x0, args.phases) for _ in range(args.repeats)]
        wall = statistics.median(r[0] for r in runs)
        inside = statistics.median(r[1] for r in runs)
        calls = runs[0][2]
        overhead = statistics.median((r[0] - r[1]) / calls for r in runs)
        print(
            f"{name:<10} {wall:>9.3f} {inside:>18.3f} {overhead * 1e6:>19.1f} {overhead / args.rollouts * 1e9:>29.1f}"
        )
    t0 = time.perf_counter()
    traj = ot.simulate(ocp, controllers["lqr"], x0, n_phases=args.phases, noise_scale=0.1, seed=0)
    ot.evaluate(ocp, traj)
    print(f"simulate + evaluate (lqr): {time.perf_counter() - t0:.3f} s")


if __name__ == "__main__":
    main()
