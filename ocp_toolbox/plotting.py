"""The paper's figure types for any set of rollouts (matplotlib's object API: no display needed).

Each function returns a :class:`matplotlib.figure.Figure`; save it with ``fig.savefig(path)``.
Labels and units come from the OCP's state and control names.

- :func:`phase_map` — start/end map of one state over phases ("S"/"E" pairs, the paper's Fig. 2);
- :func:`phase_timeline` — states and controls over phases in the problem's frame (Fig. 4, top);
- :func:`world_path` — the path in the world frame with the footprints (Fig. 4);
- :func:`constraint_band` — a state against its bound, min/max band over rollouts (Fig. 5);
- :func:`call_time_distribution` — compute time per control call of several controllers (Fig. 6).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from .problem import OCP
from .simulation import Trajectory

__all__ = ["phase_map", "phase_timeline", "world_path", "constraint_band", "call_time_distribution"]


def _label(ocp: OCP, i: int, control: bool = False) -> str:
    names, units = (ocp.control_names, ocp.control_units) if control else (ocp.state_names, ocp.state_units)
    return f"{names[i]} [{units[i]}]" if units[i] else names[i]


def _as_dict(trajs: Trajectory | Mapping[str, Trajectory]) -> dict[str, Trajectory]:
    return {"": trajs} if isinstance(trajs, Trajectory) else dict(trajs)


def phase_map(
    ocp: OCP,
    trajs: Trajectory | Mapping[str, Trajectory],
    state: int = 2,
    nominal: float | None = None,
    max_pairs: int = 64,
) -> Figure:
    """Start ("S") to end ("E") value of one state over phases, one panel per trajectory set.

    Parameters
    ----------
    ocp : OCP
    trajs : Trajectory or dict of label -> Trajectory
    state : int
        Index of the state (default 2: the LIPM's x velocity).
    nominal : float, optional
        Value of the dashed nominal line (default ``ocp.initial_state[state]``).
    max_pairs : int
        At most this many (rollout, phase) pairs are drawn per panel (the paper shows 64).
    """
    sets = _as_dict(trajs)
    nominal = float(ocp.initial_state[state]) if nominal is None else nominal
    fig = Figure(figsize=(4.2 * len(sets), 4.0), layout="constrained")
    axes = fig.subplots(1, len(sets), sharey=True, squeeze=False)[0]
    for ax, (label, traj) in zip(axes, sets.items()):
        ok = traj.success
        s = traj.phase_start[ok, :, state].reshape(-1)
        e = traj.phase_end[ok, :, state].reshape(-1)
        keep = np.isfinite(s) & np.isfinite(e)
        s, e = s[keep][:max_pairs], e[keep][:max_pairs]
        for a, b in zip(s, e):
            ax.plot([0, 1], [a, b], color="tab:blue", alpha=0.5, lw=1)
        ax.scatter(np.zeros_like(s), s, s=8, color="tab:blue")
        ax.scatter(np.ones_like(e), e, s=8, color="tab:orange")
        ax.axhline(nominal, ls="--", lw=2.5, color="k", label="nominal")
        ax.set_xticks([0, 1], ["S", "E"])
        ax.set_xlim(-0.2, 1.2)
        spread = f"end std {np.std(e):.3g}" if e.size else "no completed phase"
        ax.set_title(f"{label} ({len(s)} pairs, {spread})".strip())
    axes[0].set_ylabel(_label(ocp, state))
    axes[0].legend(loc="best")
    return fig


def phase_timeline(
    ocp: OCP,
    traj: Trajectory,
    states: Sequence[int] = (0, 2),
    controls: Sequence[int] = (0,),
    rollouts: Sequence[int] = (0,),
    title: str = "",
) -> Figure:
    """States and controls against time in the problem's frame, phase boundaries marked, control box dashed."""
    rows = len(states) + len(controls)
    fig = Figure(figsize=(9, 2.2 * rows), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    t = np.arange(traj.x.shape[1]) * traj.dt
    for ax, i in zip(axes, states):
        for b in rollouts:
            ax.plot(t, traj.x[b, :, i], lw=1)
        ax.set_ylabel(_label(ocp, i))
    for ax, i in zip(axes[len(states) :], controls):
        for b in rollouts:
            ax.step(t[:-1], traj.u[b, :, i], where="post", lw=1)
        for bound in (ocp.u_lb[i], ocp.u_ub[i]):
            if np.isfinite(bound):
                ax.axhline(bound, ls="--", color="k", lw=1)
        ax.set_ylabel(_label(ocp, i, control=True))
    for ax in axes:
        for p in range(1, traj.n_phases):
            ax.axvline(p * traj.phase_length * traj.dt, color="0.85", lw=0.8, zorder=0)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    return fig


def world_path(
    ocp: OCP,
    traj: Trajectory,
    position: tuple[int, int] = (0, 1),
    footprint: tuple[float, float] | None = None,
    rollouts: Sequence[int] = (0,),
    title: str = "",
) -> Figure:
    """Path of two position states in the world frame with a footprint at each phase's frame origin.

    ``footprint`` is the (length, width) of the drawn foot; by default twice the control box
    half-widths when finite (for the LIPM: the CoP box is the foot).
    """
    if footprint is None:
        half = np.where(np.isfinite(ocp.u_ub[:2]), ocp.u_ub[:2], 0.075) if ocp.nu >= 2 else np.array([0.075] * 2)
        footprint = (2 * float(half[0]), 2 * float(half[1]))
    i, j = position
    fig = Figure(figsize=(6, 6), layout="constrained")
    ax = fig.subplots()
    world = traj.world_states()
    for b in rollouts:
        ax.plot(world[b, :, i], world[b, :, j], lw=1.2, label=f"rollout {b}" if len(rollouts) > 1 else "CoM")
        for p in range(traj.n_phases):
            cx, cy = traj.frame_offset[b, p, i], traj.frame_offset[b, p, j]
            if not np.isfinite(traj.phase_start[b, p, i]):
                break
            ax.add_patch(
                Rectangle(
                    (cx - footprint[0] / 2, cy - footprint[1] / 2),
                    footprint[0],
                    footprint[1],
                    fill=False,
                    color="tab:gray",
                )
            )
        if ocp.nu >= 2:
            cop = traj.u[b] + traj.frame_offset[b, np.arange(traj.n_samples) // traj.phase_length][:, [i, j]]
            ax.plot(cop[:, 0], cop[:, 1], ".", ms=2, color="tab:red", label="CoP" if b == rollouts[0] else None)
    ax.set_aspect("equal")
    ax.set_xlabel(f"world {_label(ocp, i)}")
    ax.set_ylabel(f"world {_label(ocp, j)}")
    ax.legend(loc="upper left")
    if title:
        ax.set_title(title)
    return fig


def constraint_band(
    ocp: OCP,
    trajs: Trajectory | Mapping[str, Trajectory],
    state: int = 2,
    bound: float | None = None,
    samples: int = 3,
) -> Figure:
    """One state over the phase, every phase of every rollout overlaid: min/max band and a few samples.

    ``bound`` (default the path-constraint lower bound on that state, if any) is drawn dashed.
    """
    sets = _as_dict(trajs)
    if bound is None and ocp.nh:
        bound = float(ocp.h_lb[0]) if np.isfinite(ocp.h_lb[0]) else None
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    N = ocp.N
    t = np.arange(N + 1) * ocp.dt
    colors = ["tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for (label, traj), color in zip(sets.items(), colors):
        ok = traj.success
        inner = traj.x[ok, : traj.n_samples, state].reshape(-1, traj.n_phases, N)
        ends = traj.phase_end[ok, :, state][..., None]
        phases = np.concatenate([inner, ends], axis=2).reshape(-1, N + 1)
        phases = phases[np.isfinite(phases).all(axis=1)]
        if not phases.size:
            continue
        ax.fill_between(t, phases.min(axis=0), phases.max(axis=0), color=color, alpha=0.25, lw=0)
        for row in phases[:: max(1, len(phases) // samples)][:samples]:
            ax.plot(t, row, color=color, lw=1)
        ax.plot([], [], color=color, label=f"{label} ({len(phases)} phases)".strip())
    if bound is not None:
        ax.axhline(bound, ls="--", color="k", lw=1.5, label="constraint")
    ax.set_xlabel("time in phase [s]")
    ax.set_ylabel(_label(ocp, state))
    ax.legend(loc="best")
    return fig


def call_time_distribution(times: Mapping[str, np.ndarray], budget: float | None = None) -> Figure:
    """Distribution of the compute time per control call, one box per controller (log scale, microseconds).

    ``budget`` (seconds, e.g. the sample time) is drawn as a dashed line.
    """
    labels = list(times)
    data = [np.asarray(times[k], dtype=float) * 1e6 for k in labels]
    fig = Figure(figsize=(1.8 * len(labels) + 3, 4), layout="constrained")
    ax = fig.subplots()
    ax.boxplot(data, showfliers=True)
    ax.set_xticks(np.arange(1, len(labels) + 1), labels, rotation=20)
    ax.set_yscale("log")
    ax.set_ylabel("time per control call [us]")
    for x, d in enumerate(data, start=1):
        if d.size:
            ax.annotate(f"median {np.median(d):.3g}", (x, np.median(d)), xytext=(6, 0), textcoords="offset points")
    if budget is not None:
        ax.axhline(budget * 1e6, ls="--", color="k", label=f"sample time {budget * 1e3:g} ms")
        ax.legend(loc="best")
    return fig
