"""The stationary FBSDE policy of a time-invariant problem: ``u = pi(x, p)``, one control per state at any sample.

A time-invariant problem (``OCP(..., phase_duration=None, horizon=T)``) has no phase for the
LSTM of :class:`~solvers.fbsde.network.FBSDENetwork` to run over: its controller is applied
receding, at every sample of an unbounded closed loop. :class:`StationaryNetwork` is the
network of that case: no phase clock, no recurrent state, the value gradient a function of
the (normalised) state alone,

.. code-block:: text

    z   = (x - mean) / scale
    Vx  = s * (W3 tanh(W2 tanh(W1 z + b1) + b2) + b3 + A z + b)
    u   = clip(-1/2 R^{-1} G(x)^T Vx, lb, ub)

with ONE affine skip ``A, b`` for every sample (the phased network has one per sample) and
the output scale ``s`` (``vx_scale``) of the phased head. ``V(x0)`` is the phased network's
value network. The policy is trained, with the phased machinery
(:func:`~solvers.fbsde.learner.train_network`, :func:`~solvers.fbsde.learner.fit_value` and
the report), to minimise the problem's expected horizon cost ``E[J]`` (``N`` samples and the
terminal cost) over sampled starts under the training noise, as DPC does; applied receding it
is a feedback law that does not know the sample index.

The skip starts at the finite-horizon LQR law at sample 0 of the horizon (the law a receding
LQR applies at every sample): the Riccati gain of an exactly linear-quadratic problem, else
the time-varying LQR gain at sample 0 about the ``reference_solver`` plan from the nominal
start (:func:`stationary_start`). The last layer of the MLP starts at zero, so that before
training the unclipped control is exactly that law.

Parameters as an input. With ``parameter_spread`` (an option) the policy takes the
parameter vector as an input: training runs on the *augmented* problem whose states are
``[x; p]`` with ``p' = 0`` (:func:`training_ocp`), its starts drawing ``p`` uniformly from the
box ``p0 +- parameter_spread`` around the problem's row, so that the policy learns how the
control moves with ``p``; :meth:`FBSDESolver.set_parameter_values` then changes ``p`` at run
time (within that box) without retraining. Without it the policy is trained for the
problem's own row and refuses a new one.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import torch
from torch import nn

from ocp_toolbox.contract.workspace import ProblemCache
from ocp_toolbox.errors import (
    SolverOptionError,
    UnsupportedProblemError,
)
from ocp_toolbox.model.problem import OCP

from .network import PolicyNetwork
from .options import FBSDEOptions
from .training import NetworkKind, SkipStart, skip_start

__all__ = [
    "NETWORK_KIND",
    "StationaryNetwork",
    "check_stationary_problem",
    "checked_parameter_row",
    "parameter_refusal",
    "parameter_box",
    "training_ocp",
    "phased_twin",
    "stationary_start",
    "stationary_skip",
]

#: The checkpoint header's ``network`` of a stationary policy (a header without the key is an LSTM one).
NETWORK_KIND = "stationary"


# ---------------------------------------------------------------------- the problem it trains on
def parameter_box(ocp: OCP, spread: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The box ``p0 +- spread`` the training draws parameters from, or ``None`` where the policy does not take ``p``."""
    if spread is None:
        return None
    half = np.broadcast_to(np.asarray(spread, dtype=float), (ocp.np,)).copy()
    p0 = np.asarray(ocp.parameter_values[0], dtype=float)
    return p0 - half, p0 + half


