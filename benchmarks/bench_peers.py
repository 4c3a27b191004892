"""Peer toolboxes side by side: the same problem in do-mpc, rockit, python-control, TinyMPC and CasADi Opti.

Each peer is written as its own documentation teaches (``benchmarks/peers/``, one module per peer,
each naming the part of the documentation it follows), fed from the toolbox's OCP object (its
discrete step, stage and terminal cost functions, control box, parameter table and horizon rule,
so no matrix is typed twice), wrapped as an ``ot.Controller`` and run through this toolbox's closed
loop: ``ot.simulate`` (same starts, same noise draws by seed, controls clipped to the box) and
``ot.evaluate`` (same metrics). Beside them, this toolbox's own backends: ``osqp-mpc`` (OSQP, and
``qp_solver="daqp"``; on the nonlinear cart-pole these are the real-time iteration, and
``osqp-mpc SQP`` runs SQP to convergence at every call), ``ipopt-ms``, ``cvxpy-mpc``, ``lqr``, and
``fbsde`` where a checkpoint ships (the LIPM). Every MPC gets the same horizon.

Problems: ``lipm`` (the paper's LIPM, horizon 60 across the footstep reset; peers without phases
get the per-sample phase data as time-varying parameters: parameter rows, phase-end and reset
flags), ``lq`` (two masses on springs, a force box, time-invariant: the problem TinyMPC and
python-control's MPC example are made for), ``cartpole`` (cart-pole stabilisation, nonlinear).
A peer that cannot express a problem is listed with the reason; one that is not installed, with
the line that installs it.

Time per call: ``ot.simulate`` times each controller call alone (``time.perf_counter`` around
``controller(x, k)``); the timed rollout is one single-row closed loop from the nominal start,
noiseless, garbage collector off; its first call is the warm-up (a cold solve), reported apart and
left out of the median and p99. Cost: ``ot.evaluate``'s cost of each rollout over ``--starts``
starts (the nominal one and draws from the OCP's start distribution), noiseless and with the
problem's noise (the same draws for every controller: rollout ``b`` uses the stream ``(seed, b)``),
each rollout simulated on its own so that every controller sees single states.

Agreement: every exact MPC (the toolbox's exact ones and the peers that solve the problem to
optimality) must reach ``ipopt-ms``'s closed-loop cost on every rollout to 1e-6 relative on the
linear-quadratic problems and 1e-5 on the cart-pole; a row that does not is flagged (and kept).
TinyMPC (ADMM, loose default tolerance, its own terminal cost), the real-time iteration, ``lqr``
(blind to the box) and ``fbsde`` (a learned policy) are reported, not held to it.

Outputs in ``--out`` (default ``bench-peers-out``): ``peers.json`` (every figure; written whole or
not at all) and ``peer_times.png`` (per-call median with a p99 whisker, log scale, one panel per
problem). The table is printed as Markdown. Exit status 1 when an exact MPC disagrees or a
controller errored, after writing what it could.

BLAS threads are set to 1 before numpy is imported unless the environment sets them (as
``bench_rti.py`` does): every controller then runs on one core.

Usage::

    python benchmarks/bench_peers.py [--problems lipm lq cartpole] [--steps N] [--starts 3]
                                     [--peers do-mpc rockit ...] [--out DIR] [--quick]
"""

from __future__ import annotations

import os
import sys

_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in _THREAD_VARS:
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import datetime  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from importlib import metadata  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the peers package beside this script

import peers  # noqa: E402
from peers.base import quiet_stdout  # noqa: E402
from peers.problems import LINEAR_TOL, NONLINEAR_TOL, PROBLEMS, ProblemSpec  # noqa: E402

import ocp_toolbox as ot  # noqa: E402
from ocp_toolbox.lab.files import atomic_file, plain_json  # noqa: E402

REFERENCE = "ipopt-ms"
DEFAULT_OUT = Path("bench-peers-out")


# ---------------------------------------------------------------------- what runs
@dataclass
class Entry:
    """One controller of the comparison: a toolbox backend or a peer."""

    label: str
    source: str  # "toolbox" or "peer"
    how: str
    version: str
    exact: bool
    build: Callable[[], ot.Controller]
    docs: str = ""
    quiet: bool = False  # silence file descriptor 1 around its rollouts (TinyMPC prints at every solve)


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "?"


