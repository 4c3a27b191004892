"""Feedback from a trained FBSDE network: a fused numpy path and a batched torch path.

The policy is stateful over a phase: at every phase start (``k % N == 0``), or on the
first call after :meth:`FBSDEController.reset`, the LSTM's hidden state is initialised
from the state ``H0(x)``; every call then advances the cell by one sample and returns
``u = clip(-1/2 R^{-1} G(x)^T Vx, lb, ub)``.

The numpy path folds the input normalisation, the phase-time feature, the biases and (for
a constant control matrix) the value-gradient head and ``-1/2 R^{-1} G^T`` into two
matrices, evaluates all four gates with one logistic call (``tanh(a) = 2 sigmoid(2a) - 1``
for the cell gate) and works in preallocated buffers: about fifteen numpy calls per sample.
The torch path evaluates the network as it was trained. Both give the same numbers to
float64 rounding.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ocp_toolbox.solver import Controller, safe_control
from ocp_toolbox.status import Status

if TYPE_CHECKING:  # pragma: no cover
    from .solver import FBSDESolver

__all__ = ["FBSDEController", "NumpyPolicy"]

_BACKENDS = ("auto", "numpy", "torch")


try:  # one C ufunc for the logistic function; numpy's exp-based fallback otherwise
    from scipy.special import expit as _expit
except ImportError:  # pragma: no cover - scipy comes with qpsolvers
    _expit = None


class NumpyPolicy:
    """The trained policy as fused float64 numpy arrays, with buffers for a batch of ``B`` rows.

    The work vector of each row is ``v = [x, tau_k, 1, h]``: one matrix product gives every
    gate's pre-activation (normalisation, phase time and bias folded into the weights), one
    logistic call gives all four gates (the cell gate as ``tanh(a) = 2 sigmoid(2a) - 1``),
    and one more product gives the control (value-gradient head and ``-1/2 R^{-1} G^T``
    folded together when ``G`` is constant).

    Parameters
    ----------
    arrays : dict of str to ndarray
        The network's arrays (:meth:`FBSDENetwork.arrays`).
    N : int
        Samples per phase.
    M : ndarray, shape (nu, nx), optional
        Constant ``-1/2 R^{-1} G^T``; ``None`` when it depends on the state (then ``M_fun``).
    M_fun : callable, optional
        ``x -> M(x)`` (a CasADi function) for a state-dependent control matrix.
    u_lb, u_ub : ndarray
        Control box.
    """

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        N: int,
        M: np.ndarray | None,
        M_fun: Any,
        u_lb: np.ndarray,
        u_ub: np.ndarray,
    ) -> None:
        a = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
        self.N = int(N)
        mean, scale = a["x_mean"], a["x_scale"]
        W, b = a["cell.weight"], a["cell.bias"]
        nx = mean.shape[0]
        H = W.shape[1] // 4
        self.nx, self.H = nx, H
        self.nv = nx + 2 + H
        # Rows of the fused gate matrix: x, tau, 1, h.
        Wg = np.vstack([W[:nx] / scale[:, None], W[nx], b - (mean / scale) @ W[:nx], W[nx + 1 :]])
        Wg[:, 3 * H :] *= 2.0  # cell gate: tanh(a) = 2 sigmoid(2 a) - 1
        self.use_expit = _expit is not None
        if not self.use_expit:
            Wg = -Wg  # exp(-a) from one product
        self.W = np.ascontiguousarray(Wg)
        self.taus = [2.0 * i / self.N - 1.0 for i in range(self.N)]
        self.init_W = np.ascontiguousarray((a["init.weight"] / scale).T)  # (nx, 2H)
        self.init_b = a["init.bias"] - (mean / scale) @ a["init.weight"].T
        head_W, head_b = a["head.weight"], a["head.bias"]
        self.M_fun = M_fun
        if M is not None:
            oW, ob = head_W.T @ M.T, head_b @ M.T  # (H, nu), (nu,)
        else:
            oW, ob = head_W.T, head_b  # Vx
        Wout = np.zeros((self.nv, oW.shape[1]))
        Wout[nx + 1] = ob
        Wout[nx + 2 :] = oW
        self.Wout = np.ascontiguousarray(Wout)
        self.nu = int(u_lb.shape[0])
        self.lb, self.ub = np.asarray(u_lb, dtype=float), np.asarray(u_ub, dtype=float)
        self.bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        self.rows = 0
        self.allocate(1)

    def allocate(self, rows: int) -> None:
        """(Re)allocate the buffers for ``rows`` states; forgets the hidden state."""
        H, nx = self.H, self.nx
        self.rows = int(rows)
        self.v = np.zeros((rows, self.nv))
        self.v[:, nx + 1] = 1.0
        self.x = self.v[:, :nx]
        self.h = self.v[:, nx + 2 :]
        self.c = np.zeros((rows, H))
        self.gates = np.zeros((rows, 4 * H))
        self.tmp = np.zeros((rows, H))
        self.out = np.zeros((rows, self.Wout.shape[1]))
        self.i, self.f, self.o, self.g = (self.gates[:, j * H : (j + 1) * H] for j in range(4))
        self.started = False
        # Views for the single-state path (1-D, no per-call reshapes).
        self.v1, self.x1, self.h1, self.c1 = self.v[0], self.x[0], self.h[0], self.c[0]
        self.gates1, self.tmp1, self.out1 = self.gates[0], self.tmp[0], self.out[0]
        self.i1, self.f1, self.o1, self.g1 = self.i[0], self.f[0], self.o[0], self.g[0]

    def start(self, x: np.ndarray) -> None:
        """Initialise the hidden state from the phase's initial state(s) ``x`` ``(rows, nx)``."""
        a = x @ self.init_W + self.init_b
        np.tanh(a[:, : self.H], out=self.h)
        self.c[...] = a[:, self.H :]
        self.started = True

    def _sigmoid(self, g: np.ndarray) -> None:
        if self.use_expit:
            _expit(g, out=g)
        else:
            np.exp(g, out=g)
            g += 1.0
            np.reciprocal(g, out=g)

    def step1(self, x: np.ndarray, k: int) -> np.ndarray:
        """One sample for a single state ``x`` ``(nx,)`` (buffers of 1 row); returns ``u`` ``(nu,)`` (a buffer)."""
        v = self.v1
        v[: self.nx] = x
        v[self.nx] = self.taus[k]
        g = self.gates1
        np.dot(v, self.W, out=g)
        self._sigmoid(g)
        gg, c, t = self.g1, self.c1, self.tmp1
        gg *= 2.0
        gg -= 1.0
        c *= self.f1
        np.multiply(self.i1, gg, out=t)
        c += t
        np.tanh(c, out=t)
        np.multiply(self.o1, t, out=self.h1)
        out = self.out1
        np.dot(v, self.Wout, out=out)
        if self.M_fun is not None:
            out = np.asarray(self.M_fun(x), dtype=float).reshape(self.nu, self.nx) @ out
        if self.bounded:
            np.minimum(out, self.ub, out=out)
            np.maximum(out, self.lb, out=out)
        return out

    def step(self, x: np.ndarray, k: int) -> np.ndarray:
        """One sample for states ``x`` ``(rows, nx)``; returns ``u`` ``(rows, nu)`` (a buffer)."""
        self.x[...] = x
        self.v[:, self.nx] = self.taus[k]
        g = self.gates
        np.dot(self.v, self.W, out=g)
        self._sigmoid(g)
        self.g *= 2.0
        self.g -= 1.0
        self.c *= self.f
        np.multiply(self.i, self.g, out=self.tmp)
        self.c += self.tmp
        np.tanh(self.c, out=self.tmp)
        np.multiply(self.o, self.tmp, out=self.h)
        out = self.out
        np.dot(self.v, self.Wout, out=out)
        if self.M_fun is not None:
            Ms = np.stack([np.asarray(self.M_fun(row), dtype=float).reshape(self.nu, self.nx) for row in x])
            out = np.einsum("bij,bj->bi", Ms, out)
        if self.bounded:
            np.minimum(out, self.ub, out=out)
            np.maximum(out, self.lb, out=out)
        return out


