"""The FBSDE network: an LSTM over the samples of one phase, started from the phase's initial state.

Per the seed paper (section IV), both the initial value ``y_0 = V(x_0; phi)`` and the
LSTM's initial hidden state ``H_0(x_0)`` are functions of the sampled initial state. At
sample ``k`` the cell reads the normalised state and the phase time, and a linear head
gives the value gradient ``Vx_k``.

With ``head="affine"`` (the default) the head also has a per-sample affine skip on the
normalised state, ``Vx_k = s (W h_k + c + A_k z_k + b_k)`` (``A_k`` of shape ``(N, nx, nx)``
and ``b_k`` initialised at zero). For a linear-quadratic problem the optimal ``Vx_k`` is
affine in ``x_k`` with a time-varying gain (the Riccati matrix), which the skip represents
exactly; the LSTM then only learns the nonlinear part (box saturation, constraints).
The head's output (LSTM part and skip) is multiplied by a per-component scale ``vx_scale``
(a buffer set by the calibration from the problem's magnitudes, see
:func:`~solvers.fbsde.calibration.calibrate`), so that its parameters work in units of order
one: a step of the optimiser changes the control by a similar fraction on every problem.
``head="lstm"`` is the paper-literal linear head on ``h_k`` alone (unscaled).

``V(x0)`` is two tanh layers plus a quadratic skip ``z0^T Q z0 + q^T z0`` on the normalised
initial state (``value_quad``, ``value_lin``, starting at zero).

The cell is written out (one fused matrix product over ``[z, tau, h]``, gate order
``i, f, o, g``) rather than taken from ``torch.nn.LSTMCell`` so that the numpy fast path of
the controller evaluates exactly the same arithmetic.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch
from torch import nn

__all__ = ["PolicyNetwork", "FBSDENetwork", "PARAMETER_SHAPES"]


HEADS = ("affine", "lstm")


def PARAMETER_SHAPES(  # noqa: N802
    nx: int, hidden: int, value_hidden: int, N: int = 1, head: str = "lstm"
) -> dict[str, tuple[int, ...]]:
    """Shapes of every array of a network's state (parameters and normalisation buffers)."""
    H, Hv = hidden, value_hidden
    shapes = {
        "x_mean": (nx,),
        "x_scale": (nx,),
        "value_offset": (1,),
        "value_scale": (1,),
        "vx_scale": (nx,),
        "init.weight": (2 * H, nx),
        "init.bias": (2 * H,),
        "cell.weight": (nx + 1 + H, 4 * H),
        "cell.bias": (4 * H,),
        "head.weight": (nx, H),
        "head.bias": (nx,),
        "value1.weight": (Hv, nx),
        "value1.bias": (Hv,),
        "value2.weight": (Hv, Hv),
        "value2.bias": (Hv,),
        "value3.weight": (1, Hv),
        "value3.bias": (1,),
        "value_quad": (nx, nx),
        "value_lin": (nx,),
    }
    if head == "affine":
        shapes["skip_A"] = (N, nx, nx)
        shapes["skip_b"] = (N, nx)
    return shapes


