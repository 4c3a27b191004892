"""One evaluator for every backend: the same metrics, computed with the OCP's own functions.

A rollout *succeeds* when it is

- **finite**: the controller answered every call with finite numbers (it did not raise,
  return a NaN or, with ``stop_on_failure``, report an unusable status), so it ran to the end
  or until it diverged;
- **bounded**: its state never left ``|x_i| <= divergence_bound`` (the simulator's bound);
- **within the constraints**: on every simulated sample the path constraints hold, and the
  controls the controller *requested* lie in the control box, each to within
  :data:`VIOLATION_TOLERANCE` (a request the simulator had to clip is a violation).

The three parts are reported beside ``success_rate`` (``finite_rate``, ``bounded_rate``,
``constraints_met_rate``; per rollout in ``rollout_*``). Costs (``cost_mean``, ``cost_std``)
are over successful rollouts only.

A rollout is priced by the horizon rule (:class:`~ocp_toolbox.HorizonLayout`) over its ``K``
samples from sample 0: for a phased OCP the terminal cost at every phase end; for a
time-invariant one (``phase_duration=None``) once, on the rollout's final state, with no
cost between its blocks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..contract.status import Status
from ..model.constraints import violation
from ..model.pricing import cost_terms, map_rows
from ..model.problem import OCP
from .simulation import Trajectory

__all__ = ["evaluate", "rollout_costs", "call_time_metrics", "VIOLATION_TOLERANCE"]

VIOLATION_TOLERANCE = 1e-4
"""A bound is *counted* as violated when exceeded by more than this (QP and NLP solvers meet their
constraints to ~1e-5); the ``max_*`` figures are exact. A rollout with a larger violation does not succeed."""


def _state_rows(ocp: OCP, samples: np.ndarray) -> np.ndarray:
    """Parameter rows of the simulated states at global samples ``samples`` (after any reset)."""
    if ocp.time_invariant:
        return np.minimum(samples, ocp.n_rows - 1)
    return samples % ocp.N


def pricing_table(ocp: OCP, traj: Trajectory, parameter_values: Any = None) -> np.ndarray:
    """The parameter table to price ``traj`` with: ``parameter_values``, else the run's own, else the OCP's."""
    if parameter_values is None:
        parameter_values = traj.parameter_values
    return ocp.check_parameter_values(parameter_values)


def rollout_costs(ocp: OCP, traj: Trajectory, parameter_values: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Cost of each rollout and of each of its phases, by the horizon rule over the rollout.

    Running cost times ``dt`` at every sample (with the parameter row of the sample's
    phase position) plus the terminal cost at every phase end (a time-invariant OCP: once,
    on the final state, counted in the last block), on the states and applied controls of
    the trajectory. Failed rollouts get NaN.

    Parameters
    ----------
    ocp : OCP
    traj : Trajectory
    parameter_values : array_like, optional
        Parameter table to price with; default the one the trajectory was simulated with
        (``traj.parameter_values``: the controller's solver's table, e.g. one given with
        :meth:`~ocp_toolbox.Solver.set_parameter_values`), else the OCP's own.

    Returns
    -------
    total : ndarray, shape (B,)
    per_phase : ndarray, shape (B, P)
    """
    B, K, N, P = traj.batch_size, traj.n_samples, traj.phase_length, traj.n_phases
    table = pricing_table(ocp, traj, parameter_values)
    layout = ocp.horizon_layout(0, K)
    ok = traj.success
    stage = np.full((B, K), np.nan)
    terminal = np.full((B, K + 1), np.nan)
    if ok.any():
        # The terminal costs inside the rollout fall at its phase ends, on the (noisy) states reached there.
        ends = traj.phase_end[ok] if (layout.terminal_row >= 0).any() else None
        stage[ok], terminal[ok] = cost_terms(ocp, layout, traj.x[ok], traj.u[ok], table, ends)
    # Phase by phase; a terminal cost on the rollout's final state (time-invariant problems) counts in the last.
    per_phase = stage.reshape(B, P, N).sum(axis=2) + terminal[:, :K].reshape(B, P, N).sum(axis=2)
    per_phase[:, -1] += terminal[:, K]
    return per_phase.sum(axis=1), per_phase