def toolbox_entries(spec: ProblemSpec, ocp: ot.OCP, notes: list[str]) -> list[Entry]:
    """This toolbox's backends on the problem (those that take it); refusals go to ``notes``.

    Parameters
    ----------
    spec : ProblemSpec
        The problem's horizon and what is exact on it.
    ocp : ot.OCP
        The problem.
    notes : list of str
        Appended: a line per backend not run, saying why.

    Returns
    -------
    list of Entry
    """
    H = spec.horizon
    takes = set(ot.available_solvers(ocp))
    refused = ot.refused_solvers(ocp)
    tb = f"ocp-toolbox {ot.__version__}"
    linear = spec.linear

    def solver(name: str, horizon: int | None = H, **opts: Any) -> Callable[[], ot.Controller]:
        def make() -> ot.Controller:
            kw = {} if horizon is None else {"horizon": horizon}
            s = ot.make_solver(name, ocp, **kw, **opts)
            prepare = getattr(s, "prepare", None)
            if prepare is not None:
                prepare()
            return s.controller()

        return make

    mpc = "condensed QP" if linear else "real-time iteration (one QP a call)"
    candidates = [
        Entry("osqp-mpc", "toolbox", f"{mpc}, OSQP", f"{tb} (osqp {_version('osqp')})", linear, solver("osqp-mpc")),
        Entry(
            "osqp-mpc qp_solver=daqp",
            "toolbox",
            f"{mpc}, DAQP",
            f"{tb} (daqp {_version('daqp')})",
            linear,
            solver("osqp-mpc", qp_solver="daqp"),
        ),
    ]
    if not linear:
        candidates.append(
            Entry(
                "osqp-mpc SQP",
                "toolbox",
                "SQP to kkt_tol at every call (<= 50 QPs), DAQP",
                f"{tb} (daqp {_version('daqp')})",
                True,
                solver("osqp-mpc", qp_solver="daqp", sqp_iterations_per_call=50),
            )
        )
    candidates += [
        Entry(
            REFERENCE,
            "toolbox",
            "multiple shooting, IPOPT, warm",
            f"{tb} (casadi {_version('casadi')})",
            True,
            solver(REFERENCE),
        ),
        Entry(
            "cvxpy-mpc",
            "toolbox",
            "parameterised cvxpy, CLARABEL, direct re-solves",
            f"{tb} (cvxpy {_version('cvxpy')})",
            linear,
            solver("cvxpy-mpc"),
        ),
        Entry("lqr", "toolbox", "finite-horizon Riccati, ignores the box", tb, False, solver("lqr")),
    ]
    if spec.fbsde:
        candidates.append(
            Entry(
                "fbsde",
                "toolbox",
                "learned LSTM policy (pretrained checkpoint)",
                tb,
                False,
                solver("fbsde", horizon=None, pretrained=True),
            )
        )
    else:
        notes.append("fbsde: not run (no pretrained checkpoint ships for this problem; training is not timed here)")
    entries = []
    for e in candidates:
        backend = e.label.split()[0]
        if backend not in ot.available_solvers():
            notes.append(f"{e.label}: not installed here")
        elif backend not in takes:
            notes.append(f"{e.label}: refuses the problem ({refused.get(backend, 'see ot.refused_solvers')})")
        else:
            entries.append(e)
    return entries


def peer_entries(spec: ProblemSpec, ocp: ot.OCP, names: list[str], notes: list[str], versions: dict) -> list[Entry]:
    """The selected peers that are installed and can express the problem; the others go to ``notes``.

    Parameters
    ----------
    spec : ProblemSpec
    ocp : ot.OCP
    names : list of str
        Keys of ``peers.PEER_MODULES``.
    notes : list of str
        Appended: a line per peer not run (not installed: how to install it; cannot express: why).
    versions : dict
        Filled: distribution name -> version of each installed peer.

    Returns
    -------
    list of Entry
    """
    H = spec.horizon
    entries = []
    for name in names:
        module = peers.peer_module(name)
        ok, version = peers.installed(module)
        if not ok:
            line = f"{name}: skipped, not installed here; install with: {module.INSTALL}"
            notes.append(line)
            continue
        versions[module.DIST] = version
        why = peers.cannot_express(module, ocp)
        if why:
            notes.append(f"{name}: cannot express this problem: {why}")
            continue
        for label in peers.variants(module):
            entries.append(
                Entry(
                    label,
                    "peer",
                    peers.how(module, label),
                    f"{module.DIST} {version}",
                    bool(module.EXACT),
                    (lambda lab=label, mod=module: peers.build(mod, ocp, H, lab)),
                    module.DOCS,
                    bool(getattr(module, "PRINTS", False)),
                )
            )
    return entries


