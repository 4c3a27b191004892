"""The network's start: its normalisation and scales, its affine skip, and the box homotopy's first widening.

:func:`calibrate` sets the input normalisation, the value scale and the head's output scale
from a pilot rollout; :func:`riccati_skip` starts the affine skip at an affine feedback law;
:func:`choose_relaxation` picks the widening of the control box training starts on
(``box_relaxation="auto"``). All run once, before the first training iteration.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ocp_toolbox.model.problem import OCP

from .model import TorchProblem
from .network import FBSDENetwork
from .rollout import law_rollout, per_sample_pinv, rollout

__all__ = ["RELAXATIONS", "choose_relaxation", "calibrate", "riccati_skip"]


#: The widenings of the box :func:`choose_relaxation` tries, in order.
RELAXATIONS = (1.0, 1.25, 1.5, 2.0, 3.0, 4.0)


def choose_relaxation(
    prob: TorchProblem, start: Any, starts: np.ndarray, reference_mean: float, far_ratio: float
) -> tuple[float, dict[str, float]]:
    """The box homotopy's first widening (``box_relaxation="auto"``): the least box the start law holds the starts in.

    The start law (clipped) is rolled out without noise from the reference's held-out starts
    in the box widened by each of :data:`RELAXATIONS`, and its mean cost compared with the
    reference's open-loop optimum (the true box) from the same starts. Where the law is within
    ``far_ratio`` of the optimum with the true box (it can be refined as it is), or no widening
    brings it there, the answer is 1: no homotopy. Otherwise it is the first widening that
    does: a law that loses starts with the true box (a pole that falls because the force binds
    longer than along the plan it was computed about) starts training on a problem it solves,
    which narrows back to the true one while the policy follows.

    Parameters
    ----------
    prob : TorchProblem
    start : SkipStart
        The law.
    starts : ndarray, shape (n, nx)
        The held-out starts the reference solved.
    reference_mean : float
        The reference's mean open-loop cost from them.
    far_ratio : float
        The report's threshold of a poor policy.

    Returns
    -------
    factor : float
    ratios : dict
        The law's mean cost over the reference's at each widening tried (``"ratio_at_<factor>"``).
    """
    info: dict[str, float] = {}
    if not len(starts) or not (math.isfinite(reference_mean) and reference_mean > 0):
        return 1.0, info  # nothing to judge the law against
    x0 = prob.tensor(starts)
    dW = torch.zeros(len(starts), prob.N, prob.nw, dtype=prob.dtype, device=prob.device)
    with torch.no_grad():
        for factor in RELAXATIONS:
            _, _, cost = law_rollout(prob.with_box_scaled(factor), start, x0, dW, 0.0)
            ratio = float(cost.mean()) / reference_mean
            info[f"ratio_at_{factor:g}"] = ratio
            if math.isfinite(ratio) and ratio <= far_ratio:
                return factor, info
    return 1.0, info


def _robust_scale(rms: torch.Tensor) -> torch.Tensor:
    """Per-component scale from an RMS: non-finite and tiny components (below 1e-3 of the largest) take the largest."""
    rms = torch.where(torch.isfinite(rms), rms, torch.zeros_like(rms))
    top = float(rms.max())
    if not top > 0:
        return torch.ones_like(rms)
    return torch.where(rms > 1e-3 * top, rms, torch.full_like(rms, top))


def calibrate(
    net: FBSDENetwork,
    ocp: OCP,
    prob: TorchProblem,
    batch: int,
    noise_level: float,
    rng: Any,
    skip_scale: float | str = 1.0,
    start: Any = None,
) -> None:
    """Set the network's input normalisation, value scale and head scale from a pilot rollout.

    The pilot is a noisy phase from sampled starts under the start law (``start``, a
    :class:`~solvers.fbsde.training.SkipStart`, clipped to the box), or under the untrained
    policy where there is none, so that the normalisation describes the states the training
    starts from. Generic: state mean and spread over all samples (spread floored so constant
    states do not blow up), and the value offset/scale from the pilot's costs. For the affine
    head, the output scale ``vx_scale`` is ``skip_scale`` (a number); ``"start"`` the RMS
    value gradient of the start law over the pilot (for a zero start, the value gradient
    ``|M^+ w|`` whose control is the box's half-width ``w``, with ``M`` at the nominal start,
    set before the pilot; or the ``"auto"`` scale where the box is unbounded); ``"auto"`` the
    RMS terminal-cost gradient at the pilot's phase ends.
    """
    x0 = prob.tensor(ocp.sample_initial_states(batch, rng))
    gen = torch.Generator(device=prob.device).manual_seed(int(rng.integers(2**31)))
    dW = torch.randn(batch, prob.N, prob.nw, generator=gen, dtype=prob.dtype, device=prob.device) * math.sqrt(prob.dt)
    box_scale = None
    if net.head_kind == "affine" and skip_scale == "start" and start is None:
        half = 0.5 * (np.asarray(ocp.u_ub, dtype=float) - np.asarray(ocp.u_lb, dtype=float))
        if np.isfinite(half).all():
            # Set before the pilot, so that the untrained policy's controls are in the box's units.
            M = prob.M if prob.constant_control_map else prob.control_matrix(prob.tensor(ocp.initial_state)[None])[0]
            with torch.no_grad():
                box_scale = _robust_scale((torch.linalg.pinv(M) @ prob.tensor(half)).abs())
                net.vx_scale.copy_(box_scale)
    with torch.no_grad():
        if start is not None:
            X, law_vx, pilot_cost = law_rollout(prob, start, x0, dW, noise_level)
        else:
            r = rollout(net, prob, x0, dW, noise_level)
            X, law_vx, pilot_cost = r.x, None, r.plain_cost
        flat = X.reshape(-1, prob.nx)
        keep = torch.isfinite(flat).all(-1)
        flat = flat[keep] if keep.any() else torch.zeros_like(flat[:1])
        mean = flat.mean(0)
        std = flat.std(0) if flat.shape[0] > 1 else torch.ones_like(mean)
        floor = 1e-3 * torch.clamp(std.max(), min=1.0)
        std = torch.where(std > floor, std, torch.ones_like(std))
        net.x_mean.copy_(mean)
        net.x_scale.copy_(std)
        cost = pilot_cost[torch.isfinite(pilot_cost)]
        scale = float(cost.median()) if cost.numel() else 1.0
        scale = scale if math.isfinite(scale) and scale > 0 else 1.0
        net.value_offset.fill_(0.0)
        net.value_scale.fill_(scale)
    if net.head_kind != "affine":
        return
    if skip_scale == "start" and law_vx is not None:
        with torch.no_grad():
            net.vx_scale.copy_(_robust_scale(law_vx.pow(2).reshape(-1, prob.nx).mean(0).sqrt()))
        return
    if box_scale is not None:
        return
    if skip_scale == "start":  # a zero start without a finite box: the terminal-gradient scale
        skip_scale = "auto"
    if skip_scale == "auto":
        # The RMS terminal-cost gradient at the pilot's phase ends (per component).
        xN = X[:, -1].detach().clone().requires_grad_(True)
        (gx,) = torch.autograd.grad(prob.terminal_cost(xN).sum(), xN)
        with torch.no_grad():
            net.vx_scale.copy_(_robust_scale(gx.pow(2).mean(0).sqrt()))
        return
    net.vx_scale.fill_(float(skip_scale))


def riccati_skip(net: FBSDENetwork, K: np.ndarray, kff: np.ndarray, M: np.ndarray) -> None:
    """Start the affine skip at an affine feedback: unclipped ``u_k = K_k x + k_k``.

    With the control map ``u = M Vx`` (``M = -1/2 R^{-1} G^T``, constant ``(nu, nx)`` or one
    per sample ``(N, nu, nx)``) the skip is set to the least-norm value gradient giving that
    control, ``Vx_k = M_k^+ (K_k x + k_k)``, in the network's normalised coordinates (call
    after :func:`calibrate`). Where ``M`` depends on the state, ``M_k`` is its value on the
    trajectory the law was computed about, so the control is exact along that trajectory.
    The LSTM's part of the head starts at zero (the policy is then exactly the law), a
    correction which training shapes where the box or the constraints bind.
    """
    Mp = per_sample_pinv(M, K.shape[0])
    mean = net.x_mean.detach().cpu().numpy().astype(float)
    scale = net.x_scale.detach().cpu().numpy().astype(float)
    vs = net.vx_scale.detach().cpu().numpy().astype(float)
    A = np.einsum("kin,knj->kij", Mp, K) * scale[None, None, :] / vs[None, :, None]
    b = (np.einsum("kin,knj,j->ki", Mp, K, mean) + np.einsum("kin,kn->ki", Mp, kff)) / vs[None, :]
    with torch.no_grad():
        net.skip_A.copy_(torch.as_tensor(A, dtype=net.skip_A.dtype, device=net.skip_A.device))
        net.skip_b.copy_(torch.as_tensor(b, dtype=net.skip_b.dtype, device=net.skip_b.device))
        # The LSTM's part of the head starts at zero, so that the policy starts exactly at the law
        # (a random head moves the control by about a tenth of its scale, enough to lose an
        # unstable system the law holds); its weights get gradients from the first step.
        net.head.weight.zero_()
        net.head.bias.zero_()