def check_stationary_problem(ocp: OCP, opts: FBSDEOptions) -> None:
    """Refuse what the stationary policy cannot be: one for a parameter trajectory, or ``parameter_spread`` misused.

    Raises
    ------
    UnsupportedProblemError
        For a time-invariant problem whose parameter table is a trajectory (more than one row).
    SolverOptionError
        For ``parameter_spread`` on a problem with phases or without parameters, or of the wrong length.
    """
    spread = opts.network.parameter_spread
    if not ocp.time_invariant:
        if spread is not None:
            raise SolverOptionError(
                "fbsde: parameter_spread is for time-invariant problems (the stationary policy takes p as an "
                "input); the phased LSTM policy is trained for its problem's table. Leave parameter_spread=None."
            )
        return
    if ocp.parameter_trajectory:
        raise UnsupportedProblemError(
            f"fbsde's stationary policy needs one parameter row, but {ocp.name!r} has a parameter trajectory of "
            f"{ocp.n_rows} rows (a reference that moves with the sample), which a policy that does not know the "
            "sample cannot follow; give the OCP one row, or use ipopt-ms or osqp-mpc."
        )
    if spread is None:
        return
    if ocp.np == 0:
        raise SolverOptionError(
            f"fbsde: parameter_spread is given but {ocp.name!r} has no parameters; leave parameter_spread=None."
        )
    half = np.asarray(spread, dtype=float)
    if half.ndim > 1 or (half.ndim == 1 and half.shape[0] != ocp.np):
        raise SolverOptionError(
            f"fbsde: parameter_spread must be one number or {ocp.np} (one per parameter); got {spread!r}."
        )
    if not (np.isfinite(half).all() and (half >= 0).all() and (half > 0).any()):
        raise SolverOptionError(
            f"fbsde: parameter_spread must be finite and non-negative, and positive for at least one parameter; "
            f"got {spread!r}."
        )


#: The problems derived from a user's problem (its ``[x; p]`` form, its phased twin): built once per
#: problem and kept here, not on the problem, released with it.
_DERIVED: ProblemCache[OCP] = ProblemCache("fbsde")


def _derived_ocp(ocp: OCP, box: tuple[np.ndarray, np.ndarray] | None, phased: bool) -> OCP:
    """``ocp`` rebuilt from its expressions: with ``[x; p]`` as states (``box``), and/or as one phase (``phased``)."""
    kw: dict[str, Any] = {}
    if ocp.nh:
        kw["path_constraints"], kw["path_bounds"] = ocp.path_expr, (ocp.h_lb, ocp.h_ub)
    time_kw = (
        {"phase_duration": ocp.horizon_duration}
        if phased
        else {"phase_duration": None, "horizon": ocp.horizon_duration}
    )
    if box is None:
        states, dynamics, diffusion = ocp.x, ocp.dynamics_expr, ocp.diffusion
        start, spread = ocp.initial_state, ocp.initial_spread
        kw.update(parameters=ocp.p, parameter_values=ocp.parameter_values[0] if ocp.np else None)
        names, units = ocp.state_names, ocp.state_units
    else:
        lo, hi = box
        states = ca.vertcat(ocp.x, ocp.p)
        # The parameters become states that do not move (p' = 0) and carry no noise.
        dynamics = ca.vertcat(ocp.dynamics_expr, ca.SX.zeros(ocp.np))
        diffusion = np.vstack([ocp.diffusion, np.zeros((ocp.np, ocp.diffusion.shape[1]))])
        start = np.concatenate([ocp.initial_state, 0.5 * (lo + hi)])
        spread = np.concatenate([ocp.initial_spread, 0.5 * (hi - lo)])
        names = (*ocp.state_names, *(f"p[{i}]" for i in range(ocp.np)))
        units = (*ocp.state_units, *("" for _ in range(ocp.np)))
    return OCP(
        states=states,
        controls=ocp.u,
        dynamics=dynamics,
        dt=ocp.dt,
        **time_kw,
        running_cost=ocp.running_cost_expr,
        terminal_cost=ocp.terminal_cost_expr,
        control_bounds=(ocp.u_lb, ocp.u_ub),
        diffusion=diffusion,
        discretization=ocp.discretization,
        initial_state=start,
        initial_spread=spread,
        state_names=names,
        state_units=units,
        control_names=ocp.control_names,
        control_units=ocp.control_units,
        name=f"{ocp.name} [x; p]" if box is not None else ocp.name,
        **kw,
    )


def training_ocp(ocp: OCP, opts: FBSDEOptions) -> OCP:
    """The problem the stationary policy trains on: ``ocp`` itself, or with ``parameter_spread`` its ``[x; p]`` form."""
    box = parameter_box(ocp, opts.network.parameter_spread)
    if box is None:
        return ocp
    key = ("augmented", tuple(box[0]), tuple(box[1]))
    return _DERIVED.get(ocp, key, lambda: _derived_ocp(ocp, box, False))


def phased_twin(ocp: OCP) -> OCP:
    """``ocp`` (time-invariant) as one phase of its horizon: the same costs, the terminal cost at its end, no reset.

    A horizon from sample 0 of ``ocp`` is exactly that phase, so the time-varying LQR about a plan
    (which needs a phase to cover) is computed on it.
    """
    return _DERIVED.get(ocp, "phased-twin", lambda: _derived_ocp(ocp, None, True))


