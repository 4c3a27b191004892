"""``fbsde`` on problems nobody tuned it for: each trained from scratch with the default options, beside a reference.

Usage::

    python benchmarks/bench_fbsde_general.py               # every case, the failure check and the GPU figure
    python benchmarks/bench_fbsde_general.py --only cartpole-textbook-tilted pendulum-tilted
    python benchmarks/bench_fbsde_general.py --json out.json

Each problem is trained from scratch with the default options (seed 0; the LIPM with
``skip_init="zero"``, the wall with ``constraint_margin=0.05``), then run in closed loop on
noisy draws beside a reference controller on the same draws (``ot.simulate(..., seed=0)``,
priced by ``ot.rollout_costs``):

1. cart-pole stabilisation (``problems.cartpole.stabilization_ocp(initial_angle=0,
   angle_spread=0.4, noise_scale=1)``): 32 rollouts of one phase (2 s); upright at the end
   means ``|theta| <= 0.05`` rad; cost against receding-horizon ``ipopt-ms`` (horizon one phase);
2. pendulum swing-up (``problems.pendulum.swing_up_ocp(duration=4, noise_scale=1)``): 32
   rollouts of one phase (4 s; the optimum from the nominal start is up, within 0.1 rad, from
   2.65 s on: with the default 3 s it arrives only at the end); "up and staying up" means
   ``|theta| <= 0.1`` rad over the last 1 s; cost against receding-horizon ``ipopt-ms``;
3. point mass with the wall binding (``problems.point_mass.wall_ocp(noise_scale=1)``): 32
   rollouts of one phase (3 s); worst violation of ``px <= 1``; cost against ``osqp-mpc``
   (measured: a margin of 0.03 left a worst violation of 0.011 at 1.06x the MPC's cost, 0.05 none at 1.08x);
4. LIPM from a zero skip: 20 rollouts x 40 phases from the nominal start, against ``osqp-mpc``
   at horizon 60 (the draws of ``bench_fbsde.py``);
5. tilted starts, written here from their equations (16 rollouts of one phase each, against
   receding ``ipopt-ms``): the textbook (Barto-Sutton-Anderson) cart-pole at 0.4 +- 0.1 rad with
   a +-8 N box, the torque-limited pendulum at 0.6 +- 0.1 rad, and ``cartpole_dynamics`` with a
   heavy, long pole at 0.45 +- 0.1 rad;
6. time-invariant problems (the default ``time_invariant_policy="first_sample"``: the phased policy
   of the horizon, its first-sample law applied receding): the planar quadrotor (thrusts about
   hover) and a cart-pole stabilisation without phases, 16 rollouts of two horizons against
   receding ``ipopt-ms``; and the quadrotor with the stationary MLP (``quadrotor-ti-mlp``);
7. ``V(x0)`` against the realised mean cost: the training report's held-out figure (4096
   noisy rollouts), and on the one-phase problems also over the closed-loop rollouts;
8. honest failure: 5 training iterations on the cart-pole with a zero start must end with
   a ``TrainingWarning`` and a report saying how far the policy is;
9. GPU: the training rollouts per second on CPU and CUDA, where a GPU is present.

Every case prints its training budget from the report: the iterations and seconds training
took to first reach 1.10x and 1.02x of its held-out reference (``J/ref``), and the training
rollouts per second; a table of every case ends the output.

Noise: the first four problems' diffusion is 1 on the actuated velocity channels (the tilted
ones: their own, 0.2 or 0.5); training (``train_noise=0.1``, the default) and the closed loops
(``noise_scale=0.1``) both scale it by 0.1 (the quadrotor's closed loop: its own diffusion at
scale 1, as ``examples/planar_quadrotor.py`` runs it). The cost ratio is the mean realised cost
over all rollouts of each controller on the same draws. Timings are wall clock on this machine.
A case that fails is reported and the others still run; the command then exits non-zero.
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
from ocp_toolbox.lab.files import atomic_file, plain_json
from problems import cartpole, lipm, pendulum, point_mass
from solvers.fbsde import FBSDESolver

NOISE = 0.1
ROLLOUTS = 32
TILTED_ROLLOUTS = 16


def _wrapped(theta: np.ndarray) -> np.ndarray:
    return (theta + np.pi) % (2 * np.pi) - np.pi


def _problems() -> dict[str, dict[str, Any]]:
    """Every case: the problem, its reference, the options beyond the defaults, and its closed loop.

    Closed-loop keys: ``rollouts`` from starts drawn from the problem's distribution (seed 0),
    or ``nominal`` rollouts from its nominal start; ``n_phases`` phases (horizons of a
    time-invariant problem); ``noise`` the closed loop's noise scale; ``reference_horizon`` the
    reference's horizon (default one phase); ``task`` the task figures printed.
    """
    one_phase = {"rollouts": ROLLOUTS, "n_phases": 1, "noise": NOISE}
    tilted = {"rollouts": TILTED_ROLLOUTS, "n_phases": 1, "noise": NOISE, "reference": "ipopt-ms", "options": {}}
    stationary = {"rollouts": TILTED_ROLLOUTS, "n_phases": 2, "reference": "ipopt-ms", "options": {}}
    return {
        "cartpole": {
            "ocp": lambda: cartpole.stabilization_ocp(initial_angle=0.0, angle_spread=0.4, noise_scale=1.0),
            "reference": "ipopt-ms",
            "options": {},
            "task": "cartpole",
            **one_phase,
        },
        "pendulum": {
            "ocp": lambda: pendulum.swing_up_ocp(duration=4.0, noise_scale=1.0),
            "reference": "ipopt-ms",
            "options": {},
            "task": "pendulum",
            **one_phase,
        },
        "wall": {
            "ocp": lambda: point_mass.wall_ocp(noise_scale=1.0),
            "reference": "osqp-mpc",
            # The margin the issue allows: the penalty keeps px <= 1 - 0.05, so noise does not carry it over.
            "options": {"constraint_margin": 0.05},
            "task": "wall",
            **one_phase,
        },
        "lipm-zero": {
            "ocp": lipm.walking_ocp,
            "reference": "osqp-mpc",
            "options": {"skip_init": "zero"},
            # the draws of bench_fbsde.py: 20 x 40 phases from the nominal start, the MPC at horizon 60
            "nominal": 20,
            "n_phases": 40,
            "noise": NOISE,
            "reference_horizon": 60,
        },
        "cartpole-textbook-tilted": {"ocp": _textbook_cartpole_ocp, "task": "cartpole", **tilted},
        "pendulum-tilted": {"ocp": _tilted_pendulum_ocp, "task": "pendulum-tilted", **tilted},
        "cartpole-heavy-tilted": {"ocp": _heavy_cartpole_ocp, "task": "cartpole", **tilted},
        # Its own diffusion (0.05 on the velocities) at scale 1, as examples/planar_quadrotor.py runs it.
        "quadrotor-ti": {"ocp": _hover_shifted_ocp, "noise": 1.0, **stationary},
        "cartpole-ti": {"ocp": _cartpole_ti_ocp, "noise": NOISE, "task": "cartpole", **stationary},
        # The stationary MLP instead of the default first-sample law.
        "quadrotor-ti-mlp": {
            "ocp": _hover_shifted_ocp,
            "noise": 1.0,
            **{**stationary, "options": {"time_invariant_policy": "stationary"}},
        },
    }


def _closed_loop(spec: dict[str, Any], ocp: ot.OCP, ctrl: ot.Controller) -> ot.Trajectory:
    if "nominal" in spec:
        x0 = np.tile(ocp.initial_state, (spec["nominal"], 1))
    else:
        x0 = ocp.sample_initial_states(spec["rollouts"], 0)
    return ot.simulate(ocp, ctrl, x0, n_phases=spec["n_phases"], noise_scale=spec["noise"], seed=0)


def _task_figures(task: str | None, ocp: ot.OCP, traj: ot.Trajectory) -> dict[str, float]:
    x = traj.x  # (B, T + 1, nx)
    if task == "cartpole":
        theta = np.abs(_wrapped(x[:, -1, 1]))
        at_box = np.abs(traj.u_requested[:, 0, 0]) >= 0.999 * ocp.u_ub[0]
        return {
            "upright_at_end": float((theta <= 0.05).mean()),
            "worst_final_angle": float(theta.max()),
            "first_control_at_box": float(at_box.mean()),
        }
    if task in ("pendulum", "pendulum-tilted"):
        last = int(round(1.0 / ocp.dt))
        theta = np.abs(_wrapped(x[:, -last:, 0])).max(1)
        figures = {"up_and_staying_up": float((theta <= 0.1).mean()), "worst_final_angle": float(theta.max())}
        if task == "pendulum-tilted":
            figures["first_control_at_box"] = float((np.abs(traj.u_requested[:, 0, 0]) >= 0.999 * ocp.u_ub[0]).mean())
        return figures
    if task == "wall":
        return {"worst_wall_violation": float(np.maximum(x[:, :, 0] - 1.0, 0.0).max())}
    return {}


def run_problem(name: str, spec: dict[str, Any], seed: int) -> dict[str, Any]:
    """Train with the default options, report, run the closed loop against the reference; one row of figures."""
    ocp = spec["ocp"]()
    fb = FBSDESolver(ocp, **spec["options"])
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ot.TrainingWarning)
        fb.train(seed=seed, progress="auto")
    train_s = time.perf_counter() - t0
    rep = fb.training_report
    info = fb.training_info
    t1 = time.perf_counter()
    traj = _closed_loop(spec, ocp, fb.controller())
    fb_s = time.perf_counter() - t1
    ev = ot.evaluate(ocp, traj)
    t1 = time.perf_counter()
    horizon = spec.get("reference_horizon", ocp.N)
    ref_traj = _closed_loop(spec, ocp, ot.make_solver(spec["reference"], ocp, horizon=horizon).controller())
    ref_s = time.perf_counter() - t1
    ev_ref = ot.evaluate(ocp, ref_traj)
    cost, ref_cost = ot.rollout_costs(ocp, traj)[0], ot.rollout_costs(ocp, ref_traj)[0]
    both = np.isfinite(cost) & np.isfinite(ref_cost)  # failed rollouts are NaN
    reference = spec["reference"] + (" (receding)" if spec["reference"] == "ipopt-ms" else "")
    row: dict[str, Any] = {
        "problem": ocp.describe(),
        "iterations": info["iterations"],
        "train_s": train_s,
        "training_rollouts_per_s": info["iterations"] * fb.options.schedule.batch_size / train_s,
        "skip_start": info["skip_start"],
        "box_relaxation": info.get("box_relaxation", 1.0),
        "lr": info["lr"],
        "warnings": [str(w.message) for w in caught if issubclass(w.category, ot.TrainingWarning)],
        "status": str(fb.policy.status),
        "fbsde_cost_mean": float(np.mean(cost[both])) if both.any() else math.nan,
        "reference": reference,
        "reference_cost_mean": float(np.mean(ref_cost[both])) if both.any() else math.nan,
        "cost_ratio": float(np.mean(cost[both]) / np.mean(ref_cost[both])) if both.any() else math.nan,
        "rollouts_priced": f"{int(both.sum())} of {both.size}",
        "closed_loop": f"{both.size} x {spec['n_phases']} {'horizons' if ocp.time_invariant else 'phases'}, "
        f"noise {spec['noise']:g}",
        "fbsde_success_rate": ev["success_rate"],
        "reference_success_rate": ev_ref["success_rate"],
        "fbsde_closed_loop_s": fb_s,
        "reference_time_s": ref_s,
        "report": rep,
        **{f"fbsde_{k}": v for k, v in _task_figures(spec.get("task"), ocp, traj).items()},
        **{f"reference_{k}": v for k, v in _task_figures(spec.get("task"), ocp, ref_traj).items()},
    }
    if spec["n_phases"] == 1:  # one phase: V(x0) estimates exactly these rollouts' expected cost
        v = np.asarray(fb.value(traj.x[:, 0]), dtype=float)
        row["closed_loop_value_error"] = float((v[both].mean() - np.mean(cost[both])) / np.mean(cost[both]))
    return row


def gpu_throughput(seed: int) -> dict[str, Any]:
    """Training rollouts per second on CUDA (20 iterations of the textbook cart-pole), where a GPU is present."""
    import torch

    if not torch.cuda.is_available():
        return {"device": "none", "note": "no CUDA device here: GPU throughput not measured"}
    ocp = _textbook_cartpole_ocp()
    rates = {}
    for device in ("cpu", "cuda"):
        fb = FBSDESolver(ocp, value_fit_iterations=0, report_rollouts=64)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ot.TrainingWarning)
            fb.train(iterations=20, seed=seed, device=device, progress=False)
        rates[device] = 20 * fb.options.schedule.batch_size / (time.perf_counter() - t0)
    return {"device": torch.cuda.get_device_name(0), "rollouts_per_s": rates}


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
    budget = ", ".join(
        f"{t} in {rep[f'iterations_to_{t}']} it / {rep[f'seconds_to_{t}']:.0f} s"
        if rep.get(f"iterations_to_{t}") is not None
        else f"{t} not reached"
        for t in ("1.10", "1.02")
    )
    print(
        f"\n[{name}] {r['problem']}\n  trained {r['iterations']} it in {r['train_s']:.1f} s "
        f"({r['training_rollouts_per_s']:.0f} training rollouts/s; start: {r['skip_start']}; box widened "
        f"{r['box_relaxation']:g}x at the start; lr {r['lr']:g}); warnings: {len(r['warnings'])}; status "
        f"{r['status']}\n  held-out J/ref reached {budget}"
    )
    print(
        f"  closed loop: fbsde cost {r['fbsde_cost_mean']:.5g}, {r['reference']} {r['reference_cost_mean']:.5g}, "
        f"ratio {r['cost_ratio']:.4f} ({r['rollouts_priced']} rollouts, {r['closed_loop']}); success fbsde "
        f"{r['fbsde_success_rate']:.3f}, "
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


# ---------------------------------------------------------------------- problems written for this benchmark


def _hover_shifted_ocp() -> ot.OCP:
    """``problems.quadrotor.hover_ocp`` with the thrusts' deviation from hover as the controls.

    ``hover_ocp`` prices ``0.1 |u - u_hover|^2``, a linear term in ``u`` that ``fbsde``'s control law
    (``u = -1/2 R^{-1} G^T Vx``) has no place for, so it refuses that problem; with ``v = u - u_hover``
    the costs read ``0.1 |v|^2`` and the same dynamics, box and costs are the same problem.
    """
    import casadi as ca

    from problems.quadrotor import hover_ocp

    base = hover_ocp()
    hover = np.full(base.nu, 0.5 * 9.81 / 2)  # mass g / 2 per rotor
    v = ca.SX.sym("v", base.nu)
    u_of_v = v + ca.DM(hover)

    def shifted(expr: Any) -> Any:
        return ca.substitute(expr, base.u, u_of_v)

    return ot.OCP(
        states=base.x,
        controls=v,
        dynamics=shifted(base.dynamics_expr),
        dt=base.dt,
        phase_duration=None,
        horizon=base.horizon_duration,
        running_cost=shifted(base.running_cost_expr),
        terminal_cost=base.terminal_cost_expr,
        parameters=base.p,
        parameter_values=base.parameter_values[0],
        control_bounds=(base.u_lb - hover, base.u_ub - hover),
        path_constraints=base.path_expr,
        path_bounds=(base.h_lb, base.h_ub),
        diffusion=base.diffusion,
        discretization=base.discretization,
        initial_state=base.initial_state,
        initial_spread=base.initial_spread,
        state_names=base.state_names,
        control_names=("left thrust - hover", "right thrust - hover"),
        name="planar-quadrotor (thrust about hover)",
    )


def _cartpole_ti_ocp() -> ot.OCP:
    """Cart-pole stabilisation without phases: ``cartpole_dynamics``, a 2 s horizon, starts spread around upright.

    The weights of ``problems.cartpole.stabilization_ocp``; starts ``theta`` in ``0 +- 0.4`` rad (cart
    ``+- 0.1`` m, velocities ``+- 0.2``); diffusion 1 on the two velocities.
    """
    import casadi as ca

    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    p, theta, v, omega = x[0], x[1], x[2], x[3]
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=cartpole.cartpole_dynamics(x, u),
        dt=0.05,
        phase_duration=None,
        horizon=2.0,
        running_cost=p**2 + 20 * (1 - ca.cos(theta)) + 0.1 * v**2 + 0.1 * omega**2 + 0.01 * u[0] ** 2,
        terminal_cost=10 * p**2 + 100 * (1 - ca.cos(theta)) + v**2 + omega**2,
        control_bounds=([-10.0], [10.0]),
        diffusion=np.diag([0.0, 0.0, 1.0, 1.0]),
        discretization="rk4",
        initial_state=[0.0, 0.0, 0.0, 0.0],
        initial_spread=[0.1, 0.4, 0.2, 0.2],
        name="cartpole-time-invariant",
    )


def _textbook_cartpole_ocp() -> ot.OCP:
    """The classic Barto-Sutton-Anderson cart-pole (a rod) from a tilted start, written from the textbook equations.

    Cart 1 kg, pole 0.1 kg, half-length 0.5 m, g = 9.81, force box +-8 N, RK4, dt = 0.02 s, one
    phase of 2 s; running cost ``x^2 + 10 theta^2 + 0.1 xdot^2 + 0.1 thetadot^2 + 0.01 F^2``,
    terminal ``50 |z|^2``; starts theta = 0.4 rad, spread +-0.2 m in x and +-0.1 rad; noise
    0.2 on both velocities. The force box binds for the first part of the swing back to upright.
    """
    import casadi as ca

    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    p, theta, v, omega = x[0], x[1], x[2], x[3]
    g, cart, pole, half = 9.81, 1.0, 0.1, 0.5
    total = cart + pole
    temp = (u[0] + pole * half * omega**2 * ca.sin(theta)) / total
    alpha = (g * ca.sin(theta) - ca.cos(theta) * temp) / (half * (4.0 / 3.0 - pole * ca.cos(theta) ** 2 / total))
    acc = temp - pole * half * alpha * ca.cos(theta) / total
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(v, omega, acc, alpha),
        dt=0.02,
        phase_duration=2.0,
        running_cost=p**2 + 10 * theta**2 + 0.1 * v**2 + 0.1 * omega**2 + 0.01 * u[0] ** 2,
        terminal_cost=50 * ca.sumsqr(x),
        control_bounds=([-8.0], [8.0]),
        diffusion=np.diag([0.0, 0.0, 0.2, 0.2]),
        discretization="rk4",
        initial_state=[0.0, 0.4, 0.0, 0.0],
        initial_spread=[0.2, 0.1, 0.0, 0.0],
        name="cartpole-textbook-tilted",
    )


def _tilted_pendulum_ocp() -> ot.OCP:
    """A torque-limited inverted pendulum from 0.6 +- 0.1 rad (``theta'' = g/l sin(theta) - b theta' + u/(m l^2)``).

    m = l = 1, b = 0.1, torque box +-7 N m: holding the pole at 0.7 rad takes 6.3 N m, so the
    box binds until it is well on its way up (at +-0.15 rad one start in 16, at 0.75 rad falling
    away at 0.19 rad/s, is beyond any control in the box: ``ipopt-ms``'s plan falls too).
    dt = 0.02 s, one phase of 2 s; running cost ``10 theta^2 + 0.1 theta'^2 + 0.05 u^2``,
    terminal ``100 theta^2 + 10 theta'^2``; noise 0.5 on the rate.
    """
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    theta, omega = x[0], x[1]
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(omega, 9.81 * ca.sin(theta) - 0.1 * omega + u[0]),
        dt=0.02,
        phase_duration=2.0,
        running_cost=10 * theta**2 + 0.1 * omega**2 + 0.05 * u[0] ** 2,
        terminal_cost=100 * theta**2 + 10 * omega**2,
        control_bounds=([-7.0], [7.0]),
        diffusion=np.diag([0.0, 0.5]),
        discretization="rk4",
        initial_state=[0.6, 0.0],
        initial_spread=[0.1, 0.2],
        name="pendulum-tilted",
    )


def _heavy_cartpole_ocp() -> ot.OCP:
    """``problems.cartpole.cartpole_dynamics`` with a heavy, long pole (0.5 kg at 0.8 m), tilted to 0.45 +- 0.1 rad.

    Force box +-12 N, dt = 0.025 s, one phase of 2.5 s; running cost ``2 p^2 + 20 (1 - cos theta)
    + 0.1 v^2 + 0.1 omega^2 + 0.02 F^2``, terminal ``20 p^2 + 100 (1 - cos theta) + 2 v^2 + 2 omega^2``;
    noise 0.5 on both velocities.
    """
    import casadi as ca

    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    p, theta, v, omega = x[0], x[1], x[2], x[3]
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=cartpole.cartpole_dynamics(x, u, cart_mass=1.0, pole_mass=0.5, length=0.8),
        dt=0.025,
        phase_duration=2.5,
        running_cost=2 * p**2 + 20 * (1 - ca.cos(theta)) + 0.1 * v**2 + 0.1 * omega**2 + 0.02 * u[0] ** 2,
        terminal_cost=20 * p**2 + 100 * (1 - ca.cos(theta)) + 2 * v**2 + 2 * omega**2,
        control_bounds=([-12.0], [12.0]),
        diffusion=np.diag([0.0, 0.0, 0.5, 0.5]),
        discretization="rk4",
        initial_state=[0.0, 0.45, 0.0, 0.0],
        initial_spread=[0.1, 0.1, 0.1, 0.1],
        name="cartpole-heavy-tilted",
    )


def _summary(out: dict[str, Any]) -> None:
    """One line per case: the closed-loop ratio, the report's ratio and the training budget."""
    print(
        "\n| case | closed loop / reference | noiseless / open loop | iterations | s | to 1.10 (it, s) "
        "| to 1.02 (it, s) | status |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for name, r in out.items():
        if "report" not in r:
            continue
        rep = r["report"]

        def reach(t: str, rep: dict[str, Any] = rep) -> str:
            it = rep.get(f"iterations_to_{t}")
            return f"{it}, {rep[f'seconds_to_{t}']:.0f}" if it is not None else "not reached"

        print(
            f"| {name} | {r['cost_ratio']:.4f} ({r['reference']}) | {rep['cost_ratio']:.4f} | {r['iterations']} | "
            f"{r['train_s']:.0f} | {reach('1.10')} | {reach('1.02')} | {r['status']} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", choices=[*_problems(), "failure", "gpu"], default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    names = args.only or [*_problems(), "failure", "gpu"]
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; noise {NOISE}")
    out: dict[str, Any] = {}
    failed: list[str] = []
    for name in names:
        try:
            if name == "failure":
                f = out["failure"] = honest_failure(args.seed)
                print(
                    f"\n[failure] 5 iterations, zero start, cart-pole: warned {f['warned']}; noiseless cost "
                    f"{f['cost_ratio']:.3g}x the reference; controls report {f['status']}\n  {f['message']}"
                )
            elif name == "gpu":
                g = out["gpu"] = gpu_throughput(args.seed)
                print(f"\n[gpu] {g}")
            else:
                out[name] = run_problem(name, _problems()[name], args.seed)
                _print_row(name, out[name])
        except Exception as exc:  # a case that breaks is reported and the others still run
            failed.append(name)
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"\n[{name}] FAILED: {type(exc).__name__}: {exc}")
    _summary(out)
    if args.json:
        atomic_file(args.json, lambda fh: json.dump(plain_json(out), fh, indent=1))
    if failed:
        raise SystemExit(f"bench_fbsde_general: {len(failed)} case(s) failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
