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

import copy
import logging
import math
from typing import Any

import casadi as ca
import numpy as np
import torch
from torch import nn

from ocp_toolbox.contract.controllers import Controller
from ocp_toolbox.contract.solution import safe_control
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import (
    InvalidInputError,
    SolverOptionError,
    UnsupportedProblemError,
)
from ocp_toolbox.model.problem import OCP

from .model import TORCH_DTYPES, TorchProblem, constant_control_matrix, control_map
from .network import PolicyNetwork
from .options import FBSDEOptions
from .training import NetworkKind, SkipStart, skip_start

__all__ = [
    "NETWORK_KIND",
    "StationaryNetwork",
    "StationaryPolicy",
    "StationaryNumpyPolicy",
    "StationaryController",
    "check_stationary_problem",
    "parameter_box",
    "training_ocp",
    "phased_twin",
    "stationary_start",
    "stationary_skip",
]

#: The checkpoint header's ``network`` of a stationary policy (a header without the key is an LSTM one).
NETWORK_KIND = "stationary"

logger = logging.getLogger("ocp_toolbox")

_WHO = "fbsde"
_SAFE = "; applying the safe control (zero projected onto the box)"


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
    spread = opts.parameter_spread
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
    box = parameter_box(ocp, opts.parameter_spread)
    if box is None:
        return ocp
    return ocp.cached(("fbsde-augmented", tuple(box[0]), tuple(box[1])), lambda: _derived_ocp(ocp, box, False))


def phased_twin(ocp: OCP) -> OCP:
    """``ocp`` (time-invariant) as one phase of its horizon: the same costs, the terminal cost at its end, no reset.

    A horizon from sample 0 of ``ocp`` is exactly that phase, so the time-varying LQR about a plan
    (which needs a phase to cover) is computed on it.
    """
    return ocp.cached("fbsde-phased-twin", lambda: _derived_ocp(ocp, None, True))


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

    Call after :func:`~solvers.fbsde.learner.calibrate` (it sets the normalisation and ``vx_scale``).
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
    return StationaryNetwork(ocp.nx, opts.hidden, opts.value_hidden, ocp.N, opts.head)


#: How :func:`~solvers.fbsde.training.train_policy` builds and starts a stationary network.
STATIONARY = NetworkKind(NETWORK_KIND, _build, stationary_start, stationary_skip)