def checked_parameter_row(table: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The one row of a new parameter ``table`` for a stationary policy that takes ``p``, checked against its box.

    Raises
    ------
    UnsupportedProblemError
        For a table of several rows (a policy that does not know the sample cannot follow one), or a row
        outside the box the policy was trained on (where it would extrapolate).
    """
    if table.shape[0] != 1:
        raise UnsupportedProblemError(
            f"fbsde's stationary policy takes one parameter row; got a trajectory of {table.shape[0]} rows, "
            "which a policy that does not know the sample cannot follow. Give one row."
        )
    row = table[0]
    tol = 1e-9 * np.maximum(1.0, np.abs(row))
    if (row < box[0] - tol).any() or (row > box[1] + tol).any():
        raise UnsupportedProblemError(
            f"fbsde: the stationary policy was trained for parameters in [{box[0].tolist()}, "
            f"{box[1].tolist()}] (the OCP's row +- parameter_spread); {row.tolist()} is outside, where it "
            "would extrapolate. Build a solver with a wider parameter_spread and train it."
        )
    return row


def parameter_refusal(stationary: bool, first_sample: bool) -> UnsupportedProblemError:
    """Why a policy that does not take the parameters as an input refuses a new table, and what to build instead."""
    if stationary:
        return UnsupportedProblemError(
            "fbsde cannot change its parameter table at run time: this stationary policy does not take the "
            "parameters as an input (it was built without parameter_spread, so it was trained for the OCP's own "
            "row). Build FBSDESolver(ocp, parameter_spread=...) and train it: its policy takes p as an input and "
            "follows set_parameter_values within that box without retraining."
        )
    if first_sample:
        return UnsupportedProblemError(
            "fbsde cannot change its parameter table at run time: this time-invariant problem's policy (the "
            "first-sample law of the phased policy) was trained for the OCP's own row. Build "
            "FBSDESolver(ocp, time_invariant_policy='stationary', parameter_spread=...) and train it: its "
            "policy takes p as an input and follows set_parameter_values within that box."
        )
    return UnsupportedProblemError(
        "fbsde cannot change its parameter table at run time: the policy (and V(x0)) was trained for the "
        "reference of the OCP it was built on, and would not track another. Build a solver per reference, "
        "FBSDESolver(OCP(..., parameter_values=table)), and train it (or load a checkpoint made for it)."
    )


# ---------------------------------------------------------------------- the network
class StationaryNetwork(PolicyNetwork):
    """``V(x0)`` and the stationary value gradient ``Vx(x)``: an MLP of the normalised state, no phase clock.

    The methods the training loop calls are those of :class:`~solvers.fbsde.network.FBSDENetwork`:
    :meth:`initial_hidden` returns an empty state and :meth:`step` ignores the sample ``k``.

    Parameters
    ----------
    nx : int
        Input (state) dimension; ``nx + np`` where the policy takes the parameters.
    hidden : int
        Width of the MLP's two tanh layers.
    value_hidden : int
        Width of the two hidden layers of the ``V(x0)`` network.
    N : int
        Samples of the horizon it is trained over (kept for the training loop; not an input).
    head : {"affine", "lstm"}
        ``affine``: the MLP plus one affine skip, scaled by ``vx_scale``; ``lstm`` (the option's
        name for "no skip"): the MLP alone, unscaled.
    """

    kind = NETWORK_KIND
    on_policy_starts = True

    def __init__(self, nx: int, hidden: int, value_hidden: int, N: int, head: str = "affine") -> None:
        super().__init__(nx)
        if head not in ("affine", "lstm"):
            raise ValueError(f"head must be 'affine' or 'lstm'; got {head!r}")
        self.nx, self.hidden, self.value_hidden, self.N = int(nx), int(hidden), int(value_hidden), int(N)
        self.head_kind = head
        H = self.hidden
        self.layer1 = nn.Linear(nx, H)
        self.layer2 = nn.Linear(H, H)
        self.head = nn.Linear(H, nx)
        with torch.no_grad():
            if head == "affine":
                # The skip carries the start law; a zero last layer makes the start exactly that law.
                self.head.weight.zero_()
            else:
                self.head.weight.mul_(0.1)
            self.head.bias.zero_()
        if head == "affine":
            self.skip_A = nn.Parameter(torch.zeros(nx, nx))
            self.skip_b = nn.Parameter(torch.zeros(nx))
        self._add_value_network(nx, value_hidden)

    def initial_hidden(self, x0: torch.Tensor) -> torch.Tensor:
        """No recurrent state: an empty ``(B, 0)`` tensor, for the training loop's signature."""
        return x0.new_zeros((x0.shape[0], 0))

    def value_gradient(self, x: torch.Tensor) -> torch.Tensor:
        """``Vx(x)``, shape ``(B, nx)``."""
        z = self.normalise(x)
        Vx = self.head(torch.tanh(self.layer2(torch.tanh(self.layer1(z)))))
        if self.head_kind == "affine":
            Vx = (Vx + z @ self.skip_A.T + self.skip_b) * self.vx_scale
        return Vx

    def step(self, x: torch.Tensor, k: int, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``Vx(x)`` and the (empty) state unchanged; ``k`` is ignored (the policy is stationary)."""
        return self.value_gradient(x), state

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Load arrays in the layout of :meth:`arrays` (names and shapes must match)."""
        state = {}
        for key, value in self.state_dict().items():
            if key not in arrays:
                raise KeyError(f"array {key!r} is missing (not a stationary network's checkpoint?)")
            arr = np.asarray(arrays[key])
            if tuple(arr.shape) != tuple(value.shape):
                raise ValueError(f"array {key!r} has shape {arr.shape}; expected {tuple(value.shape)}")
            state[key] = torch.as_tensor(arr, dtype=value.dtype, device=value.device)
        self.load_state_dict(state)


# ---------------------------------------------------------------------- its start
def stationary_start(ocp: OCP, opts: FBSDEOptions, control: tuple[Any, bool], planner: Any = None) -> SkipStart | None:
    """The stationary law the skip starts at (the first-sample LQR law), or ``None`` for a zero start.

    It is laid out as the calibration's pilot reads a law: ``K0`` and ``k0`` at every sample.

    The phased start of :func:`~solvers.fbsde.training.skip_start` on the horizon as one phase
    (:func:`phased_twin`), at its sample 0: the Riccati gain of an exactly linear-quadratic problem
    with a constant control map, else the time-varying LQR gain about the ``reference_solver``
    plan from the nominal start; ``skip_init`` chooses as there.

    Raises
    ------
    UnsupportedProblemError
        For ``skip_init="riccati"`` or ``"tvlqr"`` where it cannot apply, saying what to use instead.
    """
    start = skip_start(phased_twin(ocp), opts, control, planner)
    if start is None:
        return None
    M = start.M if start.M.ndim == 2 else start.M[0]  # a state-dependent map: at the plan's start
    K0, k0 = start.K[0], start.k[0]
    K, k = np.broadcast_to(K0, (ocp.N, *K0.shape)).copy(), np.broadcast_to(k0, (ocp.N, *k0.shape)).copy()
    return SkipStart(K, k, M, start.kind, f"{start.note}: its gain at sample 0")


def stationary_skip(net: StationaryNetwork, start: SkipStart) -> None:
    """Set the one affine skip to the law ``u = K0 x + k0``: ``Vx = M^+ (K0 x + k0)`` in normalised units.

    Call after :func:`~solvers.fbsde.calibration.calibrate` (it sets the normalisation and ``vx_scale``).
    """
    Mp = np.linalg.pinv(np.asarray(start.M, dtype=float))  # (nx, nu)
    K0, k0 = start.K[0], start.k[0]
    mean = net.x_mean.detach().cpu().numpy().astype(float)
    scale = net.x_scale.detach().cpu().numpy().astype(float)
    vs = net.vx_scale.detach().cpu().numpy().astype(float)
    A = (Mp @ K0) * scale[None, :] / vs[:, None]
    b = (Mp @ (K0 @ mean + k0)) / vs
    with torch.no_grad():
        net.skip_A.copy_(torch.as_tensor(A, dtype=net.skip_A.dtype))
        net.skip_b.copy_(torch.as_tensor(b, dtype=net.skip_b.dtype))


# ---------------------------------------------------------------------- training
def _build(ocp: OCP, opts: FBSDEOptions) -> StationaryNetwork:
    return StationaryNetwork(ocp.nx, opts.network.hidden, opts.network.value_hidden, ocp.N, opts.network.head)


#: How :func:`~solvers.fbsde.training.train_policy` builds and starts a stationary network.
STATIONARY = NetworkKind(NETWORK_KIND, _build, stationary_start, stationary_skip)
