"""Benchmark of the ``fbsde`` backend on the paper's LIPM: quality against the exact optima, speed, training time.

Usage::

    python benchmarks/bench_fbsde.py                 # shipped checkpoints
    python benchmarks/bench_fbsde.py --train         # retrain every scenario from scratch first (timed)
    python benchmarks/bench_fbsde.py --mpc-rollouts 100

Criteria: (1) one-step velocity map against the exact one-step optimum (a condensed QP
solved here with qpsolvers), (2) 100 walking rollouts of 40 phases at noise 0.1, (3) the
velocity constraint over 64 noisy phases, (4) closed-loop cost against ``osqp-mpc`` at
horizon 60 (``ipopt-ms`` if that is missing) on the same noise draws, (5) ``V(x0)`` against
the Riccati value on the unconstrained problem, (6) training time, (7) controller call
times, (8) the paper-literal loss on (1) and (4). Timings are wall-clock on this machine
and noisy where other processes share the cores (the load average is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np
import torch

import ocp_toolbox as ot
from solvers.fbsde import SCENARIOS, FBSDESolver, find_pretrained
from solvers.fbsde.cli import make_problem
from solvers.lqr import LQRSolver


def _ocp(scenario: str) -> ot.OCP:
    problem, keywords, _ = SCENARIOS[scenario]
    return make_problem(problem, keywords)


def one_step_optimum(ocp: ot.OCP, x0: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Exact one-phase optimum from ``x0`` by a condensed QP (affine dynamics, quadratic costs, linear path rows)."""
    import qpsolvers

    model = ocp.affine_dynamics("bench")
    run, term = ocp.quadratic_running_cost("bench"), ocp.quadratic_terminal_cost("bench")
    A, B, c = model.A, model.B, model.c
    nx, nu, N, dt = ocp.nx, ocp.nu, ocp.N, ocp.dt
    P = ocp.parameter_values
    # x_j = Phi_j x0 + Gam_j U + d_j
    Phi = [np.eye(nx)]
    Gam = [np.zeros((nx, N * nu))]
    d = [np.zeros(nx)]
    for j in range(N):
        G = A @ Gam[-1]
        G[:, j * nu : (j + 1) * nu] += B
        Phi.append(A @ Phi[-1])
        Gam.append(G)
        d.append(A @ d[-1] + c)
    Hq = np.zeros((N * nu, N * nu))
    f = np.zeros(N * nu)
    for j in range(N):
        Hj, hj = run.hessian * dt, np.array(run.linear(P[j])).reshape(-1) * dt
        Sx = np.vstack([Gam[j], np.eye(N * nu)[j * nu : (j + 1) * nu]])  # z_j = Sx U + s
        s = np.concatenate([Phi[j] @ x0 + d[j], np.zeros(nu)])
        Hq += Sx.T @ Hj @ Sx
        f += Sx.T @ (Hj @ s + hj)
    xN = Phi[N] @ x0 + d[N]
    Hq += Gam[N].T @ term.hessian @ Gam[N]
    f += Gam[N].T @ (term.hessian @ xN + np.array(term.linear(P[N])).reshape(-1))
    lb = np.tile(ocp.u_lb, N)
    ub = np.tile(ocp.u_ub, N)
    Gc = hc = None
    if ocp.nh:
        import casadi as ca

        Jh = np.array(ca.evalf(ca.jacobian(ocp.path_expr, ocp.x)), dtype=float)
        rows, rhs = [], []
        for j in range(1, N + 1):
            h0 = np.array(ocp.path_constraints(np.zeros(nx), np.zeros(ocp.nu), P[min(j, N)])).reshape(-1)
            base = Jh @ (Phi[j] @ x0 + d[j]) + h0
            for i in range(ocp.nh):
                if np.isfinite(ocp.h_lb[i]):  # -Jh Gam U <= base - lb
                    rows.append(-(Jh[i] @ Gam[j]))
                    rhs.append(base[i] - ocp.h_lb[i])
                if np.isfinite(ocp.h_ub[i]):
                    rows.append(Jh[i] @ Gam[j])
                    rhs.append(ocp.h_ub[i] - base[i])
        Gc, hc = np.array(rows), np.array(rhs)
    Hs = 0.5 * (Hq + Hq.T)
    bounded = np.isfinite(lb).any() or np.isfinite(ub).any()
    U = qpsolvers.solve_qp(
        Hs,
        f,
        G=Gc,
        h=hc,
        lb=lb if bounded else None,
        ub=ub if bounded else None,
        solver="clarabel",
        tol_gap_abs=1e-10,
        tol_gap_rel=1e-10,
        tol_feas=1e-10,
    )
    if U is None:
        return np.full(N * nu, np.nan), float("nan"), False
    U = U.reshape(N, nu)
    X, cost = ocp.plan_cost(x0, U)
    return X, cost, True


