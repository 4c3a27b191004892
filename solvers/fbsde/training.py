"""One training run of the FBSDE policy: the network's start, the policy phase and the value fit.

:func:`train_policy` is what :meth:`FBSDESolver.train` runs once the options are checked:
it builds (or copies) the network, on a first training calibrates its normalisation and
starts the affine skip at the Riccati or time-varying LQR feedback (:func:`skip_start`), trains
the policy (:func:`~solvers.fbsde.learner.train_network`) and fits ``V(x0)``
(:func:`~solvers.fbsde.learner.fit_value`), all under the requested torch thread count. The
algorithms themselves are in :mod:`solvers.fbsde.learner` and :mod:`solvers.fbsde.calibration`.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ocp_toolbox.errors import ProblemDefinitionError, UnsupportedProblemError
from ocp_toolbox.lq.riccati import LQApproximation
from ocp_toolbox.lq.tables import quadratic_cost_data
from ocp_toolbox.lq.tvlqr import trajectory_lqr
from ocp_toolbox.model.problem import OCP
from ocp_toolbox.progress import ProgressOption

from .calibration import calibrate, choose_relaxation, riccati_skip
from .learner import AutoBudget, fit_value, train_network
from .model import TORCH_DTYPES, TorchProblem, constant_control_matrix
from .network import FBSDENetwork
from .options import FBSDEOptions
from .reference import nominal_plan
from .report import make_reference, reference_ratio, training_report

__all__ = ["TrainingRun", "SkipStart", "NetworkKind", "PHASED", "train_policy", "skip_start"]

logger = logging.getLogger("ocp_toolbox")

_WHO = "fbsde"


@dataclass
class TrainingRun:
    """What one call of :func:`train_policy` produced.

    Attributes
    ----------
    network : FBSDENetwork
        The trained network (float64, on the CPU).
    history : dict of str to list of float
        As :func:`~solvers.fbsde.learner.train_network` returns it.
    info : dict
        Training information for the checkpoint: this run's ``iterations``, ``seed``, wall and
        CPU time, device, dtype, torch threads, final batch cost and penalty weight, and the
        value fit's figures.
    """

    network: FBSDENetwork
    history: dict[str, list[float]]
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class SkipStart:
    """The affine law the skip starts at: ``u_k = K[k] x + k[k]`` through the control maps ``M[k]``.

    Attributes
    ----------
    K, k : ndarray
        ``(N, nu, nx)`` and ``(N, nu)``.
    M : ndarray, shape (nu, nx) or (N, nu, nx)
        ``-1/2 R^{-1} G^T``: constant, or per sample at the trajectory the law was computed about.
    kind : str
        ``"riccati"`` or ``"tvlqr"``.
    note : str
        Where it came from (for the training information).
    """

    K: np.ndarray
    k: np.ndarray
    M: np.ndarray
    kind: str
    note: str


def _riccati(ocp: OCP, opts: FBSDEOptions, control: tuple[Any, bool], planner: Any = None) -> SkipStart:
    """The exact one-phase Riccati feedback, or :class:`UnsupportedProblemError` saying which condition fails."""
    fun, constant = control
    if not constant:
        raise UnsupportedProblemError("it needs a constant control matrix G (the control map depends on x)")
    if not ocp.is_linear():
        raise UnsupportedProblemError("it needs affine dynamics and reset")
    quadratic_cost_data(ocp, _WHO)  # convex quadratic costs (cached on the OCP)
    K, kff, _ = LQApproximation(ocp, who=_WHO).backward_pass(0, ocp.N)
    return SkipStart(K, kff, constant_control_matrix(ocp, fun, constant), "riccati", "one-phase Riccati feedback")


def _tvlqr(ocp: OCP, opts: FBSDEOptions, control: tuple[Any, bool], planner: Any = None) -> SkipStart:
    """The time-varying LQR about the reference solver's plan from the nominal start."""
    sol = nominal_plan(ocp, opts, planner)
    law = trajectory_lqr(ocp, sol.x, sol.u, feedforward="plan", who=_WHO)  # the plan is optimal with the box
    fun, constant = control
    if constant:
        M = constant_control_matrix(ocp, fun, constant)
    else:
        # The control map at the plan's states: the skip reproduces the law exactly along the plan.
        M = np.stack([np.array(fun(x), dtype=float).reshape(ocp.nu, ocp.nx) for x in sol.x[: ocp.N]])
    note = (
        f"time-varying LQR about the {opts.report.reference_solver} plan from the nominal start (cost {sol.cost:.6g})"
    )
    return SkipStart(law.K, law.k, M, "tvlqr", note)


