"""The report that ends every training run: how good the policy is, measured against a reference.

Two measurements, on starts the training never drew (their seed is offset from training's):

- **reference**: ``report_starts`` starts drawn from the problem's start distribution, each
  solved open loop by ``reference_solver`` (``ipopt-ms`` by default: it takes any problem,
  the box and the path constraints included) over one phase, noiseless, beside the
  policy's noiseless rollout from the same starts. Their ratio (over the starts the
  reference solved) is what the training bar shows as it goes (``J/ref``) and what the
  warning threshold ``far_ratio`` applies to. An open-loop optimum is a lower bound for a
  feedback policy without noise (up to the reference's local minima), so the ratio is
  near 1 for a good policy;
- **held-out noisy rollouts**: ``report_rollouts`` rollouts at the training noise level,
  on which the policy's realised mean cost, the worst path-constraint violation and the
  learned ``V(x0)`` are compared (``V(x0)`` estimates exactly that mean cost).

A :class:`~ocp_toolbox.errors.TrainingWarning` is issued (and logged) when the policy's
cost exceeds the reference's by ``far_ratio``, when without noise it violates a path
constraint by more than ``far_violation`` on the reference's starts, when no held-out
rollout stayed finite, or when the loss did not go down and the policy is not within 10% of
its reference.
"""

from __future__ import annotations

import logging
import math
import warnings
from typing import Any

import numpy as np
import torch

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import TrainingWarning, UnsupportedProblemError
from ocp_toolbox.model.problem import OCP

from .model import TorchProblem
from .network import FBSDENetwork
from .options import FBSDEOptions
from .reference import reference_solver
from .rollout import rollout

__all__ = [
    "BUDGET_RATIOS",
    "budget_figures",
    "Reference",
    "make_reference",
    "policy_costs",
    "training_report",
    "warn_if_poor",
]

logger = logging.getLogger("ocp_toolbox.solvers.fbsde")

#: Offset of the held-out seeds from the training seed (a prime, far from the ones training uses).
HELD_OUT_SEED = 104729


class Reference:
    """Held-out starts and the reference solver's open-loop cost from each (``nan`` where it failed).

    Attributes
    ----------
    solver : str
        The reference solver's name ('' where none could be used).
    starts : ndarray, shape (n, nx)
    costs : ndarray, shape (n,)
    note : str
        Why there is no reference, where there is none.
    planner : Solver or None
        The reference solver itself (also the planner of the ``"tvlqr"`` start), where it could be built.
    """

    def __init__(self, solver: str, starts: np.ndarray, costs: np.ndarray, note: str = "", planner: Any = None) -> None:
        self.solver, self.starts, self.costs, self.note, self.planner = solver, starts, costs, note, planner

    @property
    def usable(self) -> np.ndarray:
        """Mask of the starts the reference solved."""
        return np.isfinite(self.costs)

    @property
    def mean(self) -> float:
        """Mean reference cost over the solved starts (``nan`` if none)."""
        ok = self.usable
        return float(self.costs[ok].mean()) if ok.any() else math.nan


def make_reference(ocp: OCP, opts: FBSDEOptions, seed: int) -> Reference:
    """Draw the held-out reference starts and solve each open loop with ``opts.report.reference_solver``."""
    n = int(opts.report.report_starts)
    starts = ocp.sample_initial_states(n, np.random.default_rng(int(seed) + HELD_OUT_SEED))
    try:
        solver = reference_solver(ocp, opts)
    except UnsupportedProblemError as exc:
        return Reference("", starts, np.full(n, math.nan), str(exc))
    name = opts.report.reference_solver
    if not n:
        return Reference("", starts, np.full(0, math.nan), "report_starts=0", solver)
    costs = np.full(n, math.nan)
    for i, x0 in enumerate(starts):
        sol = solver.solve(x0)
        # Only a solved plan is a reference: a soft fallback's cost is that of another problem.
        if sol.status in (Status.SOLVED, Status.SOLVED_INACCURATE) and np.isfinite(sol.cost):
            costs[i] = float(sol.cost)
    note = "" if np.isfinite(costs).any() else f"the reference solver {name!r} solved none of the {n} starts"
    return Reference(name, starts, costs, note, solver)