def start_states(ocp: ot.OCP, n: int = 64) -> np.ndarray:
    """``n`` start states with both velocities spread evenly over ``v0 +- spread``."""
    x0 = np.tile(ocp.initial_state, (n, 1))
    for i in range(ocp.nx):
        if ocp.initial_spread[i] > 0:
            x0[:, i] = np.linspace(
                ocp.initial_state[i] - ocp.initial_spread[i], ocp.initial_state[i] + ocp.initial_spread[i], n
            )
    return x0


def velocity_map(fb: FBSDESolver, ocp: ot.OCP) -> dict[str, Any]:
    """Criterion 1 figures for ``fb`` and the exact optimum."""
    X0 = start_states(ocp)
    sol = fb.solve(X0)
    opt = [one_step_optimum(ocp, x) for x in X0]
    v_opt = np.array([o[0][-1, 2] for o in opt])
    c_opt = np.array([o[1] for o in opt])
    v_fb = sol.x[:, -1, 2]
    return {
        "start_std": float(X0[:, 2].std()),
        "fbsde_end_std": float(v_fb.std()),
        "fbsde_end_mean": float(v_fb.mean()),
        "fbsde_cost_mean": float(np.mean(sol.cost)),
        "opt_end_std": float(v_opt.std()),
        "opt_end_mean": float(v_opt.mean()),
        "opt_cost_mean": float(c_opt.mean()),
        "cost_ratio": float(np.mean(sol.cost) / c_opt.mean()),
        "v0": float(ocp.initial_state[2]),
    }


def walking(ocp: ot.OCP, ctrl: ot.Controller, n: int, phases: int, noise: float, seed: int = 0) -> Any:
    x0 = np.tile(ocp.initial_state, (n, 1))
    return ot.simulate(ocp, ctrl, x0, n_phases=phases, noise_scale=noise, seed=seed)


def load(scenario: str, trained: dict[str, FBSDESolver]) -> FBSDESolver:
    if scenario in trained:
        return trained[scenario]
    ocp = _ocp(scenario)
    return FBSDESolver(ocp, checkpoint=find_pretrained(ocp, scenario))


