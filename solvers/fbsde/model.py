"""The OCP as the FBSDE learner sees it: batched torch callables built from the problem's CasADi functions.

Everything comes from the :class:`~ocp_toolbox.model.problem.OCP`: the discrete step, running
and terminal costs, path constraints, reset map and control-affine split go through the
CasADi->torch bridge. Where the OCP reports the structure (affine step, quadratic costs,
constant control matrix) the same quantities are evaluated as a few matrix products built
from the OCP's own matrices (``evaluation="auto"``), which is several times faster for
training; ``evaluation="bridge"`` forces the bridge everywhere. Both give the same numbers.
"""

from __future__ import annotations

import copy
from typing import Any

import casadi as ca
import numpy as np
import torch

from ocp_toolbox.errors import SolverOptionError, UnsupportedProblemError
from ocp_toolbox.lq.tables import quadratic_cost_data
from ocp_toolbox.model.problem import OCP
from ocp_toolbox.model.torch_bridge import to_torch

__all__ = ["TorchProblem", "control_map", "constant_control_matrix", "horizon_rows", "TORCH_DTYPES"]

#: The float types the backend trains and evaluates in, by option name.
TORCH_DTYPES = {"float64": torch.float64, "float32": torch.float32}

_WHO = "fbsde"


def horizon_rows(ocp: OCP) -> list[int]:
    """The parameter row of each sample ``0..N`` of a horizon from sample 0 (``N`` its end)."""
    return [int(r) for r in ocp.horizon_layout(0, ocp.N).state_row]


def control_map(ocp: OCP) -> tuple[ca.Function, bool]:
    """``M(x) = -1/2 R^{-1} G(x)^T`` as a CasADi function, and whether it is constant.

    The running cost is ``q(x, p) + u^T R u`` (no 1/2), so the unconstrained Hamiltonian
    minimiser is ``u = M(x) Vx``; with diagonal ``R`` clipping it to the box is the exact
    box-constrained minimiser.
    """
    _, G = ocp.control_affine(_WHO)
    R = ocp.control_cost_matrix(_WHO)
    Rinv = np.linalg.inv(0.5 * (R + R.T))
    Gx = G(ocp.x)
    M = -0.5 * ca.mtimes(ca.DM(Rinv), Gx.T)
    fun = ca.Function("control_map", [ocp.x], [M], ["x"], ["M"])
    return fun, not bool(ca.depends_on(M, ocp.x))


def constant_control_matrix(ocp: OCP, fun: ca.Function, constant: bool) -> np.ndarray | None:
    """``M = -1/2 R^{-1} G^T`` ``(nu, nx)`` of :func:`control_map` where it is constant, else ``None``."""
    if not constant:
        return None
    return np.array(fun(np.zeros(ocp.nx)), dtype=float).reshape(ocp.nu, ocp.nx)


