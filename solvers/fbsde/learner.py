"""Training of the deep FBSDE policy: the policy phase (two losses) and the final value fit.

Each iteration simulates a batch of phases with :func:`~solvers.fbsde.rollout.rollout` (the
forward and value processes, written out there) under the training noise, with the running
cost plus the adaptively weighted path-constraint penalty as ``l~``, and takes one Adam step
on the loss. Losses:

``loss="cost"`` (default)
    ``E[J] + value_weight * E|y_N - g~(x_N)|^2`` with ``J`` the realised cost of the rollout,
    differentiated through the simulated dynamics. The first term drives the policy to the
    optimum directly; the second keeps ``y`` (hence ``V(x0)``) a consistent value estimate.
``loss="paper"``
    The seed paper's ``E|g~(x_N) - y_N|^2 + lambda1 E|reset(x_N) - x_0|^2 + lambda2 |theta|^2``
    (periodicity read through the reset map).

The processes themselves are :mod:`solvers.fbsde.rollout`; the network's start before the
first iteration, :mod:`solvers.fbsde.calibration`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from ocp_toolbox.model.problem import OCP
from ocp_toolbox.progress import ProgressOption, progress_bar

from .model import TorchProblem
from .network import FBSDENetwork
from .rollout import Rollout, rollout, training_starts

if TYPE_CHECKING:  # pragma: no cover - only for the annotations
    from .options import FBSDEOptions, ObjectiveOptions

__all__ = ["AutoBudget", "lr_factor", "train_network", "fit_value"]

#: The series of the training history, one entry per logged iteration.
HISTORY_KEYS = (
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


def lr_factor(it: int, iterations: int, schedule: str, min_factor: float) -> float:
    if schedule == "constant" or iterations <= 1:
        return 1.0
    frac = it / (iterations - 1)
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * frac))


@dataclass
class _Objective:
    """The training loss of one batch (``loss``, its weights), made dimensionless by the loss scale.

    The scale ``s`` is ``loss_scale`` (``"auto"``: the first batch's mean realised cost): cost
    terms are divided by ``s`` and the squared value mismatch by ``s^2`` (the periodicity and
    weight-decay terms are not costs and stay as they are), so that the loss starts near 1
    whatever the problem's magnitudes and the gradient clip acts on a gradient of comparable
    size everywhere. With ``loss_scale=1`` the loss is unscaled.
    """

    kind: str
    periodicity: float
    decay: float
    value_weight: float

    @classmethod
    def of(cls, opts: ObjectiveOptions) -> _Objective:
        lam1 = opts.periodicity_weight
        if lam1 is None:
            lam1 = 1.0 if opts.loss == "paper" else 0.0
        return cls(opts.loss, lam1, float(opts.weight_decay), float(opts.value_weight))

    def __call__(
        self, r: Rollout, x0: torch.Tensor, prob: TorchProblem, scale: float, params: list[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loss, mismatch, periodicity)``: costs over the scale, squared value mismatches over its square."""
        lam1 = self.periodicity
        mismatch = ((r.yN - r.terminal) ** 2).mean()
        scaled_mismatch = mismatch / scale**2
        period = ((prob.reset(r.x[:, -1]) - x0) ** 2).sum(-1).mean()
        if self.kind == "paper":
            loss = scaled_mismatch + lam1 * period
        else:
            loss = r.cost.mean() / scale + self.value_weight * scaled_mismatch + (lam1 * period if lam1 else 0.0)
        if self.decay:
            loss = loss + self.decay * sum((p**2).sum() for p in params)
        return loss, mismatch, period


@dataclass
class _Penalty:
    """The path-constraint penalty's weight, grown every ``every`` iterations while the violation exceeds ``tol``."""

    weight: float
    adapt: bool
    every: int
    tol: float
    growth: float
    cap: float
    seen: list[float] = field(default_factory=list)

    @classmethod
    def of(cls, opts: ObjectiveOptions, has_path: bool) -> _Penalty:
        weight = float(opts.penalty_weight) if has_path else 0.0
        adapt = has_path and opts.penalty_adapt
        return cls(weight, adapt, int(opts.penalty_every), float(opts.penalty_tol), float(opts.penalty_growth),
                   float(opts.penalty_max))  # fmt: skip

    def record(self, it: int, worst: float) -> None:
        """Note iteration ``it``'s mean worst violation; adapt the weight at the end of a period."""
        self.seen.append(worst)
        if self.adapt and (it + 1) % self.every == 0:
            if float(np.mean(self.seen)) > self.tol:
                self.weight = min(self.weight * self.growth, self.cap)
            self.seen = []


def _schedule(
    it: int, iterations: int, opts: FBSDEOptions, budget: AutoBudget | None, relaxation: float
) -> tuple[float, float]:
    """The learning-rate factor and the box widening of iteration ``it``."""
    if budget is None:
        factor = lr_factor(it, iterations, opts.schedule.lr_schedule, float(opts.schedule.lr_min_factor))
        done = it / max(iterations - 1, 1)
    else:  # the budget's cuts; the ramps over the patience's first iterations
        factor, done = budget.lr_factor, min(1.0, it / (4 * budget.patience))
    widening = 1.0 + (relaxation - 1.0) * max(0.0, 1.0 - done / float(opts.sampling.relaxation_ramp))
    return factor, widening


def _row(
    it: int,
    terms: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    r: Rollout,
    worst: float,
    penalty: float,
    lr: float,
    widening: float,
    t0: float,
    reference: tuple[float, float],
) -> dict[str, float]:
    """The history's entry of a logged iteration (``terms``: its loss, value mismatch and periodicity)."""
    loss, mismatch, period = terms
    return {
        "iteration": it,
        "loss": float(loss.detach()),
        "cost": float(r.plain_cost.detach().mean()),
        "value_mismatch": float(mismatch.detach()),
        "periodicity": float(period.detach()),
        "violation": worst,
        "penalty_weight": penalty,
        "lr": lr,
        "box_widening": widening,
        "time": time.perf_counter() - t0,
        "reference_ratio": reference[0],
        "reference_violation": reference[1],
    }


def _postfix(row: dict[str, float], objective: _Objective, has_path: bool) -> dict[str, str]:
    """The progress bar's figures of a logged iteration."""
    post = {"loss": f"{row['loss']:.4g}", "J": f"{row['cost']:.4g}", "|y-g|2": f"{row['value_mismatch']:.3g}"}
    if math.isfinite(row["reference_ratio"]):
        post["J/ref"] = f"{row['reference_ratio']:.3f}"
    if objective.kind == "paper" or objective.periodicity:
        post["period"] = f"{row['periodicity']:.3g}"
    if has_path:
        post["viol"] = f"{row['violation']:.3g}"
        post["w"] = f"{row['penalty_weight']:.3g}"
    return post


def _budget_says_stop(budget: AutoBudget, it: int, row: dict[str, float], auto_score: bool, far: float) -> bool:
    """Whether the budget stops at logged iteration ``it`` (the held-out ratio, else the batch cost, as its score)."""
    score = row["reference_ratio"] if auto_score else row["cost"]
    if row["reference_violation"] > far:
        score = math.inf  # cheaper through a constraint the reference keeps: not a step towards it
    return budget.stop(it, score, row["time"])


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
    The loss is made dimensionless by the loss scale (see :class:`_Objective`).
    """
    rng = np.random.default_rng(seed)
    gen = torch.Generator(device=prob.device).manual_seed(int(seed))
    noise_level = float(opts.sampling.train_noise)
    objective = _Objective.of(opts.objective)
    margin = float(opts.objective.constraint_margin)
    penalty = _Penalty.of(opts.objective, prob.has_path)
    params = list(net.parameters())
    peak = float(lr)
    optim = torch.optim.Adam(params, lr=peak)
    history: dict[str, list[float]] = {k: [] for k in HISTORY_KEYS}
    loss_scale = None if opts.objective.loss_scale == "auto" else float(opts.objective.loss_scale)
    bar = progress_bar(total=iterations, desc=f"fbsde[{objective.kind}]", unit="it", leave=False, progress=progress)
    t0 = time.perf_counter()
    log_every = max(1, int(opts.schedule.log_every))
    # A stationary policy is applied at every state it reaches: it also trains from those (on-policy starts).
    on_policy = net.on_policy_starts and float(opts.sampling.visited_fraction) > 0
    visited: np.ndarray | None = None
    try:
        for it in range(iterations):
            factor, widening = _schedule(it, iterations, opts, budget, relaxation)
            for group in optim.param_groups:
                group["lr"] = peak * factor
            x0 = prob.tensor(training_starts(ocp, opts, batch_size, rng, visited))
            dW = torch.randn(batch_size, prob.N, prob.nw, generator=gen, dtype=prob.dtype, device=prob.device)
            dW *= math.sqrt(prob.dt)
            detach = opts.objective.value_grad == "value"
            r = rollout(net, prob.with_box_scaled(widening), x0, dW, noise_level, penalty.weight, margin, detach)
            if on_policy:  # the next batch's visited starts (stationary network only)
                visited = r.x.detach().reshape(-1, r.x.shape[-1]).cpu().numpy()
            if loss_scale is None:  # the first batch's mean cost, where it is a usable scale
                loss_scale = float(r.cost.detach().mean())
                loss_scale = loss_scale if math.isfinite(loss_scale) and loss_scale > 0 else 1.0
            loss, mismatch, period = objective(r, x0, prob, loss_scale, params)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if opts.schedule.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, float(opts.schedule.grad_clip))
            optim.step()

            worst = float(r.worst_violation.detach().mean()) if prob.has_path else 0.0
            penalty.record(it, worst)
            if it % log_every == 0 or it == iterations - 1:
                ratio = monitor() if monitor else (math.nan, 0.0)
                row = _row(it, (loss, mismatch, period), r, worst, penalty.weight, peak * factor, widening, t0, ratio)
                for key, value in row.items():
                    history[key].append(value)
                if callback is not None:
                    callback(it, row)
                if not bar.disable:
                    bar.set_postfix(_postfix(row, objective, prob.has_path), refresh=False)
            bar.update(1)
            history["iterations_run"] = [it + 1]
            if not math.isfinite(float(loss.detach())):
                history["stop_reason"] = ["the loss is not finite"]
                break
            if budget is not None and it % log_every == 0 and widening == 1.0:
                if _budget_says_stop(budget, it, row, monitor is not None, float(opts.report.far_violation)):
                    history["stop_reason"] = [budget.reason]
                    break
        else:
            if budget is not None:
                history["stop_reason"] = [f"the most iterations ({iterations})"]
    finally:
        bar.close()
    history["final_penalty_weight"] = [penalty.weight]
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
    gen = torch.Generator(device=prob.device).manual_seed(int(seed) + 7919)
    X, T, lowest = _value_targets(net, ocp, prob, opts, np.random.default_rng(seed + 7919), gen, penalty_weight)
    params = net.value_parameters()
    net.restart_value(float(T.mean()), max(float(T.std()), 1e-6))
    iters = int(opts.schedule.value_fit_iterations)
    lr = float(opts.schedule.value_fit_lr)
    optim = torch.optim.Adam(params, lr=lr)
    mb = min(int(opts.schedule.batch_size) * 4, X.shape[0])
    for it in range(iters):
        for group in optim.param_groups:
            group["lr"] = lr * lr_factor(it, iters, "cosine", float(opts.schedule.lr_min_factor))
        idx = torch.randint(0, X.shape[0], (mb,), generator=gen, device=prob.device)
        loss = ((net.value(X[idx]) - T[idx]) ** 2).mean()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    with torch.no_grad():
        if least_squares:
            net.fit_value_readout(X, T)
        rmse = float(((net.value(X) - T) ** 2).mean().sqrt())
    # An expectation of costs that were never negative on any sample is not negative: V's floor is then 0.
    floor = 0.0 if lowest >= 0.0 else -math.inf
    return {
        "value_fit_rmse": rmse,
        "value_fit_target_std": float(T.std()),
        "value_fit_time": time.perf_counter() - t0,
        "value_floor": floor,
    }


def _value_targets(
    net: FBSDENetwork,
    ocp: OCP,
    prob: TorchProblem,
    opts: FBSDEOptions,
    rng: np.random.Generator,
    gen: torch.Generator,
    penalty_weight: float,
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The value fit's samples: starts ``X``, targets ``T`` (finite only), and the least cost rate or terminal cost met.

    ``value_fit_samples`` noisy rollouts from sampled starts, simulated in chunks without gradients.
    """
    n = int(opts.schedule.value_fit_samples)
    chunk = 2048
    noise_level = float(opts.sampling.train_noise)
    spread = float(opts.sampling.spread_scale)
    base = np.asarray(ocp.initial_state, dtype=float)
    margin = float(opts.objective.constraint_margin)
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
    return X[keep], T[keep], lowest