def policy_costs(
    net: FBSDENetwork, prob: TorchProblem, starts: np.ndarray, noise_level: float = 0.0, seed: int = 0
) -> dict[str, np.ndarray]:
    """The policy's realised OCP cost (no penalty), worst violation and ``V(x0)`` on rollouts from ``starts``."""
    x0 = prob.tensor(starts)
    dW = None
    if noise_level:
        gen = torch.Generator(device=prob.device).manual_seed(int(seed))
        dW = torch.randn(x0.shape[0], prob.N, prob.nw, generator=gen, dtype=prob.dtype, device=prob.device)
        dW = dW * math.sqrt(prob.dt)
    with torch.no_grad():
        r = rollout(net, prob, x0, dW, noise_level)
    return {
        "cost": r.plain_cost.cpu().numpy().astype(float),
        "violation": r.worst_violation.cpu().numpy().astype(float),
        "value": r.y0.cpu().numpy().astype(float),
    }


def reference_ratio(net: FBSDENetwork, prob: TorchProblem, reference: Reference) -> tuple[float, float]:
    """Mean noiseless policy cost over mean reference cost, and its worst path-constraint violation there.

    On the starts the reference solved; ``(nan, 0)`` where it solved none. A ratio with a
    violation beyond ``far_violation`` is not comparable: the policy is cheaper by cutting
    through a constraint the reference keeps (the training budget does not count it).
    """
    if not reference.usable.any():
        return math.nan, 0.0
    _, ratio, violation = _noiseless_against(net, prob, reference)
    return ratio, violation


def _noiseless_against(net: FBSDENetwork, prob: TorchProblem, reference: Reference) -> tuple[np.ndarray, float, float]:
    """The noiseless policy from the starts the reference solved: its costs, their mean over the
    reference's (``inf`` where one diverged), and its worst path-constraint violation."""
    run = policy_costs(net, prob, reference.starts[reference.usable])
    cost = run["cost"]
    ratio = float(cost.mean() / reference.mean) if np.isfinite(cost).all() else math.inf
    return cost, ratio, float(np.nan_to_num(run["violation"], nan=np.inf).max(initial=0.0))


#: The held-out ratios the report says how long training took to reach (:func:`budget_figures`).
BUDGET_RATIOS = (1.10, 1.02)


def budget_figures(history: dict[str, list[float]], far_violation: float = math.inf) -> dict[str, float | None]:
    """Iterations and seconds training took to first reach each of :data:`BUDGET_RATIOS` (``None``: never).

    From the logged held-out ratios ``J/ref`` (every ``log_every`` iterations, so the figure is
    exact to that step), counting only those whose noiseless policy kept the path constraints
    within ``far_violation``; keys ``iterations_to_1.10``, ``seconds_to_1.10``, ... . Where
    training had no reference there are no ratios and every figure is ``None``.
    """
    out: dict[str, float | None] = {}
    its, times, ratios = history.get("iteration", []), history.get("time", []), history.get("reference_ratio", [])
    violations = history.get("reference_violation", [0.0] * len(ratios))
    for target in BUDGET_RATIOS:
        hit = next(
            (
                i
                for i, (r, v) in enumerate(zip(ratios, violations))
                if math.isfinite(r) and r <= target and v <= far_violation
            ),
            None,
        )
        out[f"iterations_to_{target:.2f}"] = int(its[hit]) + 1 if hit is not None else None
        out[f"seconds_to_{target:.2f}"] = float(times[hit]) if hit is not None else None
    return out


