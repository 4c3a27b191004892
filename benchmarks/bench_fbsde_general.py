"""``fbsde`` on problems nobody tuned it for: the cart-pole, the pendulum swing-up, the wall and a zero-start LIPM.

Usage::

    python benchmarks/bench_fbsde_general.py               # all four problems and the failure check
    python benchmarks/bench_fbsde_general.py --only cartpole pendulum
    python benchmarks/bench_fbsde_general.py --json out.json

Each problem is trained from scratch with the default options (seed 0; the LIPM with
``skip_init="zero"``), then run in closed loop on noisy draws beside a reference controller
on the same draws:

1. cart-pole stabilisation (``problems.cartpole.stabilization_ocp(initial_angle=0,
   angle_spread=0.4, noise_scale=1)``): 32 rollouts of one phase (2 s); upright at the end
   means ``|theta| <= 0.05`` rad; cost against receding-horizon ``ipopt-ms`` (horizon one phase);
2. pendulum swing-up (``problems.pendulum.swing_up_ocp(duration=4, noise_scale=1)``): 32
   rollouts of one phase (4 s; the optimum from the nominal start is up, within 0.1 rad, from
   2.65 s on: with the default 3 s it arrives only at the end); "up and staying up" means
   ``|theta| <= 0.1`` rad over the last 1 s; cost against receding-horizon ``ipopt-ms``;
3. point mass with the wall binding (``problems.point_mass.wall_ocp(noise_scale=1)``): 32
   rollouts of one phase (3 s); worst violation of ``px <= 1``; cost against ``osqp-mpc``; trained
   with ``constraint_margin=0.05`` (the one option beyond the defaults: measured, 0.03 left a
   worst violation of 0.011 at 1.06x the MPC's cost, 0.05 none at 1.08x);
4. LIPM from a zero skip (``skip_init="zero"``): 20 rollouts x 40 phases from the nominal
   start, against ``osqp-mpc`` at horizon 60 (the draws of ``bench_fbsde.py``);
5. ``V(x0)`` against the realised mean cost: the training report's held-out figure (4096
   noisy rollouts), and on the one-phase problems also over the 32 closed-loop rollouts;
6. honest failure: 5 training iterations on the cart-pole with a zero start must end with
   a ``TrainingWarning`` and a report saying how far the policy is.

Noise: the problems' diffusion is 1 on the actuated velocity channels; training
(``train_noise=0.1``, the default) and the closed loops (``noise_scale=0.1``) both scale it
by 0.1. The cost ratio is the mean realised cost over all rollouts of each controller on
the same draws. Timings are wall clock on this machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
import warnings
from typing import Any

import numpy as np

import ocp_toolbox as ot
from problems import cartpole, lipm, pendulum, point_mass
from solvers.fbsde import FBSDESolver

NOISE = 0.1
ROLLOUTS = 32


def _wrapped(theta: np.ndarray) -> np.ndarray:
    return (theta + np.pi) % (2 * np.pi) - np.pi


def _problems() -> dict[str, dict[str, Any]]:
    return {
        "cartpole": {
            "ocp": lambda: cartpole.stabilization_ocp(initial_angle=0.0, angle_spread=0.4, noise_scale=1.0),
            "reference": "ipopt-ms",
            "options": {},
        },
        "pendulum": {
            "ocp": lambda: pendulum.swing_up_ocp(duration=4.0, noise_scale=1.0),
            "reference": "ipopt-ms",
            "options": {},
        },
        "wall": {
            "ocp": lambda: point_mass.wall_ocp(noise_scale=1.0),
            "reference": "osqp-mpc",
            # The margin the issue allows: the penalty keeps px <= 1 - 0.05, so noise does not carry it over.
            "options": {"constraint_margin": 0.05},
        },
        "lipm-zero": {"ocp": lipm.walking_ocp, "reference": "osqp-mpc", "options": {"skip_init": "zero"}},
    }


def _closed_loop(name: str, ocp: ot.OCP, ctrl: ot.Controller) -> ot.Trajectory:
    if name == "lipm-zero":  # the draws of bench_fbsde.py: 20 x 40 phases from the nominal start
        x0 = np.tile(ocp.initial_state, (20, 1))
        return ot.simulate(ocp, ctrl, x0, n_phases=40, noise_scale=NOISE, seed=0)
    x0 = ocp.sample_initial_states(ROLLOUTS, 0)
    return ot.simulate(ocp, ctrl, x0, n_phases=1, noise_scale=NOISE, seed=0)


def _reference_controller(name: str, ocp: ot.OCP, solver: str) -> ot.Controller:
    horizon = 60 if name == "lipm-zero" else ocp.N
    return ot.make_solver(solver, ocp, horizon=horizon).controller()


def _task_figures(name: str, ocp: ot.OCP, traj: ot.Trajectory) -> dict[str, float]:
    x = traj.x  # (B, T + 1, nx)
    if name == "cartpole":
        theta = np.abs(_wrapped(x[:, -1, 1]))
        at_box = np.abs(traj.u_requested[:, 0, 0]) >= 0.999 * ocp.u_ub[0]
        return {
            "upright_at_end": float((theta <= 0.05).mean()),
            "worst_final_angle": float(theta.max()),
            "first_control_at_box": float(at_box.mean()),
        }
    if name == "pendulum":
        last = int(round(1.0 / ocp.dt))
        theta = np.abs(_wrapped(x[:, -last:, 0])).max(1)
        return {"up_and_staying_up": float((theta <= 0.1).mean()), "worst_final_angle": float(theta.max())}
    if name == "wall":
        return {"worst_wall_violation": float(np.maximum(x[:, :, 0] - 1.0, 0.0).max())}
    return {}


def run_problem(name: str, spec: dict[str, Any], seed: int) -> dict[str, Any]:
    """Train, report, closed loop against the reference; one row of figures."""
    ocp = spec["ocp"]()
    fb = FBSDESolver(ocp, **spec["options"])
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ot.TrainingWarning)
        fb.train(seed=seed, progress="auto")
    train_s = time.perf_counter() - t0
    rep = fb.training_report
    traj = _closed_loop(name, ocp, fb.controller())
    ev = ot.evaluate(ocp, traj)
    t1 = time.perf_counter()
    ref_traj = _closed_loop(name, ocp, _reference_controller(name, ocp, spec["reference"]))
    ref_s = time.perf_counter() - t1
    ev_ref = ot.evaluate(ocp, ref_traj)
    cost, ref_cost = ot.rollout_costs(ocp, traj)[0], ot.rollout_costs(ocp, ref_traj)[0]
    both = np.isfinite(cost) & np.isfinite(ref_cost)  # failed rollouts are NaN
    row: dict[str, Any] = {
        "problem": ocp.describe(),
        "iterations": fb.training_info["iterations"],
        "train_s": train_s,
        "skip_start": fb.training_info["skip_start"],
        "warnings": [str(w.message) for w in caught if issubclass(w.category, ot.TrainingWarning)],
        "fbsde_cost_mean": float(np.mean(cost[both])),
        "reference": spec["reference"],
        "reference_cost_mean": float(np.mean(ref_cost[both])),
        "cost_ratio": float(np.mean(cost[both]) / np.mean(ref_cost[both])),
        "rollouts_priced": f"{int(both.sum())} of {both.size}",
        "fbsde_success_rate": ev["success_rate"],
        "reference_success_rate": ev_ref["success_rate"],
        "reference_time_s": ref_s,
        "report": rep,
        **{f"fbsde_{k}": v for k, v in _task_figures(name, ocp, traj).items()},
        **{f"reference_{k}": v for k, v in _task_figures(name, ocp, ref_traj).items()},
    }
    if name != "lipm-zero":  # one phase: V(x0) estimates exactly these rollouts' expected cost
        v = np.asarray(fb.value(traj.x[:, 0]), dtype=float)
        row["closed_loop_value_error"] = float((v[both].mean() - np.mean(cost[both])) / np.mean(cost[both]))
    return row


def honest_failure(seed: int) -> dict[str, Any]:
    """Five iterations from a zero start on the cart-pole: the report must warn and say how far."""
    ocp = _problems()["cartpole"]["ocp"]()
    fb = FBSDESolver(ocp, skip_init="zero")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ot.TrainingWarning)
        fb.train(seed=seed, iterations=5, progress=False)
    rep = fb.training_report
    msgs = [str(w.message) for w in caught if issubclass(w.category, ot.TrainingWarning)]
    status = fb.policy.status
    return {
        "warned": bool(msgs),
        "message": msgs[0] if msgs else "",
        "cost_ratio": rep["cost_ratio"],
        "status": str(status),
    }


def _print_row(name: str, r: dict[str, Any]) -> None:
    rep = r["report"]
    print(
        f"\n[{name}] {r['problem']}\n  trained {r['iterations']} it in {r['train_s']:.1f} s "
        f"(start: {r['skip_start']}); warnings: {len(r['warnings'])}"
    )
    print(
        f"  closed loop: fbsde cost {r['fbsde_cost_mean']:.5g}, {r['reference']} {r['reference_cost_mean']:.5g}, "
        f"ratio {r['cost_ratio']:.4f} ({r['rollouts_priced']} rollouts); success fbsde {r['fbsde_success_rate']:.3f}, "
        f"{r['reference']} {r['reference_success_rate']:.3f} ({r['reference_time_s']:.1f} s)"
    )
    task = {
        k: v
        for k, v in r.items()
        if k.startswith(("fbsde_", "reference_")) and k.split("_", 1)[1].startswith(("up", "worst", "first"))
    }
    if task:
        print("  " + ", ".join(f"{k} {v:.4g}" for k, v in task.items()))
    print(
        f"  report: held-out cost {rep['policy_cost_mean']:.5g}, V(x0) mean {rep['value_mean']:.5g} "
        f"(error {100 * rep['value_error']:+.2f}%), noiseless/reference {rep['cost_ratio']:.4f} "
        f"({rep['reference_solver']}, {rep['reference_starts']} starts), worst violation "
        f"{rep['worst_violation']:.4g}"
        + (
            f"; closed-loop V(x0) error {100 * r['closed_loop_value_error']:+.2f}%"
            if "closed_loop_value_error" in r
            else ""
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", choices=[*_problems(), "failure"], default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    names = args.only or [*_problems(), "failure"]
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; noise {NOISE}")
    out: dict[str, Any] = {}
    for name in names:
        if name == "failure":
            f = out["failure"] = honest_failure(args.seed)
            print(
                f"\n[failure] 5 iterations, zero start, cart-pole: warned {f['warned']}; noiseless cost "
                f"{f['cost_ratio']:.3g}x the reference; controls report {f['status']}\n  {f['message']}"
            )
            continue
        out[name] = run_problem(name, _problems()[name], args.seed)
        _print_row(name, out[name])
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o))


if __name__ == "__main__":
    main()
