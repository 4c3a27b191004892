"""Median time of one controller call of ``osqp-mpc`` on the LIPM at horizon 60, on replayed states.

The states of one noiseless closed loop (140 samples) are replayed 15 times through a fresh
controller, with the garbage collector off, so the figure is the call itself: the controller's
bookkeeping plus its QP solve. Made for comparing two checkouts of the project on the same
machine, alternating runs::

    python benchmarks/bench_controller_call.py daqp osqp
    PYTHONPATH=/path/to/other/checkout python /path/to/other/checkout/benchmarks/bench_controller_call.py daqp

Prints, per QP solver, the median and p90 per call in microseconds.
"""

from __future__ import annotations

import gc
import sys
import time

import numpy as np

import ocp_toolbox as ot
from problems import lipm


def main(qp_solvers: list[str]) -> None:
    """Time the controller of each QP solver in ``qp_solvers`` and print one line for all."""
    ocp = lipm.walking_ocp()
    out = []
    for qp in qp_solvers:
        solver = ot.make_solver("osqp-mpc", ocp, horizon=60, qp_solver=qp)
        solver.prepare()
        ctrl = solver.controller()
        xs = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=4).x[0]
        times = []
        gc.disable()
        try:
            for _ in range(15):
                ctrl.reset()
                for k in range(140):
                    x = xs[k]
                    t0 = time.perf_counter()
                    ctrl(x, k)
                    times.append(time.perf_counter() - t0)
        finally:
            gc.enable()
        out.append(f"{qp}: median {np.median(times) * 1e6:.2f} us  p90 {np.percentile(times, 90) * 1e6:.2f} us")
    print(" | ".join(out))


if __name__ == "__main__":
    main(sys.argv[1:] or ["daqp", "osqp"])
