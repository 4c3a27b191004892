"""Soak benchmark: many long noisy rollouts with every backend's controller, watching exceptions and memory.

Run:  python benchmarks/bench_soak.py [--rollouts 1000] [--phases 40] [--noise 0.1] [--chunk 100]
                                       [--solvers NAME ...] [--max-seconds 600]

For each backend (the bench suite's default options: horizon 60 for the MPCs, the shipped
checkpoint for fbsde) it simulates ``rollouts`` x ``phases`` footsteps of the LIPM at the
given noise scale, in chunks of ``chunk`` rollouts with one controller kept across chunks,
and prints: controller exceptions (must be 0), failed rollouts (diverged or faulty), fallback
share, and the process's resident memory at the start, after the first chunk (warm-up done) and
at the end: growth beyond the first chunk would be a leak. ``--max-seconds`` caps the time
per backend (slow backends then report how many rollouts they finished).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import ocp_toolbox as ot
from ocp_toolbox.lab.bench import load_config
from problems import lipm


def rss_mb() -> float:
    """Current resident set size of this process in MiB (Linux)."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=1000)
    parser.add_argument("--phases", type=int, default=40)
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--chunk", type=int, default=100)
    parser.add_argument("--solvers", nargs="*", default=None)
    parser.add_argument("--max-seconds", type=float, default=600.0)
    args = parser.parse_args()
    options = {c.solver: c.solver_options for c in load_config(None).cells}
    names = args.solvers or ot.available_solvers()
    ocp = lipm.walking_ocp()
    starts = ocp.sample_initial_states(args.rollouts, 0)
    print(f"soak: {args.rollouts} rollouts x {args.phases} phases, noise {args.noise:g}, LIPM box +-0.075")
    print(f"{'solver':<10} {'rollouts':>8} {'exceptions':>10} {'failed':>7} {'fallback':>9} {'RSS start':>10} "
          f"{'RSS chunk 1':>11} {'RSS end':>8} {'seconds':>8}")  # fmt: skip
    for name in names:
        solver = ot.make_solver(name, ocp, **options.get(name, {}))
        ctrl = solver.controller()
        mem0, t0 = rss_mb(), time.perf_counter()
        done = exceptions = failed = 0
        fallback = []
        for lo in range(0, args.rollouts, args.chunk):
            chunk = starts[lo : lo + args.chunk]
            traj = ot.simulate(ocp, ctrl, chunk, args.phases, args.noise, seed=lo, progress=False)
            exceptions += sum(1 for f in traj.failure if f and f.startswith("controller raised"))
            failed += int((~traj.success).sum())
            fallback.append(ot.evaluate(ocp, traj)["fallback_rate"])
            done += chunk.shape[0]
            del traj
            if lo == 0:
                mem1 = rss_mb()  # after the first chunk: warm-up allocations done
            if time.perf_counter() - t0 > args.max_seconds:
                break
        seconds = time.perf_counter() - t0
        print(f"{name:<10} {done:>8} {exceptions:>10} {failed:>7} {np.mean(fallback):>9.2%} {mem0:>9.0f}M "
              f"{mem1:>10.0f}M {rss_mb():>7.0f}M {seconds:>8.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