# ---------------------------------------------------------------------- running one controller
@dataclass
class Record:
    """What one controller did on one problem (every figure of its row)."""

    label: str
    source: str
    how: str
    version: str
    exact: bool
    docs: str = ""
    setup_s: float | None = None
    first_call_s: float | None = None
    call_median_s: float | None = None
    call_p99_s: float | None = None
    calls_timed: int = 0
    cost_noiseless: list[float | None] = field(default_factory=list)
    cost_noisy: list[float | None] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    statuses: dict[str, int] = field(default_factory=dict)
    u_nominal: list[list[float]] | None = None
    rel_diff: list[float | None] = field(default_factory=list)
    rel_diff_max: float | None = None
    error: str | None = None
    flag: str | None = None

    def costs(self) -> list[float | None]:
        """Noiseless then noisy rollout costs, in rollout order."""
        return list(self.cost_noiseless) + list(self.cost_noisy)


def _mean(values: list[float | None]) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return float(np.mean(values))


def run_entry(entry: Entry, ocp: ot.OCP, spec: ProblemSpec, starts: np.ndarray, steps: int, seed: int) -> Record:
    """Build the controller, run the timed rollout and the cost rollouts, and evaluate them.

    The timed rollout is rollout 0 of the noiseless ones (the nominal start, garbage collector
    off); its first call is the warm-up, left out of the median and p99. Every rollout is one
    ``ot.simulate`` of one start; the noisy ones use ``ot.draw_noise(seed, B, steps, nw)[b]``, the
    draws a batched simulation of the same starts would use.

    Parameters
    ----------
    entry : Entry
    ocp : ot.OCP
    spec : ProblemSpec
    starts : ndarray, shape (B, nx)
        The starts; row 0 the nominal one.
    steps : int
        Samples per rollout (whole blocks of ``ocp.N``).
    seed : int
        Seed of the noise.

    Returns
    -------
    Record
        With ``error`` set when the controller failed to build or raised in a rollout.
    """
    rec = Record(entry.label, entry.source, entry.how, entry.version, entry.exact, entry.docs)
    t0 = time.perf_counter()
    try:
        quiet = quiet_stdout() if entry.quiet else contextlib.nullcontext()
        with quiet:
            ctrl = entry.build()
    except Exception as exc:  # noqa: BLE001 - a peer that fails to build is reported, the run goes on
        rec.error = f"build failed: {type(exc).__name__}: {exc}"
        return rec
    rec.setup_s = time.perf_counter() - t0
    n_phases = steps // ocp.N
    draws = ot.draw_noise(seed, starts.shape[0], steps, ocp.nw)
    failures: list[str] = []
    statuses: Counter[str] = Counter()

    def rollout(b: int, noise_scale: float, timed: bool) -> float | None:
        kw: dict[str, Any] = {}
        if noise_scale > 0:
            kw = {"noise": draws[b : b + 1], "noise_scale": noise_scale}
        quiet = quiet_stdout() if entry.quiet else contextlib.nullcontext()
        with quiet:
            if timed:
                gc.collect()
                gc.disable()
            try:
                traj = ot.simulate(ocp, ctrl, starts[b], n_phases=n_phases, **kw)
            finally:
                gc.enable()
        ev = ot.evaluate(ocp, traj)
        statuses.update(ev["statuses"])
        failures.extend(f for f in traj.failure if f)
        rec.success.append(bool(ev["rollout_success"][0]))
        if timed:
            t = np.asarray(traj.call_time, dtype=float)
            calls = t[1:]
            rec.first_call_s = float(t[0])
            rec.call_median_s = float(np.median(calls)) if calls.size else None
            rec.call_p99_s = float(np.percentile(calls, 99)) if calls.size else None
            rec.calls_timed = int(calls.size)
            rec.u_nominal = np.asarray(traj.u[0], dtype=float).tolist()
        return ev["cost"][0]

    for b in range(starts.shape[0]):
        rec.cost_noiseless.append(rollout(b, 0.0, timed=(b == 0)))
    for b in range(starts.shape[0]):
        rec.cost_noisy.append(rollout(b, spec.noise, timed=False))
    rec.statuses = dict(statuses)
    raised = sorted({f for f in failures if f.startswith("controller raised") or "returned" in f})
    if raised:
        rec.error = "; ".join(raised)
    elif failures:
        rec.flag = "rollout failed: " + "; ".join(sorted(set(failures)))
    return rec


