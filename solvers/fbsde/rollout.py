"""The forward and value processes of the deep FBSDE policy over one phase, and where training starts them.

Forward and value processes (the seed paper's deep FBSDE, Dai et al., arXiv 2107.07931, section III;
``docs/backends/fbsde.rst``), on the OCP's discrete model::

    x_{k+1} = F(x_k, u_k) + s Sigma dW_k,          dW_k ~ N(0, dt I)
    u_k     = clip(-1/2 R^{-1} G(x_k)^T Vx_k, lb, ub)
    y_{k+1} = y_k - l~(x_k, u_k) dt + Vx_k^T s Sigma dW_k,    y_0 = V(x_0)

with ``s`` the training noise level and ``l~`` the running cost plus the adaptively
weighted path-constraint penalty. The training losses built on these processes (``loss="cost"``,
``loss="paper"``) are written out in :mod:`solvers.fbsde.learner`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ocp_toolbox.model.problem import OCP

from .model import TorchProblem
from .network import FBSDENetwork

if TYPE_CHECKING:  # pragma: no cover - only for the annotations
    from .options import FBSDEOptions

__all__ = ["Rollout", "rollout", "law_rollout", "per_sample_pinv", "training_starts"]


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


def law_rollout(prob: TorchProblem, start: Any, x0: torch.Tensor, dW: torch.Tensor, noise_level: float) -> Any:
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
        n_visit = min(n, int(round(float(opts.sampling.visited_fraction) * n))) if len(visited) else 0
    if n_visit:
        fresh = training_starts(ocp, opts, n - n_visit, rng)
        return np.concatenate([fresh, visited[rng.integers(0, len(visited), n_visit)]], 0)
    base = np.asarray(ocp.initial_state, dtype=float)
    starts = ocp.sample_initial_states(n, rng)
    spread = float(opts.sampling.spread_scale)
    if spread != 1.0:
        starts = base + spread * (starts - base)
    n_near = int(round(float(opts.sampling.near_fraction) * n))
    if n_near:
        starts[:n_near] = base + float(opts.sampling.near_scale) * (starts[:n_near] - base)
    return starts