class TorchProblem:
    """Batched, differentiable evaluation of one OCP's pieces for the learner and the torch controller.

    Parameters
    ----------
    ocp : OCP
    dtype : torch.dtype
    device : torch.device or str
    evaluation : {"auto", "bridge"}
        ``auto`` uses matrix forms where the OCP reports the structure; ``bridge`` always the bridge.
    """

    def __init__(self, ocp: OCP, dtype: torch.dtype, device: Any, evaluation: str = "auto") -> None:
        if evaluation not in ("auto", "bridge"):
            raise SolverOptionError(f"{_WHO}: evaluation must be 'auto' or 'bridge'; got {evaluation!r}.")
        self.ocp = ocp
        self.dtype, self.device = dtype, torch.device(device)
        self.nx, self.nu, self.N, self.dt = ocp.nx, ocp.nu, ocp.N, ocp.dt
        t = self.tensor
        self.params = t(ocp.parameter_values)  # (N + 1, np)
        if ocp.time_invariant:
            # One row per sample of the horizon (the table's row of that global sample, from sample 0), so that
            # samples index the rows as a phase's do.
            self.params = self.params[horizon_rows(ocp)]
        self.u_lb, self.u_ub = t(ocp.u_lb), t(ocp.u_ub)
        self.bounded = bool(np.isfinite(ocp.u_lb).any() or np.isfinite(ocp.u_ub).any())
        self.sigma = t(ocp.diffusion)  # (nx, nw)
        self.nw = ocp.nw

        M, self.constant_control_map = control_map(ocp)
        if self.constant_control_map:
            self.M = t(np.array(ca.evalf(M(ca.DM.zeros(ocp.nx))), dtype=float).reshape(ocp.nu, ocp.nx))
        else:
            self._M = to_torch(M)

        fast = evaluation == "auto"
        self.affine_step = fast and ocp.has_affine_dynamics
        if self.affine_step:
            model = ocp.affine_dynamics(_WHO)
            self.A, self.B, self.c = t(model.A), t(model.B), t(model.c)
        else:
            self._step = to_torch(ocp.step)

        self.quadratic_costs = False
        if fast:
            try:
                costs = quadratic_cost_data(ocp, _WHO, psd=False)
            except UnsupportedProblemError:
                pass
            else:
                # The core's per-row tables (cached on the OCP); the terminal cost is that of the phase end.
                self.quadratic_costs = True
                self.H_run = t(costs.running.hessian)
                self.h_run = t(costs.running_linear)
                self.c_run = t(costs.running_constant)
                if ocp.time_invariant:  # the core's tables hold the parameter rows; one per horizon sample here
                    self.h_run, self.c_run = self.h_run[horizon_rows(ocp)], self.c_run[horizon_rows(ocp)]
                self.H_term = t(costs.terminal.hessian)
                self.h_term = t(costs.terminal_linear[ocp.end_row])
                self.c_term = float(costs.terminal_constant[ocp.end_row])
        if not self.quadratic_costs:
            self._running = to_torch(ocp.running_cost)
            self._terminal = to_torch(ocp.terminal_cost)

        self.has_path = ocp.nh > 0
        if self.has_path:
            self._path = to_torch(ocp.path_constraints)
            self.h_lb, self.h_ub = ocp.h_lb, ocp.h_ub
            self._no_u = torch.zeros(ocp.nu, dtype=self.dtype, device=self.device)  # state rows do not read u
        self._reset = to_torch(ocp.reset)

    def with_box_scaled(self, factor: float) -> TorchProblem:
        """A view of this problem whose control box is widened ``factor`` times about its centre (finite sides only).

        The training's box homotopy (``box_relaxation``) rolls out on it; everything else is shared.
        """
        if factor == 1.0 or not self.bounded:
            return self
        view = copy.copy(self)
        both = torch.isfinite(self.u_lb) & torch.isfinite(self.u_ub)
        centre = torch.where(both, 0.5 * (self.u_lb + self.u_ub), torch.zeros_like(self.u_lb))
        view.u_lb = torch.where(both, centre + factor * (self.u_lb - centre), self.u_lb)
        view.u_ub = torch.where(both, centre + factor * (self.u_ub - centre), self.u_ub)
        return view

    def tensor(self, value: Any) -> torch.Tensor:
        """``value`` as a tensor of this problem's dtype and device."""
        return torch.as_tensor(np.array(value, dtype=float), dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ pieces
    def control_matrix(self, x: torch.Tensor) -> torch.Tensor:
        """The control map ``M(x) = -1/2 R^{-1} G(x)^T`` at each state of ``x`` ``(B, nx)``: ``(B, nu, nx)``."""
        if self.constant_control_map:
            return self.M.expand(x.shape[0], *self.M.shape)
        return self._M(x)

    def unclipped_control(self, x: torch.Tensor, Vx: torch.Tensor) -> torch.Tensor:
        """Unconstrained Hamiltonian minimiser ``-1/2 R^{-1} G(x)^T Vx``."""
        if self.constant_control_map:
            return Vx @ self.M.T
        return (self.control_matrix(x) @ Vx.unsqueeze(-1)).squeeze(-1)

    def control(self, x: torch.Tensor, Vx: torch.Tensor) -> torch.Tensor:
        """Box-saturated Hamiltonian minimiser ``clip(-1/2 R^{-1} G(x)^T Vx, lb, ub)``."""
        u = self.unclipped_control(x, Vx)
        return torch.clamp(u, self.u_lb, self.u_ub) if self.bounded else u

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Discrete step ``F(x, u)`` (noiseless; the model uses no parameters, see the backend's capabilities)."""
        if self.affine_step:
            return torch.addmm(self.c, x, self.A.T) + u @ self.B.T
        return self._step(x, u, self.params[0])

    def running_cost(self, x: torch.Tensor, u: torch.Tensor, k: Any) -> torch.Tensor:
        """Running cost rate ``l(x, u, p_k)``.

        ``k`` is a sample index (``x`` of shape ``(B, nx)``, result ``(B,)``) or a slice of
        samples (``x`` of shape ``(B, K, nx)`` over those samples, result ``(B, K)``).
        """
        if self.quadratic_costs:
            z = torch.cat([x, u], dim=-1)
            return 0.5 * ((z @ self.H_run) * z).sum(-1) + (z * self.h_run[k]).sum(-1) + self.c_run[k]
        return self._running(x, u, self.params[k]).squeeze(-1)

    def terminal_cost(self, x: torch.Tensor) -> torch.Tensor:
        """Terminal cost ``g(x, p_N)``, shape ``(B,)``."""
        if self.quadratic_costs:
            return 0.5 * ((x @ self.H_term) * x).sum(-1) + x @ self.h_term + self.c_term
        return self._terminal(x, self.params[self.N]).squeeze(-1)

    def violation(self, x: torch.Tensor, k: Any, margin: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Path-constraint violation at sample(s) ``k`` (``N`` is the phase end; a slice for ``(B, K, nx)``).

        Returns
        -------
        squared : Tensor, shape (B,) or (B, K)
            Sum of squared violations of the bounds tightened by ``margin`` (the penalty).
        worst : Tensor, shape (B,) or (B, K)
            Largest violation of the untightened bounds (for monitoring).
        """
        h = self._path(x, self._no_u, self.params[k])
        sq = torch.zeros_like(h[..., 0])
        worst = torch.zeros_like(h[..., 0])
        for i in range(h.shape[-1]):
            for bound, sign in ((self.h_lb[i], 1.0), (self.h_ub[i], -1.0)):
                if np.isfinite(bound):
                    gap = sign * (bound - h[..., i])
                    sq = sq + torch.relu(gap + margin) ** 2
                    worst = torch.maximum(worst, torch.relu(gap))
        return sq, worst

    def reset(self, x: torch.Tensor) -> torch.Tensor:
        """Reset map between phases (it uses no parameters, see the backend's capabilities)."""
        return self._reset(x, self.params[self.N])

    def noise(self, dW: torch.Tensor, scale: float) -> torch.Tensor:
        """``scale * Sigma dW`` for ``dW`` of shape ``(B, nw)``."""
        return scale * (dW @ self.sigma.T)