def _worst(
    ocp: OCP, xs: np.ndarray, us: np.ndarray | None, ps: np.ndarray, which: np.ndarray, lb: np.ndarray, ub: np.ndarray
) -> np.ndarray:
    """Largest violation of the path-constraint rows ``which`` per row of ``xs`` (0 where not finite)."""
    finite = np.isfinite(xs).all(axis=1) if us is None else np.isfinite(xs).all(axis=1) & np.isfinite(us).all(axis=1)
    us = np.zeros((xs.shape[0], ocp.nu)) if us is None else us  # the rows of the states alone do not read u
    h = np.full((xs.shape[0], int(which.sum())), np.nan)
    h[finite] = map_rows(ocp.path_constraints, xs[finite], us[finite], ps[finite])[:, which]
    return np.nan_to_num(violation(h, lb, ub).max(axis=1, initial=0.0))


def _path_worst(ocp: OCP, traj: Trajectory, table: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest violation of the path-constraint rows ``which`` per sample ``(B, K)`` and per phase end ``(B, P)``."""
    B, K, P, rows = traj.batch_size, traj.n_samples, traj.n_phases, ocp.path_rows
    samples, ends = np.zeros((B, K)), np.zeros((B, P))
    state_rows, mixed_rows = which & ~rows.mixed, which & rows.mixed
    if state_rows.any():
        lb, ub = rows.lb[state_rows], rows.ub[state_rows]
        params = table[_state_rows(ocp, np.arange(1, K + 1))]
        xs = traj.x[:, 1:].reshape(-1, ocp.nx)
        samples = _worst(ocp, xs, None, np.tile(params, (B, 1)), state_rows, lb, ub).reshape(B, K)
        xe = traj.phase_end.reshape(-1, ocp.nx)
        ends = _worst(ocp, xe, None, np.tile(table[ocp.end_row], (xe.shape[0], 1)), state_rows, lb, ub).reshape(B, P)
    if mixed_rows.any():
        params = table[_state_rows(ocp, np.arange(K))]
        xs, us = traj.x[:, :K].reshape(-1, ocp.nx), traj.u_requested.reshape(-1, ocp.nu)
        lb, ub = rows.lb[mixed_rows], rows.ub[mixed_rows]
        samples = np.maximum(samples, _worst(ocp, xs, us, np.tile(params, (B, 1)), mixed_rows, lb, ub).reshape(B, K))
    return samples, ends


def _terminal_worst_per_phase(ocp: OCP, traj: Trajectory, table: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Largest violation of the terminal-constraint rows ``which`` per phase ``(B, P)``."""
    B, K, P, rows = traj.batch_size, traj.n_samples, traj.n_phases, ocp.terminal_rows
    out = np.zeros((B, P))
    if not which.any():
        return out
    if ocp.time_invariant:
        xs, ps = traj.x[:, K], np.tile(table[ocp.horizon_layout(0, K).final_row], (B, 1))
    else:
        xs = traj.phase_end.reshape(-1, ocp.nx)
        ps = np.tile(table[ocp.end_row], (xs.shape[0], 1))
    finite = np.isfinite(xs).all(axis=1)
    h = np.full((xs.shape[0], rows.n), np.nan)
    h[finite] = map_rows(ocp.terminal_constraints, xs[finite], ps[finite])
    worst = np.nan_to_num(violation(h[:, which], rows.lb[which], rows.ub[which]).max(axis=1, initial=0.0))
    if ocp.time_invariant:
        out[:, -1] = worst
    else:
        out = worst.reshape(B, P)
    return out


def _stat(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.mean(values)) if values.size else None


def evaluate(ocp: OCP, traj: Trajectory, parameter_values: Any = None) -> dict[str, Any]:
    """Metrics of a set of rollouts, identical for every backend; plain, JSON-serialisable data.

    Parameters
    ----------
    ocp : OCP
        The problem the trajectory was simulated on.
    traj : Trajectory
        From :func:`ocp_toolbox.simulate`.
    parameter_values : array_like, optional
        Parameter table of the costs and constraints; default the one the trajectory was
        simulated with (``traj.parameter_values``, see :func:`ocp_toolbox.simulate`), so a run
        after :meth:`~ocp_toolbox.Solver.set_parameter_values` is priced and checked with the
        parameters it used; else the OCP's own. Pass a table to price a run under another one.

    Returns
    -------
    dict
        ``success_rate`` (see the module docstring for what succeeds) with its parts
        ``finite_rate``, ``bounded_rate``, ``constraints_met_rate`` and the per-rollout
        ``rollout_success``, ``rollout_finite``, ``rollout_bounded``, ``rollout_constraints_met``;
        ``violation_tolerance``; ``cost_mean`` (over successful rollouts; None if none),
        ``cost_std``, ``cost`` (per rollout that ran to the end, None otherwise),
        ``cost_per_phase_mean``,
        ``max_control_violation`` / ``control_violation_count`` (of the requested controls
        against the box), ``max_state_violation`` / ``state_violation_count`` /
        ``state_violation_phase_rate`` (path constraints: the rows of the states on every state
        and phase end, the rows that involve the controls on every state with the control
        requested there; violations are over successful rollouts, failures show in
        ``success_rate``), ``max_terminal_violation`` / ``terminal_violation_count`` (terminal
        constraints where the terminal cost is charged), ``max_soft_violation`` (of the declared
        soft rows, which do not decide success: their price is in the cost),
        ``phase_start_mean`` / ``phase_start_std`` / ``phase_end_mean`` / ``phase_end_std``
        (per state, over the phases of successful rollouts), ``call_time_median`` /
        ``_p95`` / ``_p99`` / ``_max`` / ``_mean`` (seconds), ``statuses`` and
        ``fallback_rate`` (share of calls answered by a fallback or failure rather than a solve).
    """
    B, P = traj.batch_size, traj.n_phases
    ok = traj.success  # ran to the end: finite and bounded
    table = pricing_table(ocp, traj, parameter_values)
    total, per_phase = rollout_costs(ocp, traj, table)
    constraints_met, violations = _constraint_metrics(ocp, traj, table)
    # Success, part by part (see the module docstring); constraints are judged on the samples simulated.
    diverged = traj.diverged if traj.diverged is not None else np.zeros(B, dtype=bool)
    bounded = ~diverged
    finite_rollout = ok | diverged
    success = ok & constraints_met  # ok (ran to the end) is finite and bounded: a diverged rollout is stopped
    starts = traj.phase_start[success].reshape(-1, ocp.nx)
    ends = traj.phase_end[success].reshape(-1, ocp.nx)

    def per_state(values: np.ndarray, fn: Any) -> list[float] | None:
        return [float(v) for v in fn(values, axis=0)] if values.shape[0] else None

    return {
        "controller": traj.controller_name,
        "n_rollouts": int(B),
        "n_phases": int(P),
        "noise_scale": float(traj.noise_scale),
        "seed": traj.seed,
        "success_rate": float(success.mean()),
        "finite_rate": float(finite_rollout.mean()),
        "bounded_rate": float(bounded.mean()),
        "constraints_met_rate": float(constraints_met.mean()),
        "violation_tolerance": VIOLATION_TOLERANCE,
        "rollout_success": [bool(v) for v in success],
        "rollout_finite": [bool(v) for v in finite_rollout],
        "rollout_bounded": [bool(v) for v in bounded],
        "rollout_constraints_met": [bool(v) for v in constraints_met],
        "cost_mean": _stat(total[success]),
        "cost_std": float(np.std(total[success])) if success.any() else None,
        "cost": [float(c) if np.isfinite(c) else None for c in total],
        "cost_per_phase_mean": [_stat(per_phase[success, p]) for p in range(P)],
        **violations,
        "state_names": list(ocp.state_names),
        "phase_start_mean": per_state(starts, np.mean),
        "phase_start_std": per_state(starts, np.std),
        "phase_end_mean": per_state(ends, np.mean),
        "phase_end_std": per_state(ends, np.std),
        **call_time_metrics(traj),
        **_status_metrics(traj),
        "failures": sorted({f for f in traj.failure if f}),
    }


def _constraint_metrics(ocp: OCP, traj: Trajectory, table: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """Which rollouts met every hard constraint, and the violation figures of :func:`evaluate`.

    The control box is judged on what the controller asked for (the applied controls are
    clipped); path constraints on every visited state (after the start) and every pre-reset
    phase end for the rows of the states alone, on every state with the control requested
    there for the rows that involve the controls; terminal constraints where the terminal cost
    is charged. Hard rows decide success; soft rows may be violated at their price (in the
    cost), their worst is reported. The figures are for the rollouts that ran to the end.
    """
    B, N, P = traj.batch_size, traj.phase_length, traj.n_phases
    ok = traj.success[:, None]
    # NaN where not simulated.
    u_viol_all = np.nan_to_num(violation(traj.u_requested, ocp.u_lb, ocp.u_ub), nan=0.0, posinf=0.0).max(axis=-1)
    u_viol = u_viol_all * ok
    h_viol_samples, h_viol_ends = _path_worst(ocp, traj, table, ~ocp.path_rows.soft)
    soft_samples, soft_ends = _path_worst(ocp, traj, table, ocp.path_rows.soft)
    # Each phase end (before the reset), or the rollout's final state for a time-invariant problem (its last block).
    t_viol = _terminal_worst_per_phase(ocp, traj, table, ~ocp.terminal_rows.soft)
    soft_terminal = _terminal_worst_per_phase(ocp, traj, table, ocp.terminal_rows.soft)
    worst = np.maximum(
        np.maximum(h_viol_samples.max(axis=1, initial=0.0), h_viol_ends.max(axis=1, initial=0.0)),
        np.maximum(u_viol_all.max(axis=1, initial=0.0), t_viol.max(axis=1, initial=0.0)),
    )
    # The max_* and count figures are for completed rollouts; a diverged one is counted in success_rate.
    h_viol_samples *= ok
    h_viol_ends *= ok
    t_viol *= ok
    phase_viol = np.maximum(h_viol_samples.reshape(B, P, N).max(axis=2), h_viol_ends)
    completed = np.isfinite(traj.phase_end).all(axis=2) & ok
    return worst <= VIOLATION_TOLERANCE, {
        "max_control_violation": float(u_viol.max(initial=0.0)),
        "control_violation_count": int((u_viol > VIOLATION_TOLERANCE).sum()),
        "max_state_violation": float(max(h_viol_samples.max(initial=0.0), h_viol_ends.max(initial=0.0))),
        "state_violation_count": int((h_viol_samples > VIOLATION_TOLERANCE).sum()),
        "max_terminal_violation": float(t_viol.max(initial=0.0)),
        "terminal_violation_count": int((t_viol > VIOLATION_TOLERANCE).sum()),
        "max_soft_violation": float(
            max(
                (soft_samples * ok).max(initial=0.0),
                (soft_ends * ok).max(initial=0.0),
                (soft_terminal * ok).max(initial=0.0),
            )
        ),
        "state_violation_phase_rate": float((phase_viol[completed] > VIOLATION_TOLERANCE).mean())
        if completed.any()
        else 0.0,
    }


def call_time_metrics(traj: Trajectory) -> dict[str, float | None]:
    """The call-time figures of ``traj``'s controller calls (seconds; ``None`` without a timed call).

    Parameters
    ----------
    traj : Trajectory

    Returns
    -------
    dict
        ``call_time_median``, ``call_time_p95``, ``call_time_p99``, ``call_time_max``, ``call_time_mean``.
    """
    times = traj.call_time[traj.call_time > 0]
    if not times.size:
        return dict.fromkeys(("call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean"))
    return {
        "call_time_median": float(np.percentile(times, 50)),
        "call_time_p95": float(np.percentile(times, 95)),
        "call_time_p99": float(np.percentile(times, 99)),
        "call_time_max": float(times.max()),
        "call_time_mean": float(times.mean()),
    }


def _status_metrics(traj: Trajectory) -> dict[str, Any]:
    """The statuses of the calls, and the share answered by a fallback or failure rather than a solve."""
    statuses = traj.statuses()
    n_calls = sum(statuses.values())
    plain = sum(statuses.get(str(s), 0) for s in (Status.SOLVED, Status.SOLVED_INACCURATE, Status.REAL_TIME_ITERATE))
    return {"statuses": statuses, "fallback_rate": float(1.0 - plain / n_calls) if n_calls else 0.0}
