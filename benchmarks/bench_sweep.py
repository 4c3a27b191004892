"""Sweep benchmark: wall time of a compute-bound sweep serially and on a local Dask cluster, and their ratio.

Run:  python benchmarks/bench_sweep.py [--workers 2] [--repeats 1] [--seeds 4] [--rollouts 8] [--phases 8]

The sweep: ``osqp-mpc`` (horizon 60) on the LIPM, CoP box x noise scale x seed
(3 x 4 x ``--seeds`` cells, 48 by default), 8 rollouts x 8 phases per cell (about 2 s of
QP solves each on this machine: with 4 x 4 a cell is about 0.5 s, and the cluster's start and
the workers' first imports, about 5 s together, held the ratio at 1.43). Each run is a
whole ``run_bench`` call, outputs written: serially, and with
``workers=N`` (a local cluster of N single-threaded processes, started and stopped inside the
timed call, its workers importing the toolbox on their first cell). Wall times are medians
over ``--repeats``; both ways must give the same metrics (timings aside), which is checked.
Needs the ``distributed`` extra.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from ocp_toolbox.lab.bench import load_config, run_bench

TIMING = {"wall_time", "call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean",
          "call_times"}  # fmt: skip


def config(seeds: int, rollouts: int = 8, phases: int = 8) -> str:
    """The sweep's TOML: 3 CoP boxes x 4 noise scales x ``seeds`` seeds of osqp-mpc on the LIPM."""
    return f"""
[run]
rollouts = {rollouts}
n_phases = {phases}
latency_phases = 1

[problems.lipm]
factory = "lipm"

[solvers]
names = ["osqp-mpc"]

[solvers.options.osqp-mpc]
horizon = 60

[[sweeps]]
name = "compute-bound"
[sweeps.grid]
"problem.cop_limit" = [0.075, 0.1, 0.15]
noise_scale = [0.0, 0.05, 0.1, 0.2]
seed = {list(range(seeds))}
"""


def timed(text: str, out: Path, workers: int | None) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    rows = run_bench(text, out=out, progress=False, workers=workers)
    return time.perf_counter() - t0, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster (default 2)")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each way; the median is reported")
    parser.add_argument("--seeds", type=int, default=4, help="seeds per point (cells: 12 x seeds; default 48)")
    parser.add_argument("--rollouts", type=int, default=8, help="rollouts per cell (default 8)")
    parser.add_argument("--phases", type=int, default=8, help="phases per rollout (default 8)")
    args = parser.parse_args()
    text = config(args.seeds, args.rollouts, args.phases)
    n = len(load_config(text).cells)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{n} cells (osqp-mpc, LIPM, {args.rollouts} rollouts x {args.phases} phases); {os.cpu_count()} CPUs, "
        f"load average {load:.2f}"
    )
    serial, parallel = [], []
    with tempfile.TemporaryDirectory() as tmp:
        reference = None
        for i in range(args.repeats):
            for workers, times in ((None, serial), (args.workers, parallel)):
                seconds, rows = timed(text, Path(tmp) / f"run{i}-{workers}", workers)
                times.append(seconds)
                stripped = [{k: v for k, v in r.items() if k not in TIMING} for r in rows]
                reference = reference or stripped
                if stripped != reference:
                    raise SystemExit("the cluster's metrics differ from the serial ones")
                print(f"  {'serial' if workers is None else f'--workers {workers}':<12} {seconds:8.1f} s")
    s, p = statistics.median(serial), statistics.median(parallel)
    print(
        f"serial {s:.1f} s, --workers {args.workers} {p:.1f} s (cluster start included): ratio {s / p:.2f} "
        f"(median of {args.repeats}; target >= 1.7 with 2 workers on 2 otherwise idle cores)"
    )


if __name__ == "__main__":
    main()