def training_report(
    net: FBSDENetwork,
    ocp: OCP,
    prob: TorchProblem,
    opts: FBSDEOptions,
    reference: Reference,
    history: dict[str, list[float]],
    seed: int,
    value_floor: float = -math.inf,
) -> dict[str, Any]:
    """The figures of the report (a JSON-able dict) and the reasons to warn (``"warnings"``, maybe empty).

    Parameters
    ----------
    net, ocp, prob, opts
        The trained network, the problem, its torch view, the options.
    reference : Reference
        From :func:`make_reference` (drawn before training).
    history : dict
        The training history (for whether the loss went down).
    seed : int
        The training seed (the held-out draws are offset from it).
    value_floor : float
        The lower bound the solver applies to ``V(x0)`` (0 where no sampled cost term was negative).
    """
    n = int(opts.report.report_rollouts)
    noise = float(opts.sampling.train_noise)
    rng = np.random.default_rng(int(seed) + HELD_OUT_SEED + 1)
    starts = ocp.sample_initial_states(n, rng)
    held = policy_costs(net, prob, starts, noise, int(seed) + HELD_OUT_SEED + 2)
    finite = np.isfinite(held["cost"])
    cost = held["cost"][finite]
    value = np.maximum(held["value"][finite], value_floor)
    report: dict[str, Any] = {
        "heldout_rollouts": n,
        "noise_level": noise,
        "finite_fraction": float(finite.mean()) if n else math.nan,
        "policy_cost_mean": float(cost.mean()) if cost.size else math.nan,
        "policy_cost_std": float(cost.std()) if cost.size else math.nan,
        "value_mean": float(value.mean()) if value.size else math.nan,
        "worst_violation": float(held["violation"][finite].max(initial=0.0)),
        "mean_violation": float(held["violation"][finite].mean()) if cost.size else math.nan,
        "reference_solver": reference.solver,
        "reference_starts": int(reference.usable.sum()),
        "reference_cost_mean": reference.mean,
    }
    mean = report["policy_cost_mean"]
    report["value_error"] = (report["value_mean"] - mean) / abs(mean) if cost.size and mean else math.nan
    ok = reference.usable
    if ok.any():
        noiseless, report["cost_ratio"], report["noiseless_worst_violation"] = _noiseless_against(net, prob, reference)
        report["policy_cost_noiseless_mean"] = float(noiseless.mean())
    else:
        report["policy_cost_noiseless_mean"] = math.nan
        report["cost_ratio"] = math.nan
        report["reference_note"] = reference.note
    report.update(budget_figures(history, float(opts.report.far_violation)))
    loss = [v for v in history.get("loss", []) if math.isfinite(v)]
    w = max(1, len(loss) // 10)
    report["loss_first"] = float(np.mean(loss[:w])) if loss else math.nan
    report["loss_last"] = float(np.mean(loss[-w:])) if loss else math.nan
    report["loss_decreased"] = bool(loss) and report["loss_last"] < report["loss_first"]

    reasons = []
    ratio = report["cost_ratio"]
    if not cost.size:
        reasons.append(f"none of the {n} held-out rollouts stayed finite")
    if ratio == math.inf:
        reasons.append(f"the noiseless policy diverged from starts the {reference.solver} reference solved")
    elif ratio > float(opts.report.far_ratio):
        reasons.append(
            f"its noiseless cost is {ratio:.3g}x the {reference.solver} open-loop reference on "
            f"{report['reference_starts']} held-out starts (threshold far_ratio={opts.report.far_ratio:g})"
        )
    worst_clean = report.get("noiseless_worst_violation", 0.0)
    if worst_clean > float(opts.report.far_violation):
        # A cost below the reference's means little where the policy cuts through a constraint the reference keeps.
        reasons.append(
            f"without noise it violates the path constraints by {worst_clean:.3g} on held-out starts the "
            f"{reference.solver} reference solves within them (threshold far_violation={opts.report.far_violation:g})"
        )
    if loss and not report["loss_decreased"] and not ratio <= 1.1:
        reasons.append(
            f"the loss did not go down (first {w} logged: {report['loss_first']:.4g}, last {w}: "
            f"{report['loss_last']:.4g})"
        )
    report["warnings"] = reasons
    report["far"] = bool(reasons)
    return report


def warn_if_poor(report: dict[str, Any], name: str) -> None:
    """Issue the report's :class:`~ocp_toolbox.errors.TrainingWarning` (and log it) if it has reasons to warn."""
    if not report.get("warnings"):
        return
    text = (
        f"fbsde: the policy trained for {name!r} is poor: "
        + "; ".join(report["warnings"])
        + ". Train longer (iterations=...), or check the start (skip_init) and the report (fb.training_report)."
    )
    logger.warning(text)
    warnings.warn(text, TrainingWarning, stacklevel=3)
