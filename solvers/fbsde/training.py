"""One training run of the FBSDE policy: the network's start, the policy phase and the value fit.

:func:`train_policy` is what :meth:`FBSDESolver.train` runs once the options are checked:
it builds (or copies) the network, on a first training calibrates its normalisation and
starts the affine skip at the Riccati feedback where :func:`riccati_start` allows it, trains
the policy (:func:`~solvers.fbsde.learner.train_network`) and fits ``V(x0)``
(:func:`~solvers.fbsde.learner.fit_value`), all under the requested torch thread count. The
algorithms themselves are in :mod:`solvers.fbsde.learner`.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ocp_toolbox.errors import UnsupportedProblemError
from ocp_toolbox.lq import quadratic_cost_data
from ocp_toolbox.problem import OCP
from ocp_toolbox.progress import ProgressOption
from ocp_toolbox.riccati import LQApproximation

from .learner import calibrate, fit_value, riccati_skip, train_network
from .model import TORCH_DTYPES, TorchProblem, constant_control_matrix
from .network import FBSDENetwork
from .options import FBSDEOptions

__all__ = ["TrainingRun", "train_policy", "riccati_start"]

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


def riccati_start(
    ocp: OCP, opts: FBSDEOptions, control: tuple[Any, bool]
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(K, k, M)`` for :func:`~solvers.fbsde.learner.riccati_skip`, or ``None`` where the skip starts at zero.

    ``skip_init="riccati"`` needs the affine head, a constant control map and an exactly
    linear-quadratic problem (affine dynamics and reset, quadratic costs), and says which
    condition fails; ``"auto"`` uses the Riccati start exactly where those hold.

    Parameters
    ----------
    ocp : OCP
    opts : FBSDEOptions
    control : tuple
        ``(M_fun, constant)`` of :func:`~solvers.fbsde.model.control_map`.

    Raises
    ------
    UnsupportedProblemError
        For ``skip_init="riccati"`` on a problem where it cannot apply (saying to use ``"zero"``).
    """
    mode = opts.skip_init
    if mode == "zero" or (mode == "auto" and opts.head != "affine"):
        return None
    fun, constant = control
    try:
        if opts.head != "affine":
            raise UnsupportedProblemError("it needs head='affine' (the paper's head has no skip)")
        if not constant:
            raise UnsupportedProblemError("it needs a constant control matrix G (the control map depends on x)")
        if not ocp.is_linear():
            raise UnsupportedProblemError("it needs affine dynamics and reset")
        quadratic_cost_data(ocp, _WHO)  # convex quadratic costs (cached on the OCP)
        K, kff, _ = LQApproximation(ocp, who=_WHO).backward_pass(0, ocp.N)
    except UnsupportedProblemError as exc:
        if mode == "auto":
            return None
        raise UnsupportedProblemError(
            f"fbsde: skip_init='riccati' cannot be used on this problem: {exc}. Use skip_init='zero'."
        ) from exc
    return K, kff, constant_control_matrix(ocp, fun, constant)


def train_policy(
    ocp: OCP,
    opts: FBSDEOptions,
    network: FBSDENetwork | None,
    control: tuple[Any, bool],
    *,
    seed: int,
    progress: ProgressOption = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> TrainingRun:
    """Train a policy for ``ocp`` with the (checked) options ``opts``.

    Parameters
    ----------
    ocp : OCP
    opts : FBSDEOptions
    network : FBSDENetwork or None
        Weights to continue from (copied, not changed); ``None`` for a first training, which
        draws the initial weights from ``seed``, calibrates and starts the skip (:func:`riccati_start`).
    control : tuple
        ``(M_fun, constant)`` of :func:`~solvers.fbsde.model.control_map`.
    seed : int
        Seeds the initial weights (first training only), the sampled starts and the noise.
    progress, callback
        As :func:`~solvers.fbsde.learner.train_network` takes them.
    """
    tdtype, tdevice = TORCH_DTYPES[opts.dtype], torch.device(opts.device)
    old_threads = torch.get_num_threads()
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        if network is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(seed))
                net = FBSDENetwork(ocp.nx, opts.hidden, opts.value_hidden, ocp.N, opts.head)
        else:
            net = copy.deepcopy(network)
        net = net.to(device=tdevice, dtype=tdtype)
        prob = TorchProblem(ocp, tdtype, tdevice, opts.evaluation)
        if network is None:
            calibrate(
                net, ocp, prob, opts.batch_size, opts.train_noise, np.random.default_rng(seed + 1), opts.skip_scale
            )
            gains = riccati_start(ocp, opts, control)
            if gains is not None:
                riccati_skip(net, *gains)
        history = train_network(
            net,
            ocp,
            prob,
            opts,
            iterations=int(opts.iterations),
            batch_size=int(opts.batch_size),
            seed=int(seed),
            progress=progress,
            callback=callback,
        )
        fit: dict[str, float] = {}
        if int(opts.value_fit_iterations) > 0:
            fit = fit_value(net, ocp, prob, opts, seed=int(seed), penalty_weight=history["final_penalty_weight"][0])
    finally:
        torch.set_num_threads(old_threads)
    info = {
        "iterations": int(opts.iterations),
        "seed": int(seed),
        "wall_time_s": time.perf_counter() - t0,
        "cpu_time_s": time.process_time() - c0,
        "device": str(tdevice),
        "dtype": opts.dtype,
        "torch_threads": int(opts.threads or old_threads),
        "final_cost": history["cost"][-1] if history["cost"] else float("nan"),
        "final_penalty_weight": history["final_penalty_weight"][0],
        **fit,
    }
    return TrainingRun(net.to(device="cpu", dtype=torch.float64), history, info)
