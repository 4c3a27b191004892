"""The paper's figure types for any problem (matplotlib's object API: no display needed).

Each function returns a titled :class:`matplotlib.figure.Figure`; save it with
``fig.savefig(path)``. Axis labels and units come from the OCP (``state_names``,
``state_units``, ``control_names``, ``control_units``); control bounds from its box
(``u_lb``, ``u_ub``), state bounds from path constraints that bound a state directly.
Every function takes the closed-loop rollouts of :func:`ocp_toolbox.simulate` (a
:class:`~ocp_toolbox.Trajectory`) or an open-loop plan of ``solver.solve(x0)`` (a
:class:`~ocp_toolbox.Solution`, one plan or a batch); those that compare several take a
dict ``label -> run``. States are chosen with ``states=`` everywhere (one index or several).

- :func:`phase_map` — start/end map of states over phases ("S"/"E" pairs, the paper's Fig. 2);
- :func:`phase_timeline` — states and controls over time in the problem's frame (Fig. 4, top);
- :func:`world_path` — the path of two position states in the world frame (Fig. 4);
- :func:`constraint_band` — states against their bounds, min/max band over phases (Fig. 5);
- :func:`call_time_distribution` — compute time per control call of several controllers (Fig. 6).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from ..contract.solution import Solution
from ..errors import InvalidInputError
from ..model.problem import OCP
from .simulation import Trajectory

__all__ = ["phase_map", "phase_timeline", "world_path", "constraint_band", "call_time_distribution"]

Run = Trajectory | Solution


@dataclass
class _Series:
    """A Trajectory or a Solution in one shape: ``B`` rollouts (or plans) of ``T`` samples."""

    x: np.ndarray  # (B, T + 1, nx), problem frame, after the reset where a phase starts
    u: np.ndarray  # (B, T, nu)
    ok: np.ndarray  # (B,) usable rows
    dt: float
    phase_starts: np.ndarray  # sample indices in [0, T) where a phase starts
    complete: list[int]  # starts of the phases that lie wholly inside [0, T]
    phase_start: np.ndarray  # (B, len(complete), nx): each complete phase's first state
    phase_end: np.ndarray  # (B, len(complete), nx): each complete phase's end, before the reset
    offset: np.ndarray  # (B, T + 1, nx): world = x + offset (frame origins accumulated over resets)
    title: str  # what the run is, for default titles


def _series(ocp: OCP, run: Run) -> _Series:
    if isinstance(run, Trajectory):
        N, P = run.phase_length, run.n_phases
        phase = np.minimum(np.arange(run.x.shape[1]) // N, run.frame_offset.shape[1] - 1)
        name = run.controller_name or "closed loop"
        return _Series(
            x=run.x,
            u=run.u,
            ok=np.asarray(run.success, dtype=bool),
            dt=run.dt,
            phase_starts=np.arange(P) * N,
            complete=list(np.arange(P) * N),
            phase_start=run.phase_start,
            phase_end=run.phase_end,
            offset=run.frame_offset[:, phase],
            title=f"{ocp.name}: {name}, {run.batch_size} rollout(s) x {P} phase(s), noise {run.noise_scale:g}",
        )
    if isinstance(run, Solution):
        return _plan_series(ocp, run)
    raise InvalidInputError(
        f"expected an ocp_toolbox.Trajectory (from ot.simulate) or a Solution (from solver.solve); "
        f"got {type(run).__name__}."
    )


def _plan_series(ocp: OCP, sol: Solution) -> _Series:
    """A plan's phases and frames, rebuilt with the OCP's model (a plan stores the states after each reset)."""
    x, u = np.asarray(sol.x, dtype=float), np.asarray(sol.u, dtype=float)
    single = x.ndim == 2
    if single:
        x, u = x[None], u[None]
    B, T = u.shape[0], u.shape[1]
    N, s = ocp.N, int(sol.start_sample)
    starts = np.array([j for j in range(T) if (s + j) % N == 0], dtype=int)
    # x[j] is after the reset where a phase starts at j: the state before it is the model's step from x[j-1].
    before = {}
    for j in [j for j in range(1, T + 1) if (s + j) % N == 0]:
        row = ocp.sample_row(s + j - 1)  # the step from x[j-1]
        before[j] = x[:, T] if j == T else np.stack([_step(ocp, x[b, j - 1], u[b, j - 1], row) for b in range(B)])
    offset = np.zeros_like(x)
    for j in sorted(before):
        if j < T:
            offset[:, j:] += before[j] - x[:, j]
    complete = [j for j in starts if j + N <= T]
    phase_end = np.stack([before[j + N] for j in complete], axis=1) if complete else np.zeros((B, 0, ocp.nx))
    ok = np.atleast_1d(np.asarray(sol.success, dtype=bool)) & np.isfinite(x).all(axis=(1, 2))
    status = sol.status if single else ", ".join(sorted({str(st) for st in sol.status}))
    finite_cost = single and sol.cost is not None and np.isfinite(np.asarray(sol.cost, dtype=float)).all()
    cost = f", cost {float(sol.cost):.4g}" if finite_cost else ""
    return _Series(
        x=x,
        u=u,
        ok=ok,
        dt=ocp.dt,
        phase_starts=starts,
        complete=complete,
        phase_start=x[:, complete, :],
        phase_end=phase_end,
        offset=offset,
        title=f"{ocp.name}: plan of {T} samples ({status}{cost})",
    )


def _step(ocp: OCP, x: np.ndarray, u: np.ndarray, row: int) -> np.ndarray:
    return np.asarray(ocp.step(x, u, ocp.parameter_values[row]), dtype=float).reshape(-1)


def _as_dict(runs: Run | Mapping[str, Run]) -> dict[str, Run]:
    return dict(runs) if isinstance(runs, Mapping) else {"": runs}


def _indices(ocp: OCP, value: int | Sequence[int] | None, n: int, what: str) -> list[int]:
    out = list(range(n)) if value is None else [value] if np.isscalar(value) else list(value)
    bad = [i for i in out if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n]
    if bad or not out:
        names = ocp.state_names if what == "states" else ocp.control_names
        raise InvalidInputError(
            f"{what} must be indices into {', '.join(f'{i}: {m}' for i, m in enumerate(names))}; got {value!r}."
        )
    return [int(i) for i in out]


def _label(ocp: OCP, i: int, control: bool = False) -> str:
    names, units = (ocp.control_names, ocp.control_units) if control else (ocp.state_names, ocp.state_units)
    return f"{names[i]} [{units[i]}]" if units[i] else names[i]


def _shared_name(names: Sequence[str], fallback: str) -> str:
    """The words two names share at their start ("CoM x", "CoM y" -> "CoM"), else ``fallback``."""
    prefix = ""
    for chars in zip(*names):
        if len(set(chars)) > 1:
            break
        prefix += chars[0]
    shared = prefix[: prefix.rfind(" ")].strip() if " " in prefix else ""
    return shared or fallback


def _state_bounds(ocp: OCP, i: int) -> tuple[float, float]:
    """Bounds on state ``i`` from path constraints that are that state itself (``h_j(x) = x_i``), else infinite."""
    import casadi as ca

    lb, ub = -np.inf, np.inf
    unit = np.eye(ocp.nx)[i]
    for j in range(ocp.nh):
        h = ocp.path_expr[j]
        jac = ca.jacobian(h, ocp.x)
        if ca.depends_on(h, ocp.p) or ca.depends_on(jac, ocp.x):  # not linear in the state alone
            continue
        jac = ca.evalf(jac)  # constant: no state, no parameter in it
        at_zero = float(ca.evalf(ca.substitute(h, ocp.x, ca.DM.zeros(ocp.nx))))
        if np.allclose(np.asarray(jac).reshape(-1), unit) and at_zero == 0.0:
            lb, ub = max(lb, float(ocp.h_lb[j])), min(ub, float(ocp.h_ub[j]))
    return lb, ub


def phase_map(
    ocp: OCP,
    runs: Run | Mapping[str, Run],
    states: int | Sequence[int] = 0,
    nominal: float | Sequence[float] | None = None,
    max_pairs: int = 64,
    title: str | None = None,
) -> Figure:
    """Start ("S") to end ("E") value of states over phases: one column per run, one row per state.

    Parameters
    ----------
    ocp : OCP
    runs : Trajectory, Solution, or dict of label -> either
        A Solution contributes the phases that lie wholly inside its plan.
    states : int or sequence of int
        Indices of the states (default 0).
    nominal : float or sequence of float, optional
        Values of the dashed nominal lines, per state (default ``ocp.initial_state[states]``).
    max_pairs : int
        At most this many (rollout, phase) pairs are drawn per panel (the paper shows 64).
    title : str, optional
        Figure title (default: which states, and the problem).
    """
    sets = {label: _series(ocp, run) for label, run in _as_dict(runs).items()}
    rows = _indices(ocp, states, ocp.nx, "states")
    if nominal is None:
        levels = [float(ocp.initial_state[i]) for i in rows]
    else:
        levels = [float(v) for v in np.broadcast_to(np.asarray(nominal, dtype=float), (len(rows),))]
    fig = Figure(figsize=(4.2 * len(sets), 4.0 * len(rows)), layout="constrained")
    grid = fig.subplots(len(rows), len(sets), sharey="row", squeeze=False)
    for r, (state, level) in enumerate(zip(rows, levels)):
        for ax, (label, series) in zip(grid[r], sets.items()):
            ok = series.ok
            s = series.phase_start[ok][:, :, state].reshape(-1)
            e = series.phase_end[ok][:, :, state].reshape(-1)
            keep = np.isfinite(s) & np.isfinite(e)
            s, e = s[keep][:max_pairs], e[keep][:max_pairs]
            for a, b in zip(s, e):
                ax.plot([0, 1], [a, b], color="tab:blue", alpha=0.5, lw=1)
            ax.scatter(np.zeros_like(s), s, s=8, color="tab:blue")
            ax.scatter(np.ones_like(e), e, s=8, color="tab:orange")
            ax.axhline(level, ls="--", lw=2.5, color="k", label="nominal")
            ax.set_xticks([0, 1], ["S", "E"])
            ax.set_xlim(-0.2, 1.2)
            spread = f"end std {np.std(e):.3g}" if e.size else "no completed phase"
            ax.set_title(f"{label} ({len(s)} pairs, {spread})".strip())
        grid[r, 0].set_ylabel(_label(ocp, state))
        grid[r, 0].legend(loc="best")
    names = ", ".join(ocp.state_names[i] for i in rows)
    fig.suptitle(title or f"{ocp.name}: {names} at the start (S) and end (E) of each phase")
    return fig


def phase_timeline(
    ocp: OCP,
    run: Run,
    states: int | Sequence[int] | None = None,
    controls: int | Sequence[int] | None = None,
    rollouts: Sequence[int] = (0,),
    title: str | None = None,
) -> Figure:
    """States and controls against time in the problem's frame, phase starts marked, bounds dashed.

    Parameters
    ----------
    ocp : OCP
    run : Trajectory or Solution
    states, controls : int or sequence of int, optional
        Which to draw, one panel each (default: all). The control box (``ocp.u_lb``, ``ocp.u_ub``) and
        the bounds of path constraints that bound a state directly are drawn dashed.
    rollouts : sequence of int
        Rows of a batch to draw (rollouts of a Trajectory, plans of a batched Solution).
    title : str, optional
        Title (default: the problem and what the run is).
    """
    series = _series(ocp, run)
    xs = _indices(ocp, states, ocp.nx, "states")
    us = _indices(ocp, controls, ocp.nu, "controls") if ocp.nu else []
    rows = len(xs) + len(us)
    fig = Figure(figsize=(9, 2.2 * rows), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    t = np.arange(series.x.shape[1]) * series.dt
    for ax, i in zip(axes, xs):
        for b in rollouts:
            ax.plot(t, series.x[b, :, i], lw=1)
        for bound in _state_bounds(ocp, i):
            if np.isfinite(bound):
                ax.axhline(bound, ls="--", color="k", lw=1)
        ax.set_ylabel(_label(ocp, i))
    for ax, i in zip(axes[len(xs) :], us):
        for b in rollouts:
            ax.step(t[:-1], series.u[b, :, i], where="post", lw=1)
        for bound in (ocp.u_lb[i], ocp.u_ub[i]):
            if np.isfinite(bound):
                ax.axhline(bound, ls="--", color="k", lw=1)
        ax.set_ylabel(_label(ocp, i, control=True))
    for ax in axes:
        for start in series.phase_starts[series.phase_starts > 0]:
            ax.axvline(start * series.dt, color="0.85", lw=0.8, zorder=0)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(title or series.title)
    return fig


def world_path(
    ocp: OCP,
    run: Run,
    position: tuple[int, int] = (0, 1),
    controls: tuple[int, int] | None = None,
    footprint: tuple[float, float, float, float] | None = None,
    rollouts: Sequence[int] = (0,),
    title: str | None = None,
) -> Figure:
    """Path of two position states in the world frame (frame origins moved by the resets), one box per phase.

    The world frame is the problem's frame moved by the offsets the resets accumulate
    (:meth:`~ocp_toolbox.Trajectory.world_states`): for the LIPM, the footsteps' positions.

    Parameters
    ----------
    ocp : OCP
    run : Trajectory or Solution
        For a Solution the frames are rebuilt from the plan with the OCP's model.
    position : (int, int)
        The two states drawn against each other.
    controls : (int, int), optional
        Two controls that are points in the same plane and frame as ``position`` (e.g. a
        centre of pressure): drawn as dots in the world frame, and their box
        ``ocp.u_lb .. ocp.u_ub`` drawn at each phase's frame origin. Default: none.
    footprint : (x_min, x_max, y_min, y_max), optional
        The box drawn at each frame origin, relative to it (default: the box of ``controls``
        where finite; none without ``controls``).
    rollouts : sequence of int
    title : str, optional
        Title (default: the problem and what the run is).
    """
    series = _series(ocp, run)
    i, j = _indices(ocp, position, ocp.nx, "states")
    if controls is not None:
        ci, cj = _indices(ocp, controls, ocp.nu, "controls")
        box = (ocp.u_lb[ci], ocp.u_ub[ci], ocp.u_lb[cj], ocp.u_ub[cj])
        if footprint is None and np.isfinite(box).all():
            footprint = tuple(float(v) for v in box)
    fig = Figure(figsize=(6, 6), layout="constrained")
    ax = fig.subplots()
    world = series.x + series.offset
    path_label = _shared_name([ocp.state_names[i], ocp.state_names[j]], "path")
    for b in rollouts:
        ax.plot(world[b, :, i], world[b, :, j], lw=1.2, label=f"rollout {b}" if len(rollouts) > 1 else path_label)
        if footprint is not None:
            for start in series.phase_starts:
                if not np.isfinite(series.x[b, start, i]):
                    break
                cx, cy = series.offset[b, start, i], series.offset[b, start, j]
                x0, x1, y0, y1 = footprint
                ax.add_patch(Rectangle((cx + x0, cy + y0), x1 - x0, y1 - y0, fill=False, color="tab:gray"))
        if controls is not None:
            points = series.u[b][:, [ci, cj]] + series.offset[b, :-1][:, [i, j]]
            label = _shared_name([ocp.control_names[ci], ocp.control_names[cj]], "controls")
            ax.plot(points[:, 0], points[:, 1], ".", ms=2, color="tab:red", label=label if b == rollouts[0] else None)
    ax.set_aspect("equal")
    ax.set_xlabel(f"world {_label(ocp, i)}")
    ax.set_ylabel(f"world {_label(ocp, j)}")
    ax.legend(loc="upper left")
    ax.set_title(title or series.title)
    return fig


def constraint_band(
    ocp: OCP,
    runs: Run | Mapping[str, Run],
    states: int | Sequence[int] | None = None,
    bound: float | None = None,
    samples: int = 3,
    title: str | None = None,
) -> Figure:
    """States over the phase, every phase of every rollout overlaid: min/max band, a few samples, the bounds dashed.

    A state's bounds are those of the path constraints that are the state itself (``h_j(x) = x_i``),
    the constraints a reader can check by eye on the plot.

    Parameters
    ----------
    ocp : OCP
    runs : Trajectory, Solution, or dict of label -> either
        What :func:`phase_map` takes, drawn one colour per run.
    states : int or sequence of int, optional
        One panel per state (default: the states a path constraint bounds directly, else state 0).
    bound : float, optional
        A value drawn dashed instead of the state's path-constraint bounds.
    samples : int
        Phases drawn as lines per run.
    title : str, optional
        Title (default: which states, and the problem).
    """
    sets = {label: _series(ocp, run) for label, run in _as_dict(runs).items()}
    if states is None:
        states = [i for i in range(ocp.nx) if np.isfinite(_state_bounds(ocp, i)).any()] or 0
    rows = _indices(ocp, states, ocp.nx, "states")
    fig = Figure(figsize=(7, 4 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    N = ocp.N
    t = np.arange(N + 1) * ocp.dt
    colors = ["tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for ax, state in zip(axes, rows):
        for (label, series), color in zip(sets.items(), colors):
            ok = series.ok
            if not series.complete:
                continue
            inner = np.stack([series.x[ok, j : j + N, state] for j in series.complete], axis=1)
            ends = series.phase_end[ok][:, :, state][..., None]
            phases = np.concatenate([inner, ends], axis=2).reshape(-1, N + 1)
            phases = phases[np.isfinite(phases).all(axis=1)]
            if not phases.size:
                continue
            ax.fill_between(t, phases.min(axis=0), phases.max(axis=0), color=color, alpha=0.25, lw=0)
            for row in phases[:: max(1, len(phases) // samples)][:samples]:
                ax.plot(t, row, color=color, lw=1)
            ax.plot([], [], color=color, label=f"{label} ({len(phases)} phases)".strip())
        levels = [bound] if bound is not None else [v for v in _state_bounds(ocp, state) if np.isfinite(v)]
        for k, level in enumerate(levels):
            ax.axhline(level, ls="--", color="k", lw=1.5, label="constraint" if k == 0 else None)
        ax.set_ylabel(_label(ocp, state))
        ax.legend(loc="best")
    axes[-1].set_xlabel("time in phase [s]")
    names = ", ".join(ocp.state_names[i] for i in rows)
    axes[0].set_title(title or f"{ocp.name}: {names} over each phase (band: min to max over phases)")
    return fig


def call_time_distribution(
    times: Mapping[str, np.ndarray], budget: float | None = None, title: str | None = None
) -> Figure:
    """Distribution of the compute time per control call, one box per controller (log scale, microseconds).

    Parameters
    ----------
    times : dict of label -> array of seconds
        E.g. ``traj.call_time`` per controller.
    budget : float, optional
        Seconds (e.g. the sample time), drawn as a dashed line.
    title : str, optional
        Title (default "Time per control call").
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
    ax.set_title(title or "Time per control call")
    return fig