# ---------------------------------------------------------------------- evaluation
class StationaryNumpyPolicy:
    """The stationary policy in float64 numpy: the normalisation, the skip and a constant ``M`` folded in.

    ``u = clip(Wa a2 + Wx x + c, lb, ub)`` with ``a2 = tanh(W2 tanh(W1 x + b1) + b2)`` (for a
    state-dependent ``M(x)``: ``Vx`` the same way, then ``M(x) Vx``). Where the policy takes the
    parameters, the input is ``[x; p]`` with ``p`` read from the shared ``parameter`` vector at
    every call (so a change at run time reaches every evaluator made earlier).

    Parameters
    ----------
    arrays : dict of str to ndarray
        The network's arrays (:meth:`StationaryNetwork.arrays`).
    M : ndarray, shape (nu, n_in), or None
        Constant ``-1/2 R^{-1} G^T`` of the training problem; ``None`` when it depends on the state.
    M_fun : callable or None
        ``x_in -> M(x_in)`` (CasADi) for a state-dependent control matrix.
    u_lb, u_ub : ndarray
        The control box.
    nx : int
        The problem's state dimension (the input is ``nx + len(parameter)``).
    parameter : ndarray or None
        The parameter vector the policy reads (shared, changed in place), or ``None``.
    """

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        M: np.ndarray | None,
        M_fun: Any,
        u_lb: np.ndarray,
        u_ub: np.ndarray,
        nx: int,
        parameter: np.ndarray | None,
    ) -> None:
        a = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
        mean, scale = a["x_mean"], a["x_scale"]
        self.n_in = mean.shape[0]
        self.nx, self.parameter = int(nx), parameter
        self.W1 = np.ascontiguousarray(a["layer1.weight"] / scale[None, :])
        self.b1 = a["layer1.bias"] - a["layer1.weight"] @ (mean / scale)
        self.W2, self.b2 = a["layer2.weight"], a["layer2.bias"]
        vs = a["vx_scale"]
        head_W, head_b = a["head.weight"] * vs[:, None], a["head.bias"] * vs
        if "skip_A" in a:
            A = a["skip_A"] / scale[None, :] * vs[:, None]
            c = (a["skip_b"] - a["skip_A"] @ (mean / scale)) * vs
        else:
            A, c = np.zeros((self.n_in, self.n_in)), np.zeros(self.n_in)
        Mt = np.eye(self.n_in) if M is None else np.asarray(M, dtype=float)  # (nout, n_in)
        self.Wa = np.ascontiguousarray(Mt @ head_W)
        self.Wx = np.ascontiguousarray(Mt @ A)
        self.c = Mt @ (head_b + c)
        self.M_fun = M_fun
        self.nu = int(np.asarray(u_lb).shape[0])
        self.lb, self.ub = np.asarray(u_lb, dtype=float), np.asarray(u_ub, dtype=float)
        self.bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        self._x = np.zeros(self.n_in)

    def inputs(self, x: np.ndarray) -> np.ndarray:
        """The network's input for states ``x`` ``(nx,)`` or ``(B, nx)``: ``x``, or ``[x; p]``."""
        if self.parameter is None:
            return x
        if x.ndim == 1:
            xin = self._x
            xin[: self.nx] = x
            xin[self.nx :] = self.parameter
            return xin
        return np.concatenate([x, np.broadcast_to(self.parameter, (x.shape[0], self.parameter.shape[0]))], 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``u`` for ``x`` ``(nx,)`` or ``(B, nx)`` (a new array)."""
        xin = self.inputs(x)
        a = np.tanh(xin @ self.W1.T + self.b1)
        a = np.tanh(a @ self.W2.T + self.b2)
        out = a @ self.Wa.T + xin @ self.Wx.T + self.c
        if self.M_fun is not None:
            if xin.ndim == 1:
                out = np.asarray(self.M_fun(xin), dtype=float).reshape(self.nu, self.n_in) @ out
            else:
                Ms = np.stack([np.asarray(self.M_fun(r), dtype=float).reshape(self.nu, self.n_in) for r in xin])
                out = np.einsum("bij,bj->bi", Ms, out)
        if self.bounded:
            out = np.clip(out, self.lb, self.ub)
        return out


class StationaryPolicy:
    """The stationary policy of a trained :class:`StationaryNetwork` on its problem, with its evaluation paths.

    The counterpart of :class:`~solvers.fbsde.policy.TrainedPolicy` for a time-invariant problem.

    Parameters
    ----------
    network : StationaryNetwork
        The weights (float64, CPU); read, never changed.
    ocp : OCP
        The time-invariant problem.
    train_ocp : OCP
        The problem it was trained on (:func:`training_ocp`: ``ocp``, or its ``[x; p]`` form).
    evaluation : {"auto", "bridge"}
    parameter : ndarray or None
        The parameter vector the policy reads where it takes ``p`` (shared with the solver, changed in place).
    status : Status
        What a finite control reports (``SOLVED``, ``SOLVED_INACCURATE``, ``NOT_SOLVED``).
    value_floor : float
        Lower bound of ``V(x0)``.
    """

    def __init__(
        self,
        network: StationaryNetwork,
        ocp: OCP,
        train_ocp: OCP,
        evaluation: str = "auto",
        parameter: np.ndarray | None = None,
        status: Status = Status.SOLVED,
        value_floor: float = -math.inf,
    ) -> None:
        self.network, self.ocp, self.train_ocp = network, ocp, train_ocp
        self.N = ocp.N
        self.evaluation = evaluation
        self.parameter = parameter
        self.status = status
        self.value_floor = float(value_floor)
        self.M_fun, self.M_constant = control_map(train_ocp)
        self.M = constant_control_matrix(train_ocp, self.M_fun, self.M_constant)
        self._numpy: StationaryNumpyPolicy | None = None
        self._torch: dict[str, tuple[StationaryNetwork, TorchProblem]] = {}

    def inputs(self, x: Any) -> np.ndarray:
        """``x`` ``(nx,)``/``(B, nx)`` as the network's input (with the parameters appended where it takes them)."""
        x = np.asarray(x, dtype=float)
        if self.parameter is None:
            return x
        return np.concatenate([x, np.broadcast_to(self.parameter, (*x.shape[:-1], self.parameter.shape[0]))], -1)

    def numpy(self) -> StationaryNumpyPolicy:
        """A numpy evaluator (built once; a copy with its own buffer is handed out)."""
        if self._numpy is None:
            self._numpy = StationaryNumpyPolicy(
                self.network.arrays(),
                self.M,
                None if self.M_constant else self.M_fun,
                self.ocp.u_lb,
                self.ocp.u_ub,
                self.ocp.nx,
                self.parameter,
            )
        new = copy.copy(self._numpy)
        new._x = np.zeros(new.n_in)
        return new

    def compiled(self, required: bool = False) -> None:
        """No compiled C path for the stationary policy: ``None``, or with ``required`` the error saying what to use."""
        if required:
            raise SolverOptionError(
                "fbsde: the stationary policy (time-invariant problem) has no compiled C path; use backend='numpy' "
                "(one state) or 'torch' (batches), or policy_function() for a CasADi Function to code-generate."
            )
        return None

    def torch(self, device: Any = "cpu") -> tuple[StationaryNetwork, TorchProblem]:
        """The network and the torch view of the training problem on ``device`` (float64, built once per device)."""
        key = str(device)
        if key not in self._torch:
            net = copy.deepcopy(self.network).to(device=torch.device(device), dtype=torch.float64).eval()
            self._torch[key] = (net, TorchProblem(self.train_ocp, torch.float64, device, self.evaluation))
        return self._torch[key]

    def casadi_function(self, name: str = "fbsde_policy") -> ca.Function:
        """The policy as a CasADi ``Function``: ``(x) -> u``, or ``(x, p) -> u`` where it takes the parameters."""
        a = self.network.arrays()
        n_in = a["x_mean"].shape[0]
        x = ca.MX.sym("x", self.ocp.nx)
        p = ca.MX.sym("p", n_in - self.ocp.nx)
        xin = ca.vertcat(x, p) if self.parameter is not None else x
        z = (xin - ca.DM(a["x_mean"])) / ca.DM(a["x_scale"])
        h = ca.tanh(ca.mtimes(ca.DM(a["layer1.weight"]), z) + ca.DM(a["layer1.bias"]))
        h = ca.tanh(ca.mtimes(ca.DM(a["layer2.weight"]), h) + ca.DM(a["layer2.bias"]))
        Vx = ca.mtimes(ca.DM(a["head.weight"]), h) + ca.DM(a["head.bias"])
        if "skip_A" in a:
            Vx = (Vx + ca.mtimes(ca.DM(a["skip_A"]), z) + ca.DM(a["skip_b"])) * ca.DM(a["vx_scale"])
        u = ca.mtimes(self.M_fun(xin), Vx)
        lb, ub = np.asarray(self.ocp.u_lb, dtype=float), np.asarray(self.ocp.u_ub, dtype=float)
        if np.isfinite(lb).any() or np.isfinite(ub).any():
            u = ca.fmin(ca.fmax(u, ca.DM(lb)), ca.DM(ub))
        if self.parameter is not None:
            return ca.Function(name, [x, p], [u], ["x", "p"], ["u"])
        return ca.Function(name, [x], [u], ["x"], ["u"])

    def value(self, x0: Any) -> Any:
        """The learned ``V(x0)`` (at the parameters in effect), ``float`` or ``(B,)``."""
        x = self.ocp.check_state(x0, batch=True)
        xin = self.inputs(np.atleast_2d(x))
        with torch.no_grad():
            v = self.network.value(torch.as_tensor(xin, dtype=torch.float64)).numpy()
        v = np.maximum(v, self.value_floor)
        return float(v[0]) if x.ndim == 1 else v


class StationaryController(Controller):
    """Stationary feedback ``u = ctrl(x, k)``: the same control for the same state at every ``k``.

    Made by :meth:`FBSDESolver.controller` for a time-invariant problem.

    Parameters
    ----------
    policy : StationaryPolicy
    backend : {"auto", "numpy", "torch", "compiled"}
        ``auto``: numpy for one state, torch for batches; ``numpy`` / ``torch`` force one path.
        ``compiled`` is refused (there is no compiled C path for this policy; the error says what to use).
    device : str, optional
        Device of the torch path.
    batch_dtype : {"float64", "float32"}
        Arithmetic of the torch path.

    Notes
    -----
    The controller keeps no state between calls; :meth:`reset` only clears :attr:`last_status`.
    A row whose control is not finite gets the safe control (zero projected onto the box),
    flagged ``SAFE_FALLBACK``.
    """

    logger = logging.getLogger("ocp_toolbox.solvers.fbsde")

    def __init__(
        self, policy: StationaryPolicy, backend: str = "auto", device: str | None = None, batch_dtype: str = "float64"
    ) -> None:
        if backend not in ("auto", "numpy", "torch", "compiled"):
            raise SolverOptionError(
                f"fbsde: controller backend must be one of auto, numpy, torch, compiled; got {backend!r}."
            )
        if backend == "compiled":
            policy.compiled(required=True)  # raises, saying what to use instead
        if batch_dtype not in TORCH_DTYPES:
            raise SolverOptionError(f"fbsde: batch_dtype must be 'float64' or 'float32'; got {batch_dtype!r}.")
        self.trained_policy = policy
        self.ocp = policy.ocp
        self.N = self.ocp.N
        self.backend = backend
        self.single_path = "torch" if backend == "torch" else "numpy"
        self.policy = policy.numpy()
        self._dtype = TORCH_DTYPES[batch_dtype]
        self._device = torch.device(device or "cpu")
        self._net: StationaryNetwork | None = None
        self._prob: TorchProblem | None = None
        self._safe = safe_control(self.ocp)
        self._ok1 = (policy.status,)
        self.last_status: tuple[Status, ...] = ()

    def reset(self) -> None:
        """Nothing to forget (the policy keeps no state); clears :attr:`last_status`."""
        self.last_status = ()

    def _call_torch(self, xs: np.ndarray) -> np.ndarray:
        if self._net is None:
            net, self._prob = self.trained_policy.torch(self._device)
            self._net = copy.deepcopy(net).to(dtype=self._dtype) if self._dtype != torch.float64 else net
        prob = self._prob
        assert prob is not None
        with torch.no_grad():
            xin = torch.as_tensor(self.trained_policy.inputs(xs), dtype=self._dtype, device=self._device)
            Vx = self._net.value_gradient(xin)
            if self._dtype != torch.float64:
                Vx = Vx.to(torch.float64)
            u = prob.control(xin.to(torch.float64), Vx)
        return u.cpu().numpy().astype(np.float64)

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` ``(nx,)`` or ``(B, nx)``; ``k`` (the global sample) does not change it."""
        xs = np.asarray(x, dtype=np.float64)
        if xs.ndim not in (1, 2) or xs.shape[-1] != self.ocp.nx:
            raise InvalidInputError(f"fbsde: x must be ({self.ocp.nx},) or (B, {self.ocp.nx}); got shape {xs.shape}.")
        rows = 1 if xs.ndim == 1 else xs.shape[0]
        if self.backend == "torch" or (self.backend == "auto" and rows > 1):
            u = self._call_torch(xs if xs.ndim == 2 else xs[None, :])
            if xs.ndim == 1:
                u = u[0]
        else:
            with np.errstate(invalid="ignore", over="ignore"):  # a non-finite control is answered below
                u = self.policy(xs)
        bad = ~np.isfinite(u.reshape(rows, -1)).all(-1)
        if bad.any():
            u.reshape(rows, -1)[bad] = self._safe
            self.last_status = tuple(Status.SAFE_FALLBACK if b else self._ok1[0] for b in bad)
            self.log_fallback(Status.SAFE_FALLBACK, "the policy's control is not finite", int(k), _SAFE)
            return u
        self.last_status = self._ok1 * rows
        return u
