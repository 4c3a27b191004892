"""Stateful feedback from a trained FBSDE policy: :class:`FBSDEController` over a :class:`TrainedPolicy`.

The policy is stateful over a phase: at every phase start (``k % N == 0``), or on the
first call after :meth:`FBSDEController.reset`, the LSTM's hidden state is initialised
from the state ``H0(x)``; every call then advances the cell by one sample and returns
``u = clip(-1/2 R^{-1} G(x)^T Vx, lb, ub)``. The controller picks an evaluation path per
call (compiled C or fused numpy for one state, fused torch for batches; see
:mod:`solvers.fbsde.fused` and :mod:`solvers.fbsde.export`) and never hands out a
non-finite control. It depends on the policy object only, not on the solver that trained it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from ocp_toolbox.contract.controllers import Controller
from ocp_toolbox.contract.solution import safe_control
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

from .fused import NumpyPolicy, TorchBatchPolicy
from .model import TORCH_DTYPES
from .policy import TrainedPolicy

__all__ = ["FBSDEController", "FirstSampleController", "BACKENDS"]

#: The controller's evaluation paths (``backend=``).
BACKENDS = ("auto", "numpy", "torch", "compiled")

_SAFE = "; applying the safe control (zero projected onto the box)"


class FBSDEController(Controller):
    """Stateful feedback ``u = ctrl(x, k)`` of a trained policy (made by :meth:`FBSDESolver.controller`).

    Parameters
    ----------
    policy : TrainedPolicy
        The weights and their evaluation paths (:attr:`FBSDESolver.policy`).
    backend : {"auto", "compiled", "numpy", "torch"}
        ``auto``: for a single state (``(nx,)`` or ``(1, nx)``) the policy compiled to C
        (:mod:`solvers.fbsde.export`; where no C compiler is found or the build fails, the
        fused numpy path), for batches the torch path. ``compiled`` requires the C path for
        single states (an error if it cannot be built); ``numpy`` / ``torch`` force one
        path for every call.
    device : str, optional
        Device of the torch path (default CPU).
    batch_dtype : {"float64", "float32"}
        Arithmetic of the batched torch path (float32: faster, agrees to about 1e-6).

    Attributes
    ----------
    single_path : str
        The path single states take: ``"compiled"``, ``"numpy"`` or ``"torch"``.
    trained_policy : TrainedPolicy
        The policy this controller evaluates.
    policy : NumpyPolicy
        This controller's own fused numpy evaluator (its buffers hold the hidden state).

    Notes
    -----
    The hidden state is re-initialised from ``x`` whenever ``k % N == 0``, on the first call
    after :meth:`reset`, and when the batch size changes. Calls are expected at consecutive
    samples within a phase (as :func:`ocp_toolbox.simulate` makes them).
    """

    #: Where the controller logs its fallbacks (see :meth:`~ocp_toolbox.Controller.log_fallback`).
    logger = logging.getLogger("ocp_toolbox.solvers.fbsde")

    def __init__(
        self,
        policy: TrainedPolicy,
        backend: str = "auto",
        device: str | None = None,
        batch_dtype: str = "float64",
    ) -> None:
        if not isinstance(policy, TrainedPolicy):
            raise SolverOptionError(
                f"FBSDEController takes a TrainedPolicy; got {type(policy).__name__}. "
                "Make controllers with FBSDESolver.controller()."
            )
        if backend not in BACKENDS:
            raise SolverOptionError(f"fbsde: controller backend must be one of {', '.join(BACKENDS)}; got {backend!r}.")
        if batch_dtype not in TORCH_DTYPES:
            raise SolverOptionError(f"fbsde: batch_dtype must be 'float64' or 'float32'; got {batch_dtype!r}.")
        self._batch_dtype = TORCH_DTYPES[batch_dtype]
        self.trained_policy = policy
        self.ocp = policy.ocp
        self.N = self.ocp.N
        self.backend = backend
        self.policy: NumpyPolicy = policy.numpy()
        self._torch_device = torch.device(device or "cpu")
        self._net = None
        self._prob = None
        self._fused: TorchBatchPolicy | None = None
        self._restart = True
        self._safe = safe_control(self.ocp)
        self._ok1 = (policy.status,)  # SOLVED, or SOLVED_INACCURATE for a policy its training found poor
        self._single_numpy = backend != "torch"
        self._ok = {1: self._ok1}
        self._compiled = None
        if backend in ("auto", "compiled"):
            self._compiled = policy.compiled(required=backend == "compiled")
        self.single_path = "torch" if backend == "torch" else ("compiled" if self._compiled is not None else "numpy")
        self.reset()

    def reset(self) -> None:
        """Forget the hidden state; the next call starts a phase from its state."""
        self.policy.started = False
        if self._compiled is not None:
            self._compiled.started = False
        self._restart = True
        self._state: tuple[torch.Tensor, torch.Tensor] | None = None
        self.last_status = ()

    # ------------------------------------------------------------------ paths
    def _torch(self) -> tuple[Any, Any]:
        if self._net is None:
            self._net, self._prob = self.trained_policy.torch(self._torch_device)
        return self._net, self._prob

    def _call_torch(self, xs: np.ndarray, k: int) -> np.ndarray:
        if self._fused is None and self.policy.M_fun is None:
            self._fused = TorchBatchPolicy(self.policy, self._torch_device, self._batch_dtype)
        if self._fused is not None:
            fused = self._fused
            if fused.rows != xs.shape[0]:
                fused.allocate(xs.shape[0])
            if self._restart:
                fused.started = False
                self._restart = False
            return fused.step(xs, k % self.N)
        net, prob = self._torch()
        with torch.no_grad():
            x = torch.as_tensor(xs, dtype=prob.dtype, device=prob.device)
            if self._state is None or k % self.N == 0 or self._state[0].shape[0] != x.shape[0]:
                self._state = net.initial_hidden(x)
            Vx, self._state = net.step(x, k, self._state)
            u = prob.control(x, Vx)
        return u.cpu().numpy().astype(np.float64, copy=False)

    def _call_numpy(self, xs: np.ndarray, k: int) -> np.ndarray:
        pol = self.policy
        if xs.ndim == 1:
            if pol.rows != 1:
                pol.allocate(1)
            if not pol.started or k % self.N == 0:
                pol.start(xs[None, :])
            return pol.step1(xs, k % self.N).copy()
        if pol.rows != xs.shape[0]:
            pol.allocate(xs.shape[0])
        if not pol.started or k % self.N == 0:
            pol.start(xs)
        return pol.step(xs, k % self.N).copy()

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` ``(nx,)`` or ``(B, nx)`` at global sample ``k``."""
        if type(x) is np.ndarray and self._single_numpy and (x.ndim == 1 or x.shape[0] == 1):
            # The hot path: one state, fused numpy, no conversions (a batch of one takes it too).
            if x.ndim == 2:
                u = self(x[0], k)
                return u[None, :]
            i = k % self.N
            comp = self._compiled
            if comp is not None:
                out = comp.step1(x, i, i == 0 or not comp.started)
                finite = comp.finite
            else:
                pol = self.policy
                if pol.rows != 1:
                    pol.allocate(1)
                if i == 0 or not pol.started:
                    pol.start(x[None, :])
                out = pol.step1(x, i)
                total = sum(out.tolist())
                finite = total - total == 0.0  # False for NaN or inf anywhere
            if not finite:
                self.last_status = (Status.SAFE_FALLBACK,)
                self.log_fallback(Status.SAFE_FALLBACK, "the policy's control is not finite", k, _SAFE)
                return self._safe.copy()
            self.last_status = self._ok1
            return out.copy()
        xs = np.asarray(x, dtype=np.float64)
        k = int(k)
        rows = 1 if xs.ndim == 1 else xs.shape[0]
        if self.backend == "torch" or (self.backend == "auto" and rows > 1):
            u = self._call_torch(xs if xs.ndim == 2 else xs[None, :], k)
            if xs.ndim == 1:
                u = u[0]
        else:
            u = self._call_numpy(xs, k)
        ok = self._ok.get(rows)
        if ok is None:
            ok = self._ok[rows] = self._ok1 * rows
        if not np.isfinite(u).all():
            bad = ~np.isfinite(u.reshape(rows, -1)).all(-1)
            u.reshape(rows, -1)[bad] = self._safe
            self.last_status = tuple(Status.SAFE_FALLBACK if b else self._ok1[0] for b in bad)
            self.log_fallback(Status.SAFE_FALLBACK, "the policy's control is not finite", k, _SAFE)
            return u
        self.last_status = ok
        return u


class FirstSampleController(Controller):
    """A phased policy's first-sample law applied receding: ``ctrl(x, k)`` is ``inner(x, 0)`` at every ``k``.

    The controller of a time-invariant problem with ``time_invariant_policy="first_sample"``:
    the phased policy was trained on the problem's horizon as one phase, and every call
    restarts its LSTM from the state (``k = 0`` is a phase start), so the same state gives the
    same control at any sample: the first control of the learned time-varying policy, which
    is what a receding-horizon controller applies.

    Parameters
    ----------
    inner : FBSDEController
        The phased controller of the horizon's policy.
    """

    def __init__(self, inner: FBSDEController) -> None:
        self.inner = inner
        self.trained_policy = inner.trained_policy
        self.single_path = inner.single_path

    def reset(self) -> None:
        """Nothing is carried between calls; resets the inner controller."""
        self.inner.reset()

    @property
    def last_status(self) -> tuple[Status, ...]:  # type: ignore[override]
        """The inner controller's status of the last call."""
        return self.inner.last_status

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """The first-sample control for ``x`` (``(nx,)`` or ``(B, nx)``); ``k`` is ignored."""
        return self.inner(x, 0)