def skip_start(ocp: OCP, opts: FBSDEOptions, control: tuple[Any, bool], planner: Any = None) -> SkipStart | None:
    """The law the affine skip starts at (:func:`~solvers.fbsde.calibration.riccati_skip`), or ``None`` for zero.

    ``skip_init="riccati"`` needs an exactly linear-quadratic problem with a constant control
    map; ``"tvlqr"`` a usable plan of ``reference_solver`` from the nominal start; ``"auto"``
    takes the first of the two that applies, else zero, and logs why. On a linear-quadratic
    problem the two laws coincide (tested), the Riccati one needs no solve.

    Parameters
    ----------
    ocp : OCP
    opts : FBSDEOptions
    control : tuple
        ``(M_fun, constant)`` of :func:`~solvers.fbsde.model.control_map`.
    planner : Solver, optional
        The reference solver, already built (:func:`~solvers.fbsde.reference.reference_solver`); built here
        if needed otherwise.

    Raises
    ------
    UnsupportedProblemError
        For ``skip_init="riccati"`` or ``"tvlqr"`` on a problem where it cannot apply, saying which
        condition fails and what to use instead.
    """
    mode = opts.network.skip_init
    if mode == "zero" or (mode == "auto" and opts.network.head != "affine"):
        return None
    if opts.network.head != "affine":
        raise UnsupportedProblemError(
            f"fbsde: skip_init={mode!r} needs head='affine' (the paper's head has no skip). Use skip_init='zero'."
        )
    reasons = []
    for kind, make in (("riccati", _riccati), ("tvlqr", _tvlqr)):
        if mode not in (kind, "auto"):
            continue
        try:
            return make(ocp, opts, control, planner)
        except (UnsupportedProblemError, ProblemDefinitionError) as exc:
            if mode == kind:
                other = (
                    "skip_init='tvlqr' (any problem) or skip_init='zero'"
                    if kind == "riccati"
                    else "skip_init='zero' or another reference_solver"
                )
                raise UnsupportedProblemError(
                    f"fbsde: skip_init={kind!r} cannot be used on this problem: {exc}. Use {other}."
                ) from exc
            reasons.append(f"{kind}: {exc}")
    logger.info("fbsde: the affine skip starts at zero (%s)", "; ".join(reasons))
    return None


@dataclass(frozen=True)
class NetworkKind:
    """What :func:`train_policy` needs to know of a kind of network: how to build it and start it.

    Attributes
    ----------
    name : str
        Stored in the training information (``"lstm"``, ``"stationary"``).
    build : callable
        ``build(ocp, opts)``: a network with fresh weights (drawn from torch's generator).
    start : callable
        ``start(ocp, opts, control, planner)``: the law the skip starts at, or ``None``
        (:func:`skip_start` for the phased network).
    apply_start : callable
        ``apply_start(net, law)``: set the skip to the law, after the calibration.
    """

    name: str
    build: Callable[[OCP, FBSDEOptions], Any]
    start: Callable[..., Any]
    apply_start: Callable[[Any, Any], None]


def _phased_network(ocp: OCP, opts: FBSDEOptions) -> FBSDENetwork:
    return FBSDENetwork(ocp.nx, opts.network.hidden, opts.network.value_hidden, ocp.N, opts.network.head)


def _phased_skip(net: FBSDENetwork, start: SkipStart) -> None:
    riccati_skip(net, start.K, start.k, start.M)


#: The LSTM over the samples of a phase (the seed paper's network).
PHASED = NetworkKind("lstm", _phased_network, skip_start, _phased_skip)


def _relaxation(opts: FBSDEOptions, first: bool, start: Any, prob: TorchProblem, reference: Any) -> tuple[float, dict]:
    """The box homotopy's first widening: the option's number, or for ``"auto"`` the least the start law needs.

    Only a first training from a law on a bounded box chooses (:func:`~solvers.fbsde.calibration.choose_relaxation`).
    """
    if opts.sampling.box_relaxation != "auto":
        return float(opts.sampling.box_relaxation), {}
    if first and start is not None and prob.bounded:
        ok = reference.usable
        return choose_relaxation(prob, start, reference.starts[ok], reference.mean, float(opts.report.far_ratio))
    return 1.0, {}


def _iterations_run(history: dict[str, list[float]]) -> int:
    """The iterations a training ran."""
    return int(history.get("iterations_run", [0])[0])