class PolicyNetwork(nn.Module):
    """What every FBSDE network has: the normalisation and output-scale buffers, ``V(x0)`` and the numpy state.

    Subclasses register the buffers first (this ``__init__``), then their policy layers, then the
    value network (:meth:`_add_value_network`): that order fixes which weights a seed draws.
    """

    #: Whether training also starts rollouts at states the policy visited (``visited_fraction``): a
    #: stationary policy is applied at every state it reaches; a phased one only from phase starts.
    on_policy_starts: ClassVar[bool] = False

    def __init__(self, nx: int) -> None:
        super().__init__()
        self.register_buffer("x_mean", torch.zeros(nx))
        self.register_buffer("x_scale", torch.ones(nx))
        self.register_buffer("value_offset", torch.zeros(1))
        self.register_buffer("value_scale", torch.ones(1))
        self.register_buffer("vx_scale", torch.ones(nx))

    def _add_value_network(self, nx: int, value_hidden: int) -> None:
        self.value1 = nn.Linear(nx, value_hidden)
        self.value2 = nn.Linear(value_hidden, value_hidden)
        self.value3 = nn.Linear(value_hidden, 1)
        # Quadratic skip of V(x0) (z^T Q z + q^T z, starting at zero): the value of a
        # linear-quadratic problem is quadratic, which two tanh layers fit only to a few percent.
        self.value_quad = nn.Parameter(torch.zeros(nx, nx))
        self.value_lin = nn.Parameter(torch.zeros(nx))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / scale``."""
        return (x - self.x_mean) / self.x_scale

    def value(self, x0: torch.Tensor) -> torch.Tensor:
        """``V(x0)``, shape ``(B,)``."""
        z = self.normalise(x0)
        a = torch.tanh(self.value1(z))
        a = torch.tanh(self.value2(a))
        quad = ((z @ self.value_quad) * z).sum(-1) + z @ self.value_lin
        return (self.value3(a).squeeze(-1) + quad) * self.value_scale + self.value_offset

    # ------------------------------------------------------------------ the value fit's surface
    def value_parameters(self) -> list[nn.Parameter]:
        """The parameters of ``V(x0)`` alone (what a value fit trains), in registration order."""
        return [p for name, p in self.named_parameters() if name.startswith("value")]

    @torch.no_grad()
    def restart_value(self, offset: float, scale: float) -> None:
        """Restart ``V(x0)`` at the constant ``offset``, its output in units of ``scale``.

        The last layer and the quadratic skip are zeroed, so ``V`` is exactly ``offset`` until trained.
        """
        self.value_offset.fill_(offset)
        self.value_scale.fill_(scale)
        self.value3.weight.zero_()
        self.value3.bias.zero_()
        self.value_quad.zero_()
        self.value_lin.zero_()

    @torch.no_grad()
    def fit_value_readout(self, x0: torch.Tensor, target: torch.Tensor, ridge: float = 1e-6) -> None:
        """Set ``V``'s readout (last layer, quadratic skip) to its least-squares fit of ``target`` at ``x0``.

        ``V`` is linear in them given the hidden layers, so this is one ridge-regularised linear
        solve; the ridge (``ridge`` times the number of samples) keeps it well posed, and
        deterministic, when there are few samples or constant inputs (states without spread).
        """
        z = self.normalise(x0)
        a = torch.tanh(self.value2(torch.tanh(self.value1(z))))
        iu = torch.triu_indices(z.shape[1], z.shape[1], device=z.device)
        monomials = z[:, iu[0]] * z[:, iu[1]]
        F = torch.cat([a, monomials, z, torch.ones_like(a[:, :1])], 1)
        rhs = ((target - self.value_offset) / self.value_scale).unsqueeze(1)
        gram = F.T @ F + ridge * F.shape[0] * torch.eye(F.shape[1], dtype=F.dtype, device=F.device)
        sol = torch.linalg.solve(gram, F.T @ rhs).squeeze(1)
        Hv, nq, nx = a.shape[1], monomials.shape[1], z.shape[1]
        self.value3.weight.copy_(sol[:Hv].unsqueeze(0))
        quad = torch.zeros(nx, nx, dtype=sol.dtype, device=sol.device)
        quad[iu[0], iu[1]] = sol[Hv : Hv + nq]
        self.value_quad.copy_(quad)
        self.value_lin.copy_(sol[Hv + nq : Hv + nq + nx])
        self.value3.bias.copy_(sol[-1:])

    def arrays(self) -> dict[str, np.ndarray]:
        """Every parameter and buffer as a float64 numpy array (checkpoint layout)."""
        return {k: v.detach().cpu().to(torch.float64).numpy().copy() for k, v in self.state_dict().items()}


class FBSDENetwork(PolicyNetwork):
    """``V(x0)``, ``H0(x0)`` and an LSTM cell giving ``Vx_k`` at every sample of a phase.

    Parameters
    ----------
    nx : int
        State dimension.
    hidden : int
        LSTM hidden size.
    value_hidden : int
        Width of the two hidden layers of the ``V(x0)`` network.
    N : int
        Samples per phase (for the time feature ``tau_k = 2 k / N - 1``).
    head : {"affine", "lstm"}
        ``affine``: linear head on ``h_k`` plus a per-sample affine skip on the normalised
        state; ``lstm``: the paper's linear head on ``h_k`` only.
    """

    def __init__(self, nx: int, hidden: int, value_hidden: int, N: int, head: str = "affine") -> None:
        super().__init__(nx)
        if head not in HEADS:
            raise ValueError(f"head must be one of {', '.join(HEADS)}; got {head!r}")
        self.nx, self.hidden, self.value_hidden, self.N = int(nx), int(hidden), int(value_hidden), int(N)
        self.head_kind = head
        H = self.hidden
        self.init = nn.Linear(nx, 2 * H)
        self.cell = nn.Module()
        bound = 1.0 / math.sqrt(H)
        self.cell.weight = nn.Parameter(torch.empty(nx + 1 + H, 4 * H).uniform_(-bound, bound))
        bias = torch.zeros(4 * H)
        bias[H : 2 * H] = 1.0  # forget-gate bias 1: remember by default
        self.cell.bias = nn.Parameter(bias)
        self.head = nn.Linear(H, nx)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
        if head == "affine":
            self.skip_A = nn.Parameter(torch.zeros(self.N, nx, nx))
            self.skip_b = nn.Parameter(torch.zeros(self.N, nx))
        self._add_value_network(nx, value_hidden)

    # ------------------------------------------------------------------ pieces

    def tau(self, k: int) -> float:
        """Phase-time feature of sample ``k`` in ``[-1, 1)``."""
        return 2.0 * (int(k) % self.N) / self.N - 1.0

    def initial_hidden(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``H0(x0) = (h, c)``: ``h = tanh(W z0 + b)[:H]``, ``c = (W z0 + b)[H:]``."""
        h, c = self.init(self.normalise(x0)).chunk(2, dim=-1)
        return torch.tanh(h), c

    def step(
        self, x: torch.Tensor, k: int, state: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One LSTM step at sample ``k``: returns ``Vx_k`` ``(B, nx)`` and the new ``(h, c)``."""
        h, c = state
        H = self.hidden
        z = self.normalise(x)
        tau = torch.full_like(z[..., :1], self.tau(k))
        gates = torch.addmm(self.cell.bias, torch.cat([z, tau, h], dim=-1), self.cell.weight)
        sig, g = gates.split([3 * H, H], dim=-1)
        i, f, o = torch.sigmoid(sig).chunk(3, dim=-1)
        c = f * c + i * torch.tanh(g)
        h = o * torch.tanh(c)
        Vx = self.head(h)
        if self.head_kind == "affine":
            i = int(k) % self.N
            Vx = (Vx + z @ self.skip_A[i].T + self.skip_b[i]) * self.vx_scale
        return Vx, (h, c)

    # ------------------------------------------------------------------ numpy state
    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Load arrays in the layout of :meth:`arrays` (shapes must match)."""
        ref = self.state_dict()
        state = {}
        for key, value in ref.items():
            if key == "vx_scale" and key not in arrays:  # checkpoints from before the buffer: unscaled
                arrays = {**arrays, key: np.ones(tuple(value.shape))}
            if key in ("value_quad", "value_lin") and key not in arrays:  # from before the quadratic skip
                arrays = {**arrays, key: np.zeros(tuple(value.shape))}
            arr = np.asarray(arrays[key])
            if tuple(arr.shape) != tuple(value.shape):
                raise ValueError(f"array {key!r} has shape {arr.shape}; expected {tuple(value.shape)}")
            state[key] = torch.as_tensor(arr, dtype=value.dtype, device=value.device)
        self.load_state_dict(state)
