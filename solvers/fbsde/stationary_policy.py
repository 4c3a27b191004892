"""The stationary policy in use: :class:`StationaryPolicy` (its evaluation paths) and :class:`StationaryController`.

The network, its training problem and its start are :mod:`solvers.fbsde.stationary`; this module
turns trained weights into controls: in float64 numpy (:class:`StationaryNumpyPolicy`, the
controller's path), in torch, as a CasADi function, and as a receding feedback controller.
"""

from __future__ import annotations

import copy
import logging
import math
from typing import Any

import casadi as ca
import numpy as np
import torch

from ocp_toolbox.contract.controllers import Controller
from ocp_toolbox.contract.solution import safe_control
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import (
    InvalidInputError,
    SolverOptionError,
)
from ocp_toolbox.model.problem import OCP

from .model import TORCH_DTYPES, TorchProblem, constant_control_matrix, control_map
from .stationary import StationaryNetwork

__all__ = ["StationaryNumpyPolicy", "StationaryPolicy", "StationaryController"]

_WHO = "fbsde"
_SAFE = "; applying the safe control (zero projected onto the box)"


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
