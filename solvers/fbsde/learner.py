"""Training of the deep FBSDE policy: sampled stochastic rollouts of one phase, two losses.

Forward and value processes (the seed paper's deep FBSDE, Dai et al., arXiv 2107.07931, section III;
``docs/backends/fbsde.rst``), on the OCP's discrete model::

    x_{k+1} = F(x_k, u_k) + s Sigma dW_k,          dW_k ~ N(0, dt I)
    u_k     = clip(-1/2 R^{-1} G(x_k)^T Vx_k, lb, ub)
    y_{k+1} = y_k - l~(x_k, u_k) dt + Vx_k^T s Sigma dW_k,    y_0 = V(x_0)

with ``s`` the training noise level and ``l~`` the running cost plus the adaptively
weighted path-constraint penalty. Losses:

``loss="cost"`` (default)
    ``E[J] + value_weight * E|y_N - g~(x_N)|^2`` with ``J`` the realised cost of the rollout,
    differentiated through the simulated dynamics. The first term drives the policy to the
    optimum directly; the second keeps ``y`` (hence ``V(x0)``) a consistent value estimate.
``loss="paper"``
    The seed paper's ``E|g~(x_N) - y_N|^2 + lambda1 E|reset(x_N) - x_0|^2 + lambda2 |theta|^2``
    (periodicity read through the reset map).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ocp_toolbox.model.problem import OCP
from ocp_toolbox.progress import ProgressOption, progress_bar

from .model import TorchProblem
from .network import FBSDENetwork

if TYPE_CHECKING:  # pragma: no cover - only for the annotations
    from .options import FBSDEOptions

__all__ = [
    "AutoBudget",
    "Rollout",
    "rollout",
    "train_network",
    "training_starts",
    "calibrate",
    "fit_value",
    "riccati_skip",
]


@dataclass
class Rollout:
    """Tensors of one batch of simulated phases."""

    x: torch.Tensor  # (B, N + 1, nx)
    u: torch.Tensor  # (B, N, nu)
    Vx: torch.Tensor  # (B, N, nx)
    y0: torch.Tensor  # (B,)
    yN: torch.Tensor  # (B,)  # noqa: N815 - the FBSDE literature's name
    cost: torch.Tensor  # (B,) realised cost incl. penalty and terminal cost
    plain_cost: torch.Tensor  # (B,) realised OCP cost (no penalty)
    terminal: torch.Tensor  # (B,) terminal cost incl. terminal penalty
    worst_violation: torch.Tensor  # (B,) largest path-constraint violation over the phase
    extras: dict[str, Any] = field(default_factory=dict)


def rollout(
    net: FBSDENetwork,
    prob: TorchProblem,
    x0: torch.Tensor,
    dW: torch.Tensor | None,
    noise_level: float,
    penalty_weight: float = 0.0,
    margin: float = 0.0,
    detach_value: bool = False,
) -> Rollout:
    """Simulate one phase from ``x0`` with the network's policy (differentiable).

    Only the forward process is sequential; the running costs, the penalty and the value
    process are evaluated afterwards on the stacked trajectory (the same sums, fewer ops).

    Parameters
    ----------
    net : FBSDENetwork
    prob : TorchProblem
    x0 : Tensor, shape (B, nx)
    dW : Tensor, shape (B, N, nw), optional
        Brownian increments (``N(0, dt)``); ``None`` for a noiseless rollout.
    noise_level : float
        Multiplies the OCP's diffusion.
    penalty_weight, margin : float
        Weight of the squared path-constraint violation (added to the running cost rate and,
        times ``dt``, to the terminal cost) and the tightening of the bounds it is measured against.
    detach_value : bool
        Build ``y_N`` from detached states and value gradients, so that a loss on it trains only ``V(x0)``.
    """
    N, dt = prob.N, prob.dt
    x = x0
    state = net.initial_hidden(x0)
    noise = None
    if dW is not None and noise_level:
        noise = prob.noise(dW, noise_level)  # (B, N, nx)
    xs, us, vxs = [x], [], []
    for k in range(N):
        Vx, state = net.step(x, k, state)
        u = prob.control(x, Vx)
        x = prob.step(x, u)
        if noise is not None:
            x = x + noise[:, k]
        xs.append(x)
        us.append(u)
        vxs.append(Vx)
    X = torch.stack(xs, 1)
    U = torch.stack(us, 1)
    V = torch.stack(vxs, 1)
    rates = prob.running_cost(X[:, :N], U, slice(0, N))  # (B, N)
    plain = rates.sum(1) * dt
    g = prob.terminal_cost(x)
    plain = plain + g
    terms = {"running_rates": rates, "terminal_cost": g}  # before any penalty
    worst = torch.zeros_like(g)
    if prob.has_path:
        sq, ws = prob.violation(X, slice(0, N + 1), margin)
        worst = ws.amax(1)
        if penalty_weight:
            rates = rates + penalty_weight * sq[:, :N]
            g = g + penalty_weight * sq[:, N] * dt
    J = rates.sum(1) * dt + g
    y0 = net.value(x0)
    if detach_value:
        yN = y0 - (J - g).detach()
        if noise is not None:
            yN = yN + (V.detach() * noise).sum((1, 2))
        gN = g.detach()
    else:
        yN = y0 - (J - g)
        if noise is not None:
            yN = yN + (V * noise).sum((1, 2))
        gN = g
    return Rollout(X, U, V, y0, yN, J, plain, gN, worst, terms)


def per_sample_pinv(M: np.ndarray, N: int) -> np.ndarray:
    """``M_k^+`` ``(N, nx, nu)`` of a control map given once ``(nu, nx)`` or per sample ``(N, nu, nx)``.

    It turns a control law into the least-norm value gradient giving it (``Vx = M^+ u``).
    """
    M = np.asarray(M, dtype=float)
    Mp = np.linalg.pinv(M if M.ndim == 3 else M[None])
    return np.broadcast_to(Mp, (N,) + Mp.shape[1:])


def _law_rollout(prob: TorchProblem, start: Any, x0: torch.Tensor, dW: torch.Tensor, noise_level: float) -> Any:
    """States, controls and value gradients of a noisy rollout under the clipped start law ``u = K_k x + k_k``."""
    K, kff = prob.tensor(start.K), prob.tensor(start.k)
    Mp = prob.tensor(per_sample_pinv(start.M, prob.N))
    noise = prob.noise(dW, noise_level) if noise_level else None
    x, xs, vxs, cost = x0, [x0], [], torch.zeros_like(x0[:, 0])
    for k in range(prob.N):
        v = x @ K[k].T + kff[k]
        vxs.append(v @ Mp[k].T)
        u = torch.clamp(v, prob.u_lb, prob.u_ub) if prob.bounded else v
        cost = cost + prob.running_cost(x, u, k) * prob.dt
        x = prob.step(x, u)
        if noise is not None:
            x = x + noise[:, k]
        xs.append(x)
    return torch.stack(xs, 1), torch.stack(vxs, 1), cost + prob.terminal_cost(x)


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
            _, _, cost = _law_rollout(prob.with_box_scaled(factor), start, x0, dW, 0.0)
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
            M = prob.M if prob.constant_control_map else prob._M(prob.tensor(ocp.initial_state)[None])[0]
            with torch.no_grad():
                box_scale = _robust_scale((torch.linalg.pinv(M) @ prob.tensor(half)).abs())
                net.vx_scale.copy_(box_scale)
    with torch.no_grad():
        if start is not None:
            X, law_vx, pilot_cost = _law_rollout(prob, start, x0, dW, noise_level)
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


def training_starts(
    ocp: OCP,
    opts: FBSDEOptions,
    n: int,
    rng: np.random.Generator,
    visited: np.ndarray | None = None,
) -> np.ndarray:
    """``n`` starts drawn as training draws them: the OCP's start law scaled by ``spread_scale``, of
    which the first ``near_fraction`` are pulled towards the nominal start by ``near_scale``.

    ``visited`` (``(M, nx)``: states the policy visited, the stationary network's previous
    batch) replaces the last ``visited_fraction`` of the starts by rows of it drawn uniformly
    (non-finite rows are skipped); the others are drawn as above. ``None`` (the phased
    network, the first batch): every start from the start law.
    """
    n_visit = 0
    if visited is not None and len(visited):
        visited = np.asarray(visited, dtype=float).reshape(-1, ocp.nx)
        visited = visited[np.isfinite(visited).all(1)]
        n_visit = min(n, int(round(float(opts.visited_fraction) * n))) if len(visited) else 0
    if n_visit:
        fresh = training_starts(ocp, opts, n - n_visit, rng)
        return np.concatenate([fresh, visited[rng.integers(0, len(visited), n_visit)]], 0)
    base = np.asarray(ocp.initial_state, dtype=float)
    starts = ocp.sample_initial_states(n, rng)
    spread = float(opts.spread_scale)
    if spread != 1.0:
        starts = base + spread * (starts - base)
    n_near = int(round(float(opts.near_fraction) * n))
    if n_near:
        starts[:n_near] = base + float(opts.near_scale) * (starts[:n_near] - base)
    return starts


@dataclass
class AutoBudget:
    """When ``iterations="auto"`` stops training, and its learning-rate cuts.

    At every logged iteration the score (the held-out ratio ``J/ref`` where there is a
    reference, else the batch's mean cost) is checked. Training stops when it reaches
    ``target``, when the wall time passes ``time_limit``, or when it has not improved by
    ``tolerance`` (relative) over ``patience`` iterations after ``cuts`` cuts of the learning
    rate by ``cut_factor`` (each cut made at such a plateau). The learning rate is otherwise
    the constant peak: a cosine schedule needs the length it is to decay over.
    """

    target: float
    time_limit: float
    patience: int
    cuts: int = 2
    cut_factor: float = 0.3
    tolerance: float = 2e-3
    best: float = math.inf
    best_at: int = 0
    cuts_made: int = 0
    lr_factor: float = 1.0
    reason: str = ""

    def stop(self, it: int, score: float, elapsed: float) -> bool:
        """Record the score at iteration ``it``; whether to stop (the reason in :attr:`reason`)."""
        if math.isfinite(score) and score <= self.target:
            self.reason = f"reached the target ({score:.4g} <= {self.target:g})"
            return True
        if elapsed > self.time_limit:
            self.reason = f"time limit ({self.time_limit:g} s)"
            return True
        if math.isfinite(score) and score < self.best * (1.0 - self.tolerance):
            self.best, self.best_at = score, it
        elif it - self.best_at >= self.patience:
            if self.cuts_made >= self.cuts:
                self.reason = f"no improvement over {self.patience} iterations after {self.cuts} learning-rate cuts"
                return True
            self.cuts_made += 1
            self.lr_factor *= self.cut_factor
            self.best_at = it
        return False


def _lr_factor(it: int, iterations: int, schedule: str, min_factor: float) -> float:
    if schedule == "constant" or iterations <= 1:
        return 1.0
    frac = it / (iterations - 1)
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * frac))


def train_network(
    net: FBSDENetwork,
    ocp: OCP,
    prob: TorchProblem,
    opts: FBSDEOptions,
    *,
    iterations: int,
    batch_size: int,
    seed: int,
    progress: ProgressOption = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    monitor: Callable[[], tuple[float, float]] | None = None,
    lr: float,
    budget: AutoBudget | None = None,
    relaxation: float = 1.0,
) -> dict[str, list[float]]:
    """Train ``net`` in place; returns the history (one entry per logged iteration).

    ``opts`` holds the options (loss, weights, learning rate, penalty schedule, ...).
    ``progress`` as in :func:`ocp_toolbox.progress.progress_bar` (default: a bar only on a terminal).
    ``monitor()``, called at every logged iteration, gives the policy's noiseless cost against its
    reference and its worst path-constraint violation there (the history's ``reference_ratio``, the
    bar's ``J/ref``, and ``reference_violation``). ``lr`` is the peak
    learning rate (:meth:`~solvers.fbsde.options.FBSDEOptions.peak_lr`, which needs the start).
    With a ``budget`` (``iterations="auto"``), ``iterations`` is the most it may run and the
    budget decides when to stop (see :class:`AutoBudget`); its reason is ``history["stop_reason"]``.
    ``relaxation`` (>= 1) widens the control box of the training rollouts at the start, narrowing
    it linearly to the true box over the first ``relaxation_ramp`` of the iterations (with a
    budget: over ``relaxation_ramp * 4 * patience`` iterations, before which it does not stop);
    the monitor and the report always see the true box.

    The loss is made dimensionless with ``s = opts.loss_scale`` (``"auto"``: the first batch's
    mean realised cost): cost terms are divided by ``s`` and the squared value mismatch by
    ``s^2`` (the periodicity and weight-decay terms are not costs and stay as they are), so
    that it starts near 1 whatever the problem's magnitudes and the gradient clip acts on a
    gradient of comparable size everywhere. With ``loss_scale=1`` the loss is unscaled.
    """
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device=prob.device).manual_seed(int(seed))
    noise_level = float(opts.train_noise)
    loss_kind = opts.loss
    lam1 = opts.periodicity_weight
    if lam1 is None:
        lam1 = 1.0 if loss_kind == "paper" else 0.0
    lam2 = float(opts.weight_decay)
    vw = float(opts.value_weight)
    margin = float(opts.constraint_margin)
    penalty = float(opts.penalty_weight) if prob.has_path else 0.0

    params = list(net.parameters())
    peak = float(lr)
    optim = torch.optim.Adam(params, lr=peak)
    history: dict[str, list[float]] = {
        k: []
        for k in (
            "iteration",
            "loss",
            "cost",
            "value_mismatch",
            "periodicity",
            "violation",
            "penalty_weight",
            "lr",
            "box_widening",
            "time",
            "reference_ratio",
            "reference_violation",
        )
    }
    loss_scale = None if opts.loss_scale == "auto" else float(opts.loss_scale)
    bar = progress_bar(total=iterations, desc=f"fbsde[{loss_kind}]", unit="it", leave=False, progress=progress)
    t0 = time.perf_counter()
    log_every = max(1, int(opts.log_every))
    viol_acc: list[float] = []
    N = prob.N
    # A stationary policy is applied at every state it reaches: it also trains from those (on-policy starts).
    on_policy = net.on_policy_starts and float(opts.visited_fraction) > 0
    visited: np.ndarray | None = None
    try:
        for it in range(iterations):
            if budget is None:
                factor = _lr_factor(it, iterations, opts.lr_schedule, float(opts.lr_min_factor))
                done = it / max(iterations - 1, 1)
            else:  # the budget's cuts; the ramps over the patience's first iterations
                factor, done = budget.lr_factor, min(1.0, it / (4 * budget.patience))
            for group in optim.param_groups:
                group["lr"] = peak * factor
            widening = 1.0 + (relaxation - 1.0) * max(0.0, 1.0 - done / float(opts.relaxation_ramp))
            x0 = prob.tensor(training_starts(ocp, opts, batch_size, rng, visited))
            dW = torch.randn(batch_size, N, prob.nw, generator=gen, dtype=prob.dtype, device=prob.device)
            dW = dW * math.sqrt(prob.dt)
            r = rollout(
                net, prob.with_box_scaled(widening), x0, dW, noise_level, penalty, margin, opts.value_grad == "value"
            )
            if on_policy:  # the next batch's visited starts (stationary network only)
                visited = r.x.detach().reshape(-1, r.x.shape[-1]).cpu().numpy()
            if loss_scale is None:
                first = float(r.cost.detach().mean())
                loss_scale = first if math.isfinite(first) and first > 0 else 1.0
            # Dimensionless: costs over the scale, squared value mismatches over its square.
            mismatch = ((r.yN - r.terminal) ** 2).mean()
            scaled_mismatch = mismatch / loss_scale**2
            period = ((prob.reset(r.x[:, -1]) - x0) ** 2).sum(-1).mean()
            if loss_kind == "paper":
                loss = scaled_mismatch + lam1 * period
            else:
                loss = r.cost.mean() / loss_scale + vw * scaled_mismatch + (lam1 * period if lam1 else 0.0)
            if lam2:
                loss = loss + lam2 * sum((p**2).sum() for p in params)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if opts.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, float(opts.grad_clip))
            optim.step()

            worst = float(r.worst_violation.detach().mean()) if prob.has_path else 0.0
            viol_acc.append(worst)
            if prob.has_path and opts.penalty_adapt and (it + 1) % int(opts.penalty_every) == 0:
                if float(np.mean(viol_acc)) > float(opts.penalty_tol):
                    penalty = min(penalty * float(opts.penalty_growth), float(opts.penalty_max))
                viol_acc = []
            if it % log_every == 0 or it == iterations - 1:
                row = {
                    "iteration": it,
                    "loss": float(loss.detach()),
                    "cost": float(r.plain_cost.detach().mean()),
                    "value_mismatch": float(mismatch.detach()),
                    "periodicity": float(period.detach()),
                    "violation": worst,
                    "penalty_weight": penalty,
                    "lr": peak * factor,
                    "box_widening": widening,
                    "time": time.perf_counter() - t0,
                    **dict(zip(("reference_ratio", "reference_violation"), monitor() if monitor else (math.nan, 0.0))),
                }
                for key, value in row.items():
                    history[key].append(value)
                if callback is not None:
                    callback(it, row)
                if not bar.disable:
                    post = {
                        "loss": f"{row['loss']:.4g}",
                        "J": f"{row['cost']:.4g}",
                        "|y-g|2": f"{row['value_mismatch']:.3g}",
                    }
                    if math.isfinite(row["reference_ratio"]):
                        post["J/ref"] = f"{row['reference_ratio']:.3f}"
                    if loss_kind == "paper" or lam1:
                        post["period"] = f"{row['periodicity']:.3g}"
                    if prob.has_path:
                        post["viol"] = f"{worst:.3g}"
                        post["w"] = f"{penalty:.3g}"
                    bar.set_postfix(post, refresh=False)
            bar.update(1)
            history["iterations_run"] = [it + 1]
            if not math.isfinite(float(loss.detach())):
                history["stop_reason"] = ["the loss is not finite"]
                break
            if budget is not None and it % log_every == 0 and widening == 1.0:
                score = row["reference_ratio"] if monitor is not None else row["cost"]
                if row["reference_violation"] > float(opts.far_violation):
                    score = math.inf  # cheaper through a constraint the reference keeps: not a step towards it
                if budget.stop(it, score, row["time"]):
                    history["stop_reason"] = [budget.reason]
                    break
        else:
            if budget is not None:
                history["stop_reason"] = [f"the most iterations ({iterations})"]
    finally:
        bar.close()
    history["final_penalty_weight"] = [penalty]
    history["loss_scale"] = [loss_scale if loss_scale is not None else 1.0]
    history["wall_time"] = [time.perf_counter() - t0]
    return history


def fit_value(
    net: FBSDENetwork,
    ocp: OCP,
    prob: TorchProblem,
    opts: FBSDEOptions,
    *,
    seed: int,
    penalty_weight: float = 0.0,
    least_squares: bool = True,
) -> dict[str, float]:
    """Final value fit: freeze the policy and regress ``V(x0)`` on the value-process target.

    With the policy fixed, ``E|y_N - g~(x_N)|^2`` is minimised over ``V`` alone by
    ``V(x0) = E[J - sum_k Vx_k^T s Sigma dW_k | x0] = E[J | x0]`` (the martingale sum has
    mean zero and serves as a control variate that removes most of the noise's variance).
    ``value_fit_samples`` noisy rollouts from sampled starts are simulated once (no
    gradients); the value output is re-scaled to the targets' mean and spread, its last
    layer and quadratic skip restarted at zero, and the value network trained by Adam (``value_fit_lr``,
    cosine decay, minibatches of ``batch_size``) for ``value_fit_iterations`` steps.

    Parameters
    ----------
    net, ocp, prob
        The network (changed in place), the problem and its torch view.
    opts : FBSDEOptions
        Sampling and value-fit options.
    seed : int
        Seeds the starts, the noise and the minibatches.
    penalty_weight : float
        The path-constraint penalty weight the policy phase ended with (the targets include it).
    least_squares : bool
        Finish the value network's last layer and quadratic skip by least squares.

    Returns
    -------
    dict
        ``value_fit_rmse`` (root-mean-square residual against the targets after the fit,
        noise included), ``value_fit_target_std``, ``value_fit_time``, and ``value_floor``:
        0 where no running-cost rate or terminal cost met on the samples was negative
        (the solver then never reports a negative ``V(x0)``), else ``-inf``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed + 7919)
    gen = torch.Generator(device=prob.device).manual_seed(int(seed) + 7919)
    n = int(opts.value_fit_samples)
    chunk = 2048
    noise_level = float(opts.train_noise)
    spread = float(opts.spread_scale)
    base = np.asarray(ocp.initial_state, dtype=float)
    margin = float(opts.constraint_margin)
    penalty = float(penalty_weight) if prob.has_path else 0.0
    xs, ts = [], []
    lowest = math.inf  # the smallest running-cost rate or terminal cost met on the samples
    with torch.no_grad():
        done = 0
        while done < n:
            b = min(chunk, n - done)
            starts = ocp.sample_initial_states(b, rng)
            if spread != 1.0:
                starts = base + spread * (starts - base)
            x0 = prob.tensor(starts)
            dW = torch.randn(b, prob.N, prob.nw, generator=gen, dtype=prob.dtype, device=prob.device)
            r = rollout(net, prob, x0, dW * math.sqrt(prob.dt), noise_level, penalty, margin)
            # y_N = g  <=>  y_0 = J - sum Vx^T noise  (= y_0 - y_N + g with the rollout's y_N).
            target = r.y0 - r.yN + r.terminal
            terms = r.extras
            lowest = min(lowest, float(terms["running_rates"].min()), float(terms["terminal_cost"].min()))
            xs.append(x0)
            ts.append(target)
            done += b
    X, T = torch.cat(xs), torch.cat(ts)
    keep = torch.isfinite(T)
    X, T = X[keep], T[keep]
    params = [p for name, p in net.named_parameters() if name.startswith("value")]
    with torch.no_grad():
        net.value_offset.fill_(float(T.mean()))
        net.value_scale.fill_(max(float(T.std()), 1e-6))
        net.value3.weight.zero_()
        net.value3.bias.zero_()
        net.value_quad.zero_()
        net.value_lin.zero_()
    iters = int(opts.value_fit_iterations)
    lr = float(opts.value_fit_lr)
    optim = torch.optim.Adam(params, lr=lr)
    mb = min(int(opts.batch_size) * 4, X.shape[0])
    for it in range(iters):
        for group in optim.param_groups:
            group["lr"] = lr * _lr_factor(it, iters, "cosine", float(opts.lr_min_factor))
        idx = torch.randint(0, X.shape[0], (mb,), generator=gen, device=prob.device)
        loss = ((net.value(X[idx]) - T[idx]) ** 2).mean()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    with torch.no_grad():
        if least_squares:
            # V is linear in its last layer and its quadratic skip: finish with their least-squares fit.
            z = net.normalise(X)
            a = torch.tanh(net.value2(torch.tanh(net.value1(z))))
            iu = torch.triu_indices(z.shape[1], z.shape[1], device=z.device)
            monomials = z[:, iu[0]] * z[:, iu[1]]
            F = torch.cat([a, monomials, z, torch.ones_like(a[:, :1])], 1)
            rhs = ((T - net.value_offset) / net.value_scale).unsqueeze(1)
            # A small ridge keeps it well posed (and deterministic) when there are few samples
            # or constant inputs (states without spread).
            gram = F.T @ F + 1e-6 * F.shape[0] * torch.eye(F.shape[1], dtype=F.dtype, device=F.device)
            sol = torch.linalg.solve(gram, F.T @ rhs).squeeze(1)
            Hv, nq, nx = a.shape[1], monomials.shape[1], z.shape[1]
            net.value3.weight.copy_(sol[:Hv].unsqueeze(0))
            quad = torch.zeros(nx, nx, dtype=sol.dtype, device=sol.device)
            quad[iu[0], iu[1]] = sol[Hv : Hv + nq]
            net.value_quad.copy_(quad)
            net.value_lin.copy_(sol[Hv + nq : Hv + nq + nx])
            net.value3.bias.copy_(sol[-1:])
        rmse = float(((net.value(X) - T) ** 2).mean().sqrt())
    # An expectation of costs that were never negative on any sample is not negative: V's floor is then 0.
    floor = 0.0 if lowest >= 0.0 else -math.inf
    return {
        "value_fit_rmse": rmse,
        "value_fit_target_std": float(T.std()),
        "value_fit_time": time.perf_counter() - t0,
        "value_floor": floor,
    }
