"""The seed paper's experiments (``ocp-toolbox reproduce``) as figures, with each claim beside the measured figure.

Experiments (Dai et al., arXiv 2107.07931, section V), on the LIPM walking problem:

- Fig. 2: start/end velocity map of one footstep, 64 start velocities, noiseless and noisy,
  beside the exact one-step optimum;
- Fig. 4: 20 steps of walking, noiseless and noisy (local frame and world frame), 40 steps checked;
- Fig. 5: the velocity constraint ``v >= 1`` over 64 consecutive noisy steps, with and without;
- Fig. 6: 420 control computations, the policy against the 60-sample MPC, cvxpy as the paper's CVX.

The policy is the ``fbsde`` backend (its shipped checkpoints, or trained afresh with
``--retrain``); the MPC is ``osqp-mpc`` and the CVX comparator ``cvxpy-mpc``, both at horizon 60.
A backend that is not available here is reported as such in ``summary.md``; nothing is filled in.

Registered as the ``dai2021`` entry point of ``ocp_toolbox.reproductions``; the bookkeeping
(failures, the output folder written whole) is :class:`ocp_toolbox.lab.reproduce.Reproduction`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ocp_toolbox import plotting
from ocp_toolbox.contract.registry import available_solvers, make_solver
from ocp_toolbox.errors import OCPToolboxError
from ocp_toolbox.harness.evaluation import evaluate
from ocp_toolbox.harness.simulation import simulate
from ocp_toolbox.lab.reproduce import Reproduction

from . import walking_ocp

__all__ = ["reproduce", "PAPER_NOISE", "POLICY", "MPC", "CVX"]

VELOCITY_X = 2  # state index of the CoM velocity along x: the velocity the paper's Figs. 2 and 5 show

POLICY, MPC, CVX = "fbsde", "osqp-mpc", "cvxpy-mpc"
PAPER_NOISE = 0.1  # "noisy": the simulated noise scale (at the paper's scale 1 even optimal control diverges)
_MAP_BOX, _WALK_BOX = 0.075, 0.15  # the paper's text, and its walking figure's clip


def _completed(metrics: dict[str, Any]) -> float:
    """Share of rollouts that ran to the end (finite and bounded), whatever their constraint violations."""
    return float(np.mean(np.logical_and(metrics["rollout_finite"], metrics["rollout_bounded"])))


def _even_starts(ocp: Any, n: int = 64) -> np.ndarray:
    """``n`` start states with velocities spread evenly over the nominal +- spread, on both axes."""
    spread = ocp.initial_spread[2:]
    offsets = np.linspace(-1.0, 1.0, n)[:, None] * spread
    x0 = np.tile(ocp.initial_state, (n, 1))
    x0[:, 2:] += offsets
    return x0


class _Experiments(Reproduction):
    def __init__(self, retrain: bool, iterations: int | None, seed: int) -> None:
        super().__init__()
        self.retrain, self.iterations, self.seed = retrain, iterations, seed
        self.here = set(available_solvers())
        self._policies: dict[str, Any] = {}

    def steps(self) -> list[tuple[str, Callable[[], None]]]:
        return [("Fig. 2", self.fig2), ("Fig. 4", self.fig4), ("Fig. 5", self.fig5), ("Fig. 6", self.fig6)]

    def policy(self, **kw: Any) -> Any:
        key = json.dumps(kw, sort_keys=True)
        if key not in self._policies:
            ocp = walking_ocp(**kw)
            if self.retrain:
                solver = make_solver(POLICY, ocp)
                t0 = time.perf_counter()
                solver.train(iterations=self.iterations, seed=self.seed)
                self.notes.append(f"trained {POLICY} for walking_ocp({key}) in {time.perf_counter() - t0:.0f} s")
            else:
                solver = make_solver(POLICY, ocp, pretrained=True)
            self._policies[key] = (ocp, solver)
        return self._policies[key]

    def optimum_end_velocities(self, ocp: Any, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        for name in (MPC, "ipopt-ms"):
            if name in self.here:
                sol = make_solver(name, ocp, horizon=ocp.N).solve(x0)
                return sol.x[:, -1, 2], np.asarray(sol.cost)
        return None

    # ------------------------------------------------------------------ Fig. 2
    def fig2(self) -> None:
        for box in (_MAP_BOX, _WALK_BOX):
            ocp, solver = self.policy(cop_limit=box)
            x0 = _even_starts(ocp)
            runs = {
                "noiseless": simulate(ocp, solver.controller(), x0, 1, 0.0, self.seed),
                f"noise {PAPER_NOISE:g}": simulate(ocp, solver.controller(), x0, 1, PAPER_NOISE, self.seed),
            }
            self.figures[f"fig2_start_end_map_box{box:g}.png"] = plotting.phase_map(
                ocp, runs, states=VELOCITY_X, title=f"Fig. 2: start and end velocity of one step, box +-{box:g}"
            )
            end = runs["noiseless"].phase_end[:, 0, 2]
            noisy = runs[f"noise {PAPER_NOISE:g}"].phase_end[:, 0, 2]
            cost = evaluate(ocp, runs["noiseless"])["cost_mean"]
            opt = self.optimum_end_velocities(ocp, x0)
            measured = (
                f"noiseless: end std {np.std(end):.4f}, mean {np.mean(end):.4f} (start std {np.std(x0[:, 2]):.3f})"
            )
            if opt is not None:
                measured += (
                    f"; exact one-step optimum: std {np.std(opt[0]):.4f}, mean {np.mean(opt[0]):.4f}; "
                    f"policy cost {cost:.4g} = {cost / float(np.mean(opt[1])):.3f} x optimum"
                )
            self.numbers[f"fig2_box{box:g}"] = {
                "end_std": float(np.std(end)),
                "end_mean": float(np.mean(end)),
                "noisy_end_std": float(np.std(noisy)),
                "cost_mean": cost,
                "optimum_end_std": None if opt is None else float(np.std(opt[0])),
                "optimum_end_mean": None if opt is None else float(np.mean(opt[0])),
                "optimum_cost_mean": None if opt is None else float(np.mean(opt[1])),
            }
            self.claims.append(
                (
                    f"Fig. 2 (box +-{box:g}): noiseless starts map to a very small interval near the nominal "
                    f"velocity {ocp.initial_state[2]:.4f}",
                    "qualitative (figure)",
                    measured,
                    f"fig2_start_end_map_box{box:g}.png",
                )
            )
            self.claims.append(
                (
                    f"Fig. 2 (box +-{box:g}): with noise, also a small interval, larger than noiseless",
                    "qualitative (figure)",
                    f"noise {PAPER_NOISE:g}: end std {np.std(noisy):.4f}, mean {np.mean(noisy):.4f}",
                    f"fig2_start_end_map_box{box:g}.png",
                )
            )

    # ------------------------------------------------------------------ Fig. 4
    def fig4(self) -> None:
        ocp, solver = self.policy(cop_limit=_WALK_BOX)
        for label, noise in (("noiseless", 0.0), ("noisy", PAPER_NOISE)):
            traj = simulate(ocp, solver.controller(), ocp.initial_state, 40, noise, self.seed)
            first20 = simulate(ocp, solver.controller(), ocp.initial_state, 20, noise, self.seed)
            title = f"{POLICY}, {label} (noise {noise:g}), box +-{_WALK_BOX:g}"
            self.figures[f"fig4_walking_{label}_local.png"] = plotting.phase_timeline(
                ocp, first20, states=(0, 1, 2, 3), controls=(0, 1), title=title
            )
            # The CoP (controls 0, 1) is a point in the CoM's plane; its box is the foot.
            self.figures[f"fig4_walking_{label}_world.png"] = plotting.world_path(
                ocp, first20, position=(0, 1), controls=(0, 1), title=title
            )
            many = simulate(ocp, solver.controller(), ocp.sample_initial_states(32, self.seed), 40, noise, self.seed)
            m = evaluate(ocp, many)
            starts = traj.phase_start[0, :, 2]
            drift = float(np.abs(starts[-10:].mean() - starts[:10].mean())) if traj.success[0] else None
            self.numbers[f"fig4_{label}"] = {
                "success_40_steps": bool(traj.success[0]),
                "success_rate_32x40": m["success_rate"],
                "max_control_violation": m["max_control_violation"],
                "start_velocity_drift_first_vs_last_10": drift,
            }
            self.claims.append(
                (
                    f"Fig. 4 ({label}): cyclic walking over 20 steps; 40 tested, no deterioration",
                    "20 shown, 40 tested",
                    f"nominal start, 40 steps: {'completed' if traj.success[0] else 'FAILED'}; 32 spread starts x 40 "
                    f"steps: success {m['success_rate']:.0%}; |mean start velocity, last 10 - first 10 steps| = "
                    f"{'-' if drift is None else f'{drift:.4f}'} m/s",
                    f"fig4_walking_{label}_local.png",
                )
            )

    # ------------------------------------------------------------------ Fig. 5
    def fig5(self) -> None:
        # Both boxes: the paper's figures clip the CoP at +-0.15 (the figure is drawn for that box);
        # at its text's +-0.075 even MPC with the hard constraint cannot hold v >= 1 under this noise.
        for box in (_WALK_BOX, _MAP_BOX):
            judge = walking_ocp(cop_limit=box, v_min=1.0)  # violations measured against v >= 1
            runs, stats = {}, {}
            for label, kw in (("constrained", {"v_min": 1.0}), ("unconstrained", {})):
                _, solver = self.policy(cop_limit=box, **kw)
                traj = simulate(judge, solver.controller(), judge.initial_state, 64, PAPER_NOISE, self.seed)
                runs[f"{label} policy"] = traj
                stats[label] = evaluate(judge, traj)
            name = f"fig5_velocity_constraint_box{box:g}.png"
            self.figures[name] = plotting.constraint_band(
                judge, runs, states=VELOCITY_X, title=f"Fig. 5: v >= 1 over 64 noisy steps, box +-{box:g}"
            )
            for label, m in stats.items():
                self.numbers[f"fig5_box{box:g}_{label}"] = {
                    "success": m["success_rate"],  # finite, bounded and v >= 1 held throughout
                    "completed": _completed(m),  # ran 64 steps without diverging
                    "max_violation": m["max_state_violation"],
                    "phases_violating": m["state_violation_phase_rate"],
                }
            c, u = stats["constrained"], stats["unconstrained"]
            self.claims.append(
                (
                    f"Fig. 5 (box +-{box:g}): constrained policy respects v >= 1 over 64 noisy steps",
                    "respected over all steps",
                    f"worst violation {c['max_state_violation']:.4f} m/s, "
                    f"phases violating {c['state_violation_phase_rate']:.0%}, completed {_completed(c):.0%} "
                    f"(within v >= 1 throughout: {c['success_rate']:.0%})",
                    name,
                )
            )
            self.claims.append(
                (
                    f"Fig. 5 (box +-{box:g}): unconstrained policy: every instance goes beyond the boundary",
                    "every instance",
                    f"worst violation {u['max_state_violation']:.4f} m/s, "
                    f"phases violating {u['state_violation_phase_rate']:.0%}",
                    name,
                )
            )

    # ------------------------------------------------------------------ Fig. 6
    def fig6(self) -> None:
        import gc

        ocp = walking_ocp(cop_limit=_MAP_BOX)
        phases = 12  # 12 x 35 = 420 control computations, one state each
        controllers = {}
        policy_label = f"{POLICY} (policy)"
        try:  # without the policy the figure still times the other controllers
            controllers[policy_label] = self.policy(cop_limit=_MAP_BOX)[1].controller()
        except OCPToolboxError as exc:
            self.fail(f"Fig. 6 goes without the {POLICY} policy: {type(exc).__name__}: {exc}")
        for label, name, kw in ((f"{MPC} (H=60)", MPC, {}), (f"{MPC} daqp (H=60)", MPC, {"qp_solver": "daqp"}),
                                (f"{CVX} (H=60)", CVX, {})):  # fmt: skip
            try:
                controllers[label] = make_solver(name, ocp, horizon=60, **kw).controller()
            except OCPToolboxError as exc:
                self.fail(f"Fig. 6 goes without {label}: {type(exc).__name__}: {exc}")
        times = {}
        for label, ctrl in controllers.items():
            # One untimed pass sets up what the controller caches (per-offset QPs, compiled problems);
            # the collector is frozen during the timed pass so its full sweeps land in no backend's share.
            simulate(ocp, ctrl, ocp.initial_state, phases, PAPER_NOISE, self.seed)
            gc.collect()
            gc.freeze()
            try:
                times[label] = simulate(ocp, ctrl, ocp.initial_state, phases, PAPER_NOISE, self.seed).call_time
            finally:
                gc.unfreeze()
        if not times:
            raise RuntimeError("no controller could be timed")
        self.figures["fig6_computation_time.png"] = plotting.call_time_distribution(
            times, budget=ocp.dt, title=f"Fig. 6: time per control call, {phases * ocp.N} calls each"
        )
        summary = {k: {"mean": float(v.mean()), "median": float(np.median(v)), "std": float(v.std()), "n": int(v.size)}
                   for k, v in times.items()}  # fmt: skip
        self.numbers["fig6"] = summary
        if policy_label not in times:
            return
        pol = times[policy_label]
        for key in (f"{CVX} (H=60)", f"{MPC} (H=60)", f"{MPC} daqp (H=60)"):
            if key in times:
                other = times[key]
                paper = "6.67x faster on average, less variance" if key.startswith(CVX) else "(not in the paper)"
                self.claims.append(
                    (
                        f"Fig. 6: policy vs {key}, 420 control computations",
                        paper,
                        f"mean {other.mean() * 1e6:.1f} us vs {pol.mean() * 1e6:.1f} us: "
                        f"{other.mean() / pol.mean():.1f}x faster (median ratio "
                        f"{np.median(other) / np.median(pol):.1f}x); std {other.std() * 1e6:.1f} us vs "
                        f"{pol.std() * 1e6:.1f} us",
                        "fig6_computation_time.png",
                    )
                )

    def header(self, seconds: float) -> list[str]:
        return [
            "# Reproduction of Dai et al., 'Learning Locomotion Controllers for Walking Using Deep FBSDE'",
            "",
            f"Measured by `ocp-toolbox reproduce{' --retrain' if self.retrain else ''}` in {seconds:.0f} s. Noisy "
            f"runs use simulated noise scale {PAPER_NOISE:g} (the OCP's diffusion diag(0, 0, 1, 1) times "
            f"{PAPER_NOISE:g}). Policy: the {POLICY} backend's "
            + ("freshly trained" if self.retrain else "shipped")
            + " checkpoints. Times are wall time per control call on this machine.",
            "",
        ]


def reproduce(
    out: str | Path = "reproduce-out",
    retrain: bool = False,
    iterations: int | None = None,
    seed: int = 0,
    progress: bool | str | None = None,
) -> dict[str, Any]:
    """Run the paper's experiments and write figures, ``summary.md`` and ``numbers.json`` to ``out`` (atomically).

    The entry point ``ocp-toolbox reproduce`` calls (registered as the ``dai2021`` reproduction), with
    the parameters of :func:`ocp_toolbox.lab.reproduce.reproduce` but ``paper``.

    Parameters
    ----------
    out : path
        The folder the figures, ``summary.md`` and ``numbers.json`` replace.
    retrain, iterations
        Train the policies from scratch (seed ``seed``; ``iterations`` of them, default the
        backend's) instead of loading the shipped checkpoints.
    seed : int
        Seeds the simulated noise, and the training with ``retrain``.
    progress : bool, "auto" or None
        A bar over the figures: ``None``/``"auto"`` only on a terminal, ``True`` always, ``False`` never.

    Returns
    -------
    dict
        The measured numbers (as in ``numbers.json``); a ``"failures"`` entry lists the parts
        that could not be done (the figures that did not need them are still written).
    """
    return _Experiments(retrain, iterations, seed).run(out, progress=progress)
