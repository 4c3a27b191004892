"""Sweep OSQP's settings on the condensed LIPM QP: iterations, time per call and distance to DAQP's optimum.

Drives ``osqp-mpc``'s set-up QPs (LIPM, CoP box +-0.075, horizon 60) through a closed loop of
``--steps`` samples, noiseless and with noise, for each combination of ``rho``,
``check_termination`` and ``eps`` (adaptive rho on, polishing on: the defaults of
:data:`solvers.osqp_mpc.backends.OSQP_DEFAULTS` apart from the swept ones), from the nominal
start only: the closed-loop costs over spread starts are the bench's to judge (``ocp-toolbox
bench``; its ``osqp-mpc`` cells against ``osqp-mpc (daqp)``). OSQP warm starts
each phase offset's instance from its own last solution, as the controller does. Printed per
setting: the median CPU time of a call (thread time: a figure less disturbed by other work on
the machine than wall time, for comparing settings within one run, not a latency to quote),
the median, p90 and largest iteration count and the largest distance of the planned controls from DAQP's optimum.

Usage::

    python benchmarks/bench_osqp_settings.py [--steps 140] [--noise 0 0.1]
"""

from __future__ import annotations

import argparse
import itertools
import time
import warnings

import numpy as np

import ocp_toolbox as ot
from problems import lipm
from solvers.osqp_mpc.backends import OSQP_DEFAULTS


def closed_loop(ocp: ot.OCP, settings: dict, noise: float, steps: int, reference: ot.Solver) -> tuple[float, ...]:
    """One warm-up loop and one measured loop; returns (cpu us median, it median, it p90, it max, max error)."""
    solver = ot.make_solver("osqp-mpc", ocp, horizon=60, solver_options=settings)
    solver.prepare()
    rng = np.random.default_rng(0)
    times, iters, errors = [], [], []
    for measured in (False, True):
        x = ocp.initial_state.copy()
        for k in range(steps):
            i = k % ocp.N
            off = solver.qp_offset(i)
            t0 = time.thread_time_ns()
            U, status, stats, _ = solver.qp_workspace.solve_elastic(off, x)
            t = time.thread_time_ns() - t0
            if U is None:
                raise RuntimeError(f"OSQP failed at sample {k} with {settings}: {status}")
            if measured:
                times.append(t / 1e3)
                iters.append(stats["iterations"])
                errors.append(np.abs(U - reference.control_plan(x, k)[0].reshape(-1)).max())
            u = U[: ocp.nu]
            x = np.asarray(ocp.step(x, u, ocp.parameter(i))).reshape(-1)
            x[2:] += noise * np.sqrt(ocp.dt) * rng.standard_normal(2)
            if i == ocp.N - 1:
                x = np.asarray(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
    it = np.array(iters)
    return float(np.median(times)), float(np.median(it)), float(np.percentile(it, 90)), int(it.max()), max(errors)


def main(argv: list[str] | None = None) -> None:
    """Run the sweep and print one line per setting."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=140)
    parser.add_argument("--noise", type=float, nargs="*", default=[0.0, 0.1])
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    ocp = lipm.walking_ocp()
    reference = ot.make_solver("osqp-mpc", ocp, horizon=60, qp_solver="daqp")
    reference.prepare()
    print(f"defaults here: {OSQP_DEFAULTS}, with OSQP's own rho 0.1 and check_termination 25")
    print("| noise | rho | check_termination | eps | cpu us | it median | it p90 | it max | max |du - daqp| |")
    print("|---|---|---|---|---|---|---|---|---|")
    for noise, rho, every, eps in itertools.product(args.noise, (1e-3, 0.1), (5, 25), (1e-7, 1e-6, 1e-5)):
        settings = {"rho": rho, "check_termination": every, "eps_abs": eps, "eps_rel": eps}
        cpu, med, p90, top, err = closed_loop(ocp, settings, noise, args.steps, reference)
        print(f"| {noise:g} | {rho:g} | {every} | {eps:g} | {cpu:.1f} | {med:.0f} | {p90:.0f} | {top} | {err:.1e} |")


if __name__ == "__main__":
    main()