def compare(records: list[Record], tol: float) -> list[str]:
    """Relative cost differences to the reference's, per rollout; flags for exact rows that disagree.

    Parameters
    ----------
    records : list of Record
        Filled in place: ``rel_diff``, ``rel_diff_max``, ``flag``.
    tol : float
        The relative agreement required of exact rows.

    Returns
    -------
    list of str
        One line per exact row that disagrees, failed or answered with an unusable status, and per
        row that errored.
    """
    flags: list[str] = []
    ref = next((r for r in records if r.label == REFERENCE), None)
    ref_costs = ref.costs() if ref is not None and ref.error is None else None
    if ref_costs is None:
        flags.append(f"the reference {REFERENCE} did not run: no agreement check")
    for r in records:
        if r.error is not None:
            flags.append(f"{r.label}: error: {r.error}")
            continue
        if ref_costs is None:
            continue
        diffs = []
        for c, c0 in zip(r.costs(), ref_costs):
            diffs.append(None if c is None or c0 is None else abs(c - c0) / max(abs(c0), 1e-300))
        r.rel_diff = diffs
        known = [d for d in diffs if d is not None]
        r.rel_diff_max = max(known) if known else None
        if r.exact and r is not ref:
            if None in diffs:
                r.flag = r.flag or "a rollout has no cost (failed) where the reference has one, or the reverse"
            elif r.rel_diff_max > tol:
                r.flag = f"DISAGREES: closed-loop cost differs from {REFERENCE}'s by {r.rel_diff_max:.1e} (> {tol:g})"
            bad = {s: n for s, n in r.statuses.items() if s not in ("solved", "solved-inaccurate")}
            if bad and r.flag is None:
                r.flag = f"exact MPC answered {bad}"
        if r.flag is not None and r.exact:
            flags.append(f"{r.label}: {r.flag}")
    return flags


# ---------------------------------------------------------------------- report
def _us(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e6:.0f}" if v >= 1e-4 else f"{v * 1e6:.1f}"


def _cost(v: float | None) -> str:
    return "fail" if v is None else f"{v:.8g}"


def _short_statuses(st: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(st.items(), key=lambda kv: -kv[1])) or "-"