class FBSDEController(Controller):
    """Stateful feedback ``u = ctrl(x, k)`` of a trained :class:`~solvers.fbsde.FBSDESolver`.

    Parameters
    ----------
    solver : FBSDESolver
    backend : {"auto", "numpy", "torch"}
        ``auto``: the fused numpy path for a single state (``(nx,)`` or ``(1, nx)``) and the
        torch path for batches. ``numpy`` / ``torch`` force one path for every call.
    device : str, optional
        Device of the torch path (default CPU).

    Notes
    -----
    The hidden state is re-initialised from ``x`` whenever ``k % N == 0``, on the first call
    after :meth:`reset`, and when the batch size changes. Calls are expected at consecutive
    samples within a phase (as :func:`ocp_toolbox.simulate` makes them).
    """

    def __init__(self, solver: FBSDESolver, backend: str = "auto", device: str | None = None) -> None:
        from ocp_toolbox.errors import SolverOptionError

        if backend not in _BACKENDS:
            raise SolverOptionError(
                f"fbsde: controller backend must be one of {', '.join(_BACKENDS)}; got {backend!r}."
            )
        self.solver = solver
        self.ocp = solver.ocp
        self.N = self.ocp.N
        self.backend = backend
        self.policy = solver.numpy_policy()
        self._torch_device = torch.device(device or "cpu")
        self._net = None
        self._prob = None
        self._safe = safe_control(self.ocp)
        self._ok1 = (Status.SOLVED,)
        self._single_numpy = backend != "torch"
        self._ok = {1: self._ok1}
        self.reset()

    def reset(self) -> None:
        """Forget the hidden state; the next call starts a phase from its state."""
        self.policy.started = False
        self._state: tuple[torch.Tensor, torch.Tensor] | None = None
        self.last_status = ()

    # ------------------------------------------------------------------ paths
    def _torch(self) -> tuple[Any, Any]:
        if self._net is None:
            self._net, self._prob = self.solver.torch_policy(self._torch_device)
        return self._net, self._prob

    def _call_torch(self, xs: np.ndarray, k: int) -> np.ndarray:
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
        if type(x) is np.ndarray and x.ndim == 1 and self._single_numpy:
            # The hot path: one state, fused numpy, no conversions.
            pol = self.policy
            if pol.rows != 1:
                pol.allocate(1)
            i = k % self.N
            if i == 0 or not pol.started:
                pol.start(x[None, :])
            out = pol.step1(x, i)
            total = sum(out.tolist())
            if total - total != 0.0:  # NaN or inf anywhere
                self.last_status = (Status.SAFE_FALLBACK,)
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
            ok = self._ok[rows] = (Status.SOLVED,) * rows
        if not np.isfinite(u).all():
            bad = ~np.isfinite(u.reshape(rows, -1)).all(-1)
            u.reshape(rows, -1)[bad] = self._safe
            self.last_status = tuple(Status.SAFE_FALLBACK if b else Status.SOLVED for b in bad)
            return u
        self.last_status = ok
        return u