def mpc_controller(ocp: ot.OCP) -> tuple[str, ot.Controller]:
    for name in ("osqp-mpc", "ipopt-ms"):
        try:
            return name, ot.make_solver(name, ocp, horizon=60).controller()
        except ot.OCPToolboxError:
            continue
    raise RuntimeError("neither osqp-mpc nor ipopt-ms is available")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train", action="store_true", help="retrain every scenario from scratch (timed) first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--mpc-rollouts", type=int, default=20, help="rollouts of the MPC comparison (default 20)")
    parser.add_argument("--json", default=None, help="write all figures to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out: dict[str, Any] = {}
    print(
        f"torch {torch.__version__}, {args.threads} thread(s); "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )

    trained: dict[str, FBSDESolver] = {}
    print("\n(6) training time from scratch (iterations, wall time)")
    for scenario in SCENARIOS:
        if args.train:
            problem, keywords, extra = SCENARIOS[scenario]
            fb = FBSDESolver(make_problem(problem, keywords), **extra)
            fb.train(seed=args.seed, progress=False)
            trained[scenario] = fb
            info = fb.training_info
            src = "trained now"
        else:
            info = load(scenario, trained).training_info
            src = "recorded in the shipped checkpoint"
        print(
            f"  {scenario:26s} {info['iterations']:5d} it  {info['wall_time_s']:6.1f} s wall"
            f"  ({src}, {info['torch_threads']} thread)"
        )
        out.setdefault("training", {})[scenario] = {
            "iterations": info["iterations"],
            "wall_time_s": info["wall_time_s"],
        }

    print("\n(1)/(8) one-step start/end velocity map, noiseless, 64 starts over v0 +- 0.3 (x axis; y identical)")
    for scenario in ("lipm-box0.075", "lipm-box0.15", "lipm-box0.075-paperloss", "lipm-box0.075-zeroinit"):
        m = velocity_map(load(scenario, trained), _ocp(scenario))
        out.setdefault("velocity_map", {})[scenario] = m
        print(
            f"  {scenario:26s} end std {m['fbsde_end_std']:.4f} (opt {m['opt_end_std']:.4f})  end mean "
            f"{m['fbsde_end_mean']:.4f} (opt {m['opt_end_mean']:.4f}, v0 {m['v0']:.4f})  mean cost "
            f"{m['fbsde_cost_mean']:.4f} (opt {m['opt_cost_mean']:.4f}, ratio {m['cost_ratio']:.4f})"
        )
    for scenario in ("lipm-box0.075", "lipm-box0.15"):
        # The Riccati start alone (the LQ feedback, clipped to the box): what training starts from.
        ocp = _ocp(scenario)
        X0 = start_states(ocp)
        lq = ot.simulate(ocp, LQRSolver(ocp, mode="shrinking").controller(), X0, n_phases=1, noise_scale=0.0)
        # Its requests leave the box (the simulator clips them), so evaluate counts those rollouts as violating
        # and leaves them out of cost_mean; the reference is the cost of every clipped rollout.
        lq_cost = float(np.mean(ot.rollout_costs(ocp, lq)[0]))
        v_end = lq.phase_end[:, 0, 2]
        ref = out["velocity_map"][scenario]
        print(
            f"  {'clipped LQR, ' + scenario[5:]:26s} end std {v_end.std():.4f}  end mean {v_end.mean():.4f}  "
            f"mean cost {lq_cost:.4f} (ratio {lq_cost / ref['opt_cost_mean']:.4f})  [reference]"
        )
        out["velocity_map"][scenario]["clipped_lqr_cost_ratio"] = lq_cost / ref["opt_cost_mean"]

    print("\n(2) walking: 100 rollouts x 40 phases, noise 0.1, from the nominal start")
    for scenario in ("lipm-box0.075", "lipm-box0.15"):
        ocp = _ocp(scenario)
        traj = walking(ocp, load(scenario, trained).controller(), 100, 40, 0.1, args.seed)
        ev = ot.evaluate(ocp, traj)
        vs = traj.phase_start[:, :, 2:4]
        v0 = ocp.initial_state[2]
        ok = bool(np.all(np.abs(vs - v0) <= 0.3))
        box = float(np.abs(traj.u_requested).max())
        print(
            f"  {scenario:26s} success {ev['success_rate']:.3f}  max |CoP| requested {box:.4f} (box "
            f"{ocp.u_ub[0]:.3f}), control violation {ev['max_control_violation']:.2e}  phase-start v in "
            f"[{vs.min():.4f}, {vs.max():.4f}] (all within v0+-0.3: {ok})  cost mean {ev['cost_mean']:.3f}"
        )
        out.setdefault("walking", {})[scenario] = {
            "success_rate": ev["success_rate"],
            "max_cop": box,
            "phase_start_v_min": float(vs.min()),
            "phase_start_v_max": float(vs.max()),
            "cost_mean": ev["cost_mean"],
        }

    print(
        "\n(3) velocity constraint v >= 1.0: 64 consecutive phases, noise 0.1 (1 rollout, and 4 rollouts), "
        "beside osqp-mpc h=60 with the hard constraint on the same draws"
    )
    for box_s, con_s in (("lipm-box0.075", "lipm-box0.075-vmin1"), ("lipm-box0.15", "lipm-box0.15-vmin1")):
        ocp_c = _ocp(con_s)
        fb_c = load(con_s, trained)
        traj = walking(ocp_c, fb_c.controller(), 1, 64, 0.1, args.seed)
        ev = ot.evaluate(ocp_c, traj)
        ev4 = ot.evaluate(ocp_c, walking(ocp_c, fb_c.controller(), 4, 64, 0.1, args.seed))
        name, mpc = mpc_controller(ocp_c)
        ev_m = ot.evaluate(ocp_c, walking(ocp_c, mpc, 1, 64, 0.1, args.seed))
        name, mpc = mpc_controller(ocp_c)
        ev_m4 = ot.evaluate(ocp_c, walking(ocp_c, mpc, 4, 64, 0.1, args.seed))
        ocp_u = _ocp(box_s)
        traj_u = walking(ocp_u, load(box_s, trained).controller(), 1, 64, 0.1, args.seed)
        v = traj_u.x[0, :-1, 2:4].reshape(64, ocp_u.N, 2)
        frac = float((v.min(axis=(1, 2)) < 1.0).mean())
        worst_u = float(np.maximum(1.0 - v, 0).max())
        print(
            f"  {con_s:26s} constrained: success {ev['success_rate']:.0f}, worst violation "
            f"{ev['max_state_violation']:.4f} m/s (4 rollouts {ev4['max_state_violation']:.4f}; {name} h=60 "
            f"{ev_m['max_state_violation']:.4f}, 4 rollouts {ev_m4['max_state_violation']:.4f});  "
            f"unconstrained policy: violates in {frac * 100:.0f}% of phases (worst {worst_u:.3f} m/s)"
        )
        out.setdefault("velocity_constraint", {})[con_s] = {
            "worst_violation": ev["max_state_violation"],
            "worst_violation_4": ev4["max_state_violation"],
            "mpc": name,
            "mpc_worst_violation": ev_m["max_state_violation"],
            "mpc_worst_violation_4": ev_m4["max_state_violation"],
            "unconstrained_violating_phase_fraction": frac,
            "unconstrained_worst": worst_u,
        }

    print(f"\n(4)/(8) closed-loop cost, 40 phases, noise 0.1, {args.mpc_rollouts} rollouts on the same noise draws")
    for scenario, base in (
        ("lipm-box0.075", None),
        ("lipm-box0.15", None),
        ("lipm-box0.075-paperloss", "lipm-box0.075"),
        ("lipm-box0.075-zeroinit", "lipm-box0.075"),
    ):
        ocp = _ocp(scenario)
        n = args.mpc_rollouts
        ev = ot.evaluate(ocp, walking(ocp, load(scenario, trained).controller(), n, 40, 0.1, args.seed))
        key = base or scenario
        if key not in out.get("mpc", {}):
            name, mpc = mpc_controller(ocp)
            t0 = time.perf_counter()
            ev_m = ot.evaluate(ocp, walking(ocp, mpc, n, 40, 0.1, args.seed))
            out.setdefault("mpc", {})[key] = {
                "name": name,
                "cost_mean": ev_m["cost_mean"],
                "time": time.perf_counter() - t0,
            }
        m = out["mpc"][key]
        ratio = ev["cost_mean"] / m["cost_mean"]
        print(
            f"  {scenario:26s} fbsde cost {ev['cost_mean']:.3f} (success {ev['success_rate']:.2f})  {m['name']} h=60 "
            f"{m['cost_mean']:.3f}  ratio {ratio:.4f}"
        )
        out.setdefault("closed_loop", {})[scenario] = {"fbsde": ev["cost_mean"], "mpc": m["cost_mean"], "ratio": ratio}
        if base is None:
            lq = LQRSolver(ocp, mode="shrinking").controller()
            ev_l = ot.evaluate(ocp, walking(ocp, lq, n, 40, 0.1, args.seed))
            # The LQR requests CoPs outside the box (the simulator clips them), so evaluate counts its
            # rollouts as violating and reports no cost_mean; the reference is the cost of the clipped loop.
            costs = np.array([c for c in ev_l["cost"] if c is not None], dtype=float)
            lq_cost = float(costs.mean()) if costs.size else float("nan")
            print(
                f"  {'clipped LQR, ' + scenario[5:]:26s} cost {lq_cost:.3f}  ratio "
                f"{lq_cost / m['cost_mean']:.4f}  [reference: the Riccati start alone, requests clipped; "
                f"success {ev_l['success_rate']:.2f}]"
            )
            out["closed_loop"][scenario]["clipped_lqr"] = lq_cost

    print("\n(5) unconstrained LQ variant: V(x0) against the Riccati value (with the training-noise term), 32 starts")
    fb = load("lipm-unconstrained", trained)
    ocp = fb.ocp
    X0 = ocp.sample_initial_states(32, args.seed)
    v_fb = fb.value(X0)
    v_lqr = LQRSolver(ocp).value(X0, 0, noise_scale=fb.options.sampling.train_noise)
    rel = np.abs(v_fb / v_lqr - 1)
    print(
        f"  max relative error {rel.max() * 100:.3f}%  mean {rel.mean() * 100:.3f}%  "
        f"(Riccati values {v_lqr.min():.3f}..{v_lqr.max():.3f})"
    )
    out["value"] = {"max_rel_error": float(rel.max()), "mean_rel_error": float(rel.mean())}

    print("\n(7) controller call time (single state: consecutive calls along a noiseless walk, 40 phases)")
    fb = load("lipm-box0.075", trained)
    ocp = fb.ocp

    def single_times(ctrl: ot.Controller, phases: int = 40) -> np.ndarray:
        x = ocp.initial_state.copy()
        times = []
        for k in range(ocp.N * phases):
            t0 = time.perf_counter()
            u = ctrl(x, k)
            times.append(time.perf_counter() - t0)
            x = (
                np.asarray(ocp.step(x, u, ocp.parameter(k % ocp.N))).reshape(-1)
                if k % ocp.N != ocp.N - 1
                else ocp.initial_state.copy()
            )
        return np.array(times) * 1e6

    single: dict[str, Any] = {}
    default_ctrl = fb.controller()
    paths = [(f"default ({default_ctrl.single_path})", default_ctrl), ("numpy", fb.controller(backend="numpy"))]
    for label, ctrl in paths:
        t1 = single_times(ctrl)
        single[label] = {"median_us": float(np.median(t1)), "p99_us": float(np.percentile(t1, 99))}
        print(f"  batch 1, {label:20s} median {np.median(t1):7.2f} us, p99 {np.percentile(t1, 99):7.2f} us")
    fun = fb.policy_function()
    s0 = np.zeros(fun.size1_in(1))
    ts = []
    for k in range(200):
        t0 = time.perf_counter()
        fun(ocp.initial_state, s0, k % ocp.N, 0.0)
        ts.append(time.perf_counter() - t0)
    single["casadi_function_call"] = {"median_us": float(np.median(ts) * 1e6)}
    print(f"  batch 1, CasADi Function called from Python: median {np.median(ts) * 1e6:.1f} us (for embedding/codegen)")
    X = np.tile(ocp.initial_state, (1024, 1)) + 0.01 * np.random.default_rng(0).standard_normal((1024, 4))
    res = {}
    threads = torch.get_num_threads()
    variants = [("torch", "float64", threads), ("torch", "float32", threads), ("numpy", "float64", threads)]
    if (os.cpu_count() or 1) > 1 and threads == 1:
        variants += [("torch", "float64", 2), ("torch", "float32", 2)]
    for backend, dtype, n_threads in variants:
        torch.set_num_threads(n_threads)
        c = fb.controller(backend=backend, batch_dtype=dtype)
        ts = []
        for k in range(35 * 4):
            t0 = time.perf_counter()
            c(X, k)
            ts.append(time.perf_counter() - t0)
        label = f"{backend} {dtype}, {n_threads} thread(s)" if backend == "torch" else "numpy float64"
        res[label] = float(np.median(ts) * 1e3)
    torch.set_num_threads(threads)
    print("  batch 1024 (median of 140 calls): " + ";  ".join(f"{k} {v:.3f} ms" for k, v in res.items()))
    out["call_time"] = {"batch1": single, "batch1024_ms": res}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