def markdown_table(problem: dict[str, Any]) -> str:
    """The Markdown table of one problem, its notes and flags.

    Parameters
    ----------
    problem : dict
        One entry of ``peers.json``'s ``problems`` (plain data).

    Returns
    -------
    str
    """
    noise = problem["noise"]
    lines = [
        f"### {problem['title']}",
        "",
        f"`{problem['ocp_name']}`: horizon {problem['horizon']} samples for every MPC, {problem['steps']} closed-loop "
        f"steps, {problem['n_starts']} start(s) x noise {{0, {noise:g}}}; reference `{REFERENCE}`, exact MPCs held to "
        f"{problem['tolerance']:g} relative.",
        "",
        "| controller | from | formulation | version | exact | setup s | 1st call ms | median us | p99 us | "
        f"cost, noise 0 | cost, noise {noise:g} | rel. diff vs {REFERENCE} | statuses |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in problem["rows"]:
        if r["error"]:
            lines.append(
                f"| {r['label']} | {r['source']} | {r['how']} | {r['version']} | {'yes' if r['exact'] else 'no'} | "
                f"{'-' if r['setup_s'] is None else format(r['setup_s'], '.2f')} | - | - | - | - | - | - | "
                f"ERROR: {r['error']} |"
            )
            continue
        rel = "-" if r["rel_diff_max"] is None else f"{r['rel_diff_max']:.1e}"
        if r["flag"]:
            rel += " **(flagged)**" if r["exact"] else " (not exact)"
        lines.append(
            f"| {r['label']} | {r['source']} | {r['how']} | {r['version']} | {'yes' if r['exact'] else 'no'} | "
            f"{r['setup_s']:.2f} | {(r['first_call_s'] or 0) * 1e3:.2f} | {_us(r['call_median_s'])} | "
            f"{_us(r['call_p99_s'])} | {_cost(r['cost_noiseless_mean'])} | {_cost(r['cost_noisy_mean'])} | {rel} | "
            f"{_short_statuses(r['statuses'])} |"
        )
    lines.append("")
    for note in problem["notes"]:
        lines.append(f"- {note}")
    for r in problem["rows"]:
        if r["flag"] and not r["exact"]:
            lines.append(f"- {r['label']} (not held to the tolerance): {r['flag']}")
    if problem["flags"]:
        lines.append("")
        lines.append("Flagged:")
        lines.extend(f"- {f}" for f in problem["flags"])
    return "\n".join(lines)


def plot_times(problems: list[dict[str, Any]], path: Path) -> None:
    """``peer_times.png``: per-call median (marker) with a whisker to p99, log scale, one panel per problem.

    Parameters
    ----------
    problems : list of dict
        ``peers.json``'s ``problems`` (plain data).
    path : Path
        Where the PNG goes (written whole or not at all).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [p for p in problems if any(r["call_median_s"] for r in p["rows"])]
    if not panels:
        return
    height = max(3.0, 0.38 * max(len(p["rows"]) for p in panels) + 1.2)
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), height), squeeze=False)
    for ax, p in zip(axes[0], panels):
        rows = [r for r in p["rows"] if r["call_median_s"]]
        y = np.arange(len(rows))[::-1]
        med = np.array([r["call_median_s"] for r in rows]) * 1e6
        p99 = np.array([r["call_p99_s"] for r in rows]) * 1e6
        colors = ["tab:blue" if r["source"] == "toolbox" else "tab:orange" for r in rows]
        ax.errorbar(med, y, xerr=[np.zeros_like(med), p99 - med], fmt="none", ecolor="0.4", capsize=3, lw=1)
        ax.scatter(med, y, c=colors, zorder=3)
        ax.set_yticks(y)
        ax.set_yticklabels([r["label"] for r in rows], fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("time per controller call (us): median, whisker to p99")
        ax.set_title(f"{p['key']}: {p['ocp_name']}, H={p['horizon']}", fontsize=9)
        ax.grid(True, axis="x", which="both", alpha=0.3)
    lo = min(min(r["call_median_s"] for r in p["rows"] if r["call_median_s"]) for p in panels) * 1e6
    hi = max(max(r["call_p99_s"] or 0.0 for r in p["rows"]) for p in panels) * 1e6
    for ax in axes[0]:  # one time axis for every panel, so that the problems compare too
        ax.set_xlim(lo / 2, hi * 2)
    handles = [
        plt.Line2D([], [], marker="o", ls="", color="tab:blue", label="ocp-toolbox"),
        plt.Line2D([], [], marker="o", ls="", color="tab:orange", label="peer"),
    ]
    fig.legend(handles=handles, loc="upper center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    atomic_file(path, lambda fh: fig.savefig(fh, format="png", dpi=120), binary=True)
    plt.close(fig)


# ---------------------------------------------------------------------- output files
def machine_info() -> dict[str, Any]:
    """Where the figures come from: processor, cores, Python, BLAS threads, load."""
    model = ""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as fh:
        for line in fh:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "cpu_model": model or platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "blas_threads": {v: os.environ.get(v) for v in _THREAD_VARS},
        "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


# ---------------------------------------------------------------------- main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "--problems", nargs="+", choices=list(PROBLEMS), default=None, help="problems (default all; --quick: lq)"
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="closed-loop steps per rollout (rounded up to whole blocks of the OCP's N)",
    )
    parser.add_argument("--starts", type=int, default=None, help="starts per noise level (default 3; --quick: 1)")
    parser.add_argument(
        "--peers", nargs="*", choices=list(peers.PEER_MODULES), default=None, help="peers to run (default all)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts and of the noise")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--quick", action="store_true", help="smoke run: the lq problem, one block, one start")
    args = parser.parse_args(argv)
    if args.problems is None:
        args.problems = ["lq"] if args.quick else list(PROBLEMS)
    if args.starts is None:
        args.starts = 1 if args.quick else 3
    if args.starts < 1 or (args.steps is not None and args.steps < 1):
        parser.error("--starts and --steps must be positive")
    if args.peers is None:
        args.peers = list(peers.PEER_MODULES)
    return args


def run_problem(spec: ProblemSpec, args: argparse.Namespace, versions: dict[str, str]) -> dict[str, Any]:
    """Every controller on one problem; returns the problem's part of ``peers.json``.

    Parameters
    ----------
    spec : ProblemSpec
    args : argparse.Namespace
        From :func:`parse_args`.
    versions : dict
        Filled with the versions of the peers found.

    Returns
    -------
    dict
    """
    ocp = spec.build()
    steps = args.steps if args.steps is not None else (spec.quick_steps if args.quick else spec.steps)
    steps = int(math.ceil(steps / ocp.N) * ocp.N)
    tol = LINEAR_TOL if spec.linear else NONLINEAR_TOL
    drawn = ocp.sample_initial_states(args.starts - 1, args.seed)
    starts = np.vstack([ocp.initial_state, ocp.initial_state + spec.start_scale * (drawn - ocp.initial_state)])
    notes: list[str] = []
    entries = toolbox_entries(spec, ocp, notes) + peer_entries(spec, ocp, args.peers, notes, versions)
    records = []
    for e in entries:
        t0 = time.perf_counter()
        rec = run_entry(e, ocp, spec, starts, steps, args.seed)
        what = f"median {_us(rec.call_median_s)} us" if rec.error is None else f"error: {rec.error}"
        print(f"  {spec.key}: {e.label}: {what} ({time.perf_counter() - t0:.1f} s)", flush=True)
        records.append(rec)
    flags = compare(records, tol)
    rows = []
    for r in records:
        row = dict(vars(r))
        row["cost_noiseless_mean"] = _mean(r.cost_noiseless)
        row["cost_noisy_mean"] = _mean(r.cost_noisy)
        rows.append(row)
    return {
        "key": spec.key,
        "title": spec.title,
        "ocp_name": ocp.name,
        "horizon": spec.horizon,
        "steps": steps,
        "n_starts": int(starts.shape[0]),
        "start_scale": spec.start_scale,
        "starts": starts,
        "noise": spec.noise,
        "tolerance": tol,
        "reference": REFERENCE,
        "rows": rows,
        "notes": notes,
        "flags": flags,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the comparison, print the tables, write ``peers.json`` and ``peer_times.png``; 0 when all agree.

    Parameters
    ----------
    argv : list of str, optional
        The command line (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: 1 when an exact MPC disagrees or a controller errored, else 0.
    """
    args = parse_args(argv)
    with warnings.catch_warnings():
        # The peers warn about their own dependencies (casadi's numpy mode, do-mpc's rterm notice, ...).
        warnings.simplefilter("ignore")
        return _run(args, argv)


def _run(args: argparse.Namespace, argv: list[str] | None) -> int:
    t_start = time.perf_counter()
    info = machine_info()
    versions: dict[str, str] = {"ocp-toolbox": ot.__version__, "casadi": _version("casadi")}
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = "python benchmarks/bench_peers.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"peer comparison, {date}: {command.strip()}")
    load = info["load_average_start"]
    print(f"machine: {info['cpu_model']}, {info['cpu_count']} cpus, Python {info['python']}, load average {load}")
    problems = []
    for key in args.problems:
        problems.append(run_problem(PROBLEMS[key], args, versions))
    info["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    info["wall_seconds"] = time.perf_counter() - t_start
    print()
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()))
    for p in problems:
        print()
        print(markdown_table(plain_json(p)))
    flags = [f"{p['key']}: {f}" for p in problems for f in p["flags"]]
    data = {
        "benchmark": "bench_peers",
        "date": date,
        "command": command.strip(),
        "machine": info,
        "arguments": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "versions": versions,
        "problems": problems,
        "flags": flags,
        "ok": not flags,
    }
    out = Path(args.out)
    atomic_file(out / "peers.json", lambda fh: json.dump(plain_json(data), fh, indent=1, allow_nan=False))
    try:
        plot_times(plain_json(problems), out / "peer_times.png")
    except Exception as exc:  # noqa: BLE001 - the figure is secondary; its failure is reported, not fatal
        flags.append(f"figure not written: {type(exc).__name__}: {exc}")
    print()
    print(f"wrote {out / 'peers.json'} and {out / 'peer_times.png'} (total {info['wall_seconds']:.0f} s)")
    if flags:
        print(f"flagged ({len(flags)}):")
        for f in flags:
            print(f"  - {f}")
        return 1
    print("every exact MPC agrees with ipopt-ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