def train_policy(
    ocp: OCP,
    opts: FBSDEOptions,
    network: FBSDENetwork | None,
    control: tuple[Any, bool],
    *,
    seed: int,
    progress: ProgressOption = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    kind: NetworkKind = PHASED,
) -> TrainingRun:
    """Train a policy for ``ocp`` with the (checked) options ``opts``.

    Parameters
    ----------
    ocp : OCP
    opts : FBSDEOptions
    network : FBSDENetwork or None
        Weights to continue from (copied, not changed); ``None`` for a first training, which
        draws the initial weights from ``seed``, calibrates and starts the skip (:func:`skip_start`).
    control : tuple
        ``(M_fun, constant)`` of :func:`~solvers.fbsde.model.control_map`.
    seed : int
        Seeds the initial weights (first training only), the sampled starts and the noise.
    progress, callback
        As :func:`~solvers.fbsde.learner.train_network` takes them.
    kind : NetworkKind
        The network's kind (default the phased LSTM; :data:`solvers.fbsde.stationary.STATIONARY`).
    """
    tdtype, tdevice = TORCH_DTYPES[opts.compute.dtype], torch.device(opts.compute.device)
    old_threads = torch.get_num_threads()
    if opts.compute.threads:
        torch.set_num_threads(int(opts.compute.threads))
    t0, c0 = time.perf_counter(), time.process_time()
    start_note = "continued from the given weights" if network is not None else "zero"
    zero_start = False  # a trained policy or a law's start is refined
    start: Any = None  # the law the skip starts at (a first training only)
    try:
        if network is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(seed))
                net = kind.build(ocp, opts)
        else:
            net = copy.deepcopy(network)
        net = net.to(device=tdevice, dtype=tdtype)
        prob = TorchProblem(ocp, tdtype, tdevice, opts.compute.evaluation)
        reference = make_reference(ocp, opts, int(seed))  # its solver also plans the "tvlqr" start
        if network is None:
            start = kind.start(ocp, opts, control, reference.planner)
            rng = np.random.default_rng(seed + 1)
            calibrate(net, ocp, prob, opts.schedule.batch_size, opts.sampling.train_noise, rng, opts.network.skip_scale,
                      start)  # fmt: skip
            if start is not None:
                kind.apply_start(net, start)
                start_note = start.note
            else:
                zero_start = True  # from nothing: the gains are to be learned (lr, docs/backends/fbsde.rst)
        relaxation, relaxation_info = _relaxation(opts, network is None, start, prob, reference)
        lr = opts.peak_lr(zero_start, relaxation > 1.0)
        auto = opts.schedule.iterations == "auto"
        sched = opts.schedule
        budget = AutoBudget(float(sched.target_ratio), float(sched.time_limit), int(sched.patience)) if auto else None
        monitor = (lambda: reference_ratio(net, prob, reference)) if reference.usable.any() else None
        iterations = int(sched.max_iterations) if auto else int(sched.iterations)
        history = train_network(
            net, ocp, prob, opts, iterations=iterations, batch_size=int(sched.batch_size), seed=int(seed),
            progress=progress, callback=callback, monitor=monitor, lr=lr, budget=budget, relaxation=relaxation,
        )  # fmt: skip
        fit: dict[str, float] = {}
        if int(opts.schedule.value_fit_iterations) > 0:
            fit = fit_value(net, ocp, prob, opts, seed=int(seed), penalty_weight=history["final_penalty_weight"][0])
        report = training_report(
            net, ocp, prob, opts, reference, history, int(seed), fit.get("value_floor", -float("inf"))
        )
    finally:
        torch.set_num_threads(old_threads)
    info = {
        "iterations": _iterations_run(history),
        "seed": int(seed),
        "wall_time_s": time.perf_counter() - t0,
        "cpu_time_s": time.process_time() - c0,
        "device": str(tdevice),
        "dtype": opts.compute.dtype,
        "torch_threads": int(opts.compute.threads or old_threads),
        "final_cost": history["cost"][-1] if history["cost"] else float("nan"),
        "final_penalty_weight": history["final_penalty_weight"][0],
        "skip_start": start_note,
        "lr": lr,
        "network": kind.name,
        "box_relaxation": relaxation,
        **{f"box_relaxation_{k}": v for k, v in relaxation_info.items()},
        **fit,
        "report": report,
    }
    if "stop_reason" in history:
        info["stop_reason"] = history["stop_reason"][0]
    return TrainingRun(net.to(device="cpu", dtype=torch.float64), history, info)
