"""The fused evaluation paths of a trained FBSDE network: numpy (one state or a batch) and torch (batches).

The policy is stateful over a phase: at a phase start the LSTM's hidden state is initialised
from the state ``H0(x)``; every step then advances the cell by one sample and returns
``u = clip(-1/2 R^{-1} G(x)^T Vx, lb, ub)``.

:func:`fused_arrays` folds the input normalisation, the phase-time feature, the biases and
(for a constant control matrix) the value-gradient head and ``-1/2 R^{-1} G^T`` into two
matrices per sample. :class:`NumpyPolicy` evaluates all four gates with one logistic call
(``tanh(a) = 2 sigmoid(2a) - 1`` for the cell gate) in preallocated buffers: about fifteen
numpy calls per sample. :class:`TorchBatchPolicy` is the same arithmetic in torch for
batches. Both give the numbers of the network as trained to float64 rounding.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

__all__ = ["NumpyPolicy", "TorchBatchPolicy", "fused_arrays"]


try:  # one C ufunc for the logistic function; numpy's exp-based fallback otherwise
    from scipy.special import expit as _expit
except ImportError:  # pragma: no cover - scipy comes with qpsolvers
    _expit = None


def fused_arrays(arrays: dict[str, np.ndarray], N: int, M: np.ndarray | None) -> dict[str, np.ndarray]:
    """Fold normalisation, phase time, biases, the affine skip and ``M`` into per-sample matrices.

    The work vector is ``v = [x, 1, h]`` (``nv = nx + 1 + H``). Returns

    ``gate`` ``(N, nv, 4H)``
        Gate pre-activations ``v @ gate[k]`` in the order ``f, i, o, g`` (``g`` doubled for
        ``tanh(a) = 2 sigmoid(2a) - 1`` is *not* applied: the cell gate is evaluated by tanh).
    ``out`` ``(N, nv, nout)``
        ``v_k' @ out[k]`` with ``v_k' = [x_k, 1, h_k]`` (after the cell update) gives ``u`` before
        clipping (``nout = nu``) for a constant ``M``, else ``Vx`` (``nout = nx``).
    ``init_W`` ``(nx, 2H)``, ``init_b`` ``(2H,)``
        ``H0``: ``a = x @ init_W + init_b``, ``h = tanh(a[:H])``, ``c = a[H:]``.
    """
    a = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    mean, scale = a["x_mean"], a["x_scale"]
    W, b = a["cell.weight"], a["cell.bias"]
    nx = mean.shape[0]
    H = W.shape[1] // 4
    order = np.concatenate([np.arange(H, 2 * H), np.arange(0, H), np.arange(2 * H, 4 * H)])  # i,f,o,g -> f,i,o,g
    Wx = (W[:nx] / scale[:, None])[:, order]
    Wt = W[nx][order]
    b0 = (b - (mean / scale) @ W[:nx])[order]
    Wh = W[nx + 1 :][:, order]
    nv = nx + 1 + H
    gate = np.empty((N, nv, 4 * H))
    for k in range(N):
        tau = 2.0 * k / N - 1.0
        gate[k, :nx] = Wx
        gate[k, nx] = b0 + tau * Wt
        gate[k, nx + 1 :] = Wh
    head_W, head_b = a["head.weight"], a["head.bias"]  # (nx, H), (nx,)
    if "skip_A" in a:
        A = a["skip_A"] / scale[None, None, :]  # Vx += A_k (x - mean) / scale + b_k
        c = a["skip_b"] - np.einsum("kij,j->ki", A, mean)
        vs = a.get("vx_scale", np.ones(nx))  # the affine head's output scale (LSTM part and skip)
        A, c = A * vs[None, :, None], c * vs[None, :]
        head_W, head_b = head_W * vs[:, None], head_b * vs
    else:
        A, c = np.zeros((N, nx, nx)), np.zeros((N, nx))
    Mt = np.eye(nx) if M is None else np.asarray(M, dtype=float).T  # (nx, nout)
    out = np.empty((N, nv, Mt.shape[1]))
    for k in range(N):
        out[k, :nx] = A[k].T @ Mt
        out[k, nx] = (head_b + c[k]) @ Mt
        out[k, nx + 1 :] = head_W.T @ Mt
    init_W = (a["init.weight"] / scale).T
    init_b = a["init.bias"] - (mean / scale) @ a["init.weight"].T
    return {"gate": gate, "out": out, "init_W": np.ascontiguousarray(init_W), "init_b": init_b, "H": np.array(H)}


class NumpyPolicy:
    """The trained policy as fused float64 numpy arrays, with buffers for a batch of ``B`` rows.

    Per sample ``k`` one matrix product ``[x, 1, h] @ gate[k]`` gives every gate's
    pre-activation (normalisation, phase time and biases folded in, see
    :func:`fused_arrays`), one logistic call the three sigmoid gates, one ``tanh`` the cell
    gate; ``[f, i] * [c, g]`` is one product over a contiguous block and ``c`` one sum;
    one more product ``[x, 1, h] @ out[k]`` gives the control (value-gradient head, affine
    skip and ``-1/2 R^{-1} G^T`` folded together when ``G`` is constant), and one clip.
    Batches are stored transposed (one column per state) so that every slice is contiguous.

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
        self.N = int(N)
        fused = fused_arrays(arrays, self.N, M)
        self.nx = int(fused["init_W"].shape[0])
        self.H = H = int(fused["H"])
        self.nv = self.nx + 1 + H
        self.use_expit = _expit is not None
        # Single-state matrices (v @ W) and batch matrices (W^T @ V), both contiguous.
        self.W = [np.ascontiguousarray(w) for w in fused["gate"]]
        self.Wout = [np.ascontiguousarray(w) for w in fused["out"]]
        self.WT = [np.ascontiguousarray(w.T) for w in fused["gate"]]
        self.WoutT = [np.ascontiguousarray(w.T) for w in fused["out"]]
        self.init_W, self.init_b = fused["init_W"], fused["init_b"]
        self.M_fun = M_fun
        self.nout = int(fused["out"].shape[2])
        self.nu = int(u_lb.shape[0])
        self.lb, self.ub = np.asarray(u_lb, dtype=float), np.asarray(u_ub, dtype=float)
        self.bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        self.lbT, self.ubT = self.lb[:, None], self.ub[:, None]
        self.rows = 0
        self.allocate(1)

    def __deepcopy__(self, memo: dict) -> NumpyPolicy:
        """A copy with its own buffers (and the hidden state), sharing the read-only weights.

        ``copy.deepcopy`` would copy each buffer view as an array of its own, so that writing
        the state into ``x1`` no longer reached ``v1``; :func:`ocp_toolbox.simulate` copies
        controllers this way for one-state-per-call rollouts.
        """
        new = copy.copy(self)
        memo[id(self)] = new
        new.allocate(self.rows)
        for name in ("v1", "cg1", "V", "CG"):  # the hidden state lives in these buffers
            getattr(new, name)[...] = getattr(self, name)
        new.started = self.started
        return new

    def allocate(self, rows: int) -> None:
        """(Re)allocate the buffers for ``rows`` states; forgets the hidden state."""
        H, nx = self.H, self.nx
        self.rows = int(rows)
        # single state: v = [x, 1, h]; cg = [c, g]; gates = [f, i, o, g]
        self.v1 = np.zeros(self.nv)
        self.v1[nx] = 1.0
        self.x1, self.h1 = self.v1[:nx], self.v1[nx + 1 :]
        self.gates1 = np.zeros(4 * H)
        self.sig1, self.fi1, self.o1, self.gpre1 = (
            self.gates1[: 3 * H],
            self.gates1[: 2 * H],
            self.gates1[2 * H : 3 * H],
            self.gates1[3 * H :],
        )
        self.cg1 = np.zeros(2 * H)
        self.c1, self.g1 = self.cg1[:H], self.cg1[H:]
        self.prod1 = np.zeros(2 * H)
        self.p1a, self.p1b = self.prod1[:H], self.prod1[H:]
        self.tmp1 = np.zeros(H)
        self.out1 = np.zeros(self.nout)
        # batch, transposed: V = [x; 1; h] (nv, rows)
        self.V = np.zeros((self.nv, rows))
        self.V[nx] = 1.0
        self.XT, self.HT = self.V[:nx], self.V[nx + 1 :]
        self.G = np.zeros((4 * H, rows))
        self.CG = np.zeros((2 * H, rows))
        self.CT, self.GT = self.CG[:H], self.CG[H:]
        self.P = np.zeros((2 * H, rows))
        self.T = np.zeros((H, rows))
        self.OUT = np.zeros((self.nout, rows))
        self.started = False

    def start(self, x: np.ndarray) -> None:
        """Initialise the hidden state from the phase's initial state(s) ``x`` ``(rows, nx)``."""
        a = x @ self.init_W + self.init_b
        H = self.H
        if self.rows == 1 and x.shape[0] == 1:
            np.tanh(a[0, :H], out=self.h1)
            self.c1[...] = a[0, H:]
        np.tanh(a[:, :H].T, out=self.HT)
        self.CT[...] = a[:, H:].T
        self.started = True

    def _sigmoid(self, g: np.ndarray) -> None:
        if self.use_expit:
            _expit(g, out=g)
        else:  # pragma: no cover - scipy is a dependency of qpsolvers
            np.negative(g, out=g)
            np.exp(g, out=g)
            g += 1.0
            np.reciprocal(g, out=g)

    @staticmethod
    def _clip(out: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
        """``out = clip(out, lb, ub)`` in place, as ``min(max(out, lb), ub)``: numpy's clip, bit for bit.

        Two ufunc calls: ``np.clip`` adds a Python-level wrapper that costs microseconds per call.
        """
        np.maximum(out, lb, out=out)
        np.minimum(out, ub, out=out)

    def step1(self, x: np.ndarray, k: int) -> np.ndarray:
        """One sample ``k`` (in ``[0, N)``) for a single state ``x`` ``(nx,)``; returns ``u`` ``(nu,)`` (a buffer)."""
        v = self.v1
        self.x1[...] = x
        np.dot(v, self.W[k], out=self.gates1)
        if self.use_expit:  # inlined: a method call is a noticeable share of a ~15 us step
            _expit(self.sig1, out=self.sig1)
        else:  # pragma: no cover
            self._sigmoid(self.sig1)
        np.tanh(self.gpre1, out=self.g1)
        np.multiply(self.fi1, self.cg1, out=self.prod1)  # [f c, i g]
        np.add(self.p1a, self.p1b, out=self.c1)
        np.tanh(self.c1, out=self.tmp1)
        np.multiply(self.o1, self.tmp1, out=self.h1)
        out = self.out1
        np.dot(v, self.Wout[k], out=out)
        if self.M_fun is not None:
            out = np.asarray(self.M_fun(x), dtype=float).reshape(self.nu, self.nx) @ out
        if self.bounded:  # inlined _clip: the step is ~15 us
            np.maximum(out, self.lb, out=out)
            np.minimum(out, self.ub, out=out)
        return out

    def step(self, x: np.ndarray, k: int) -> np.ndarray:
        """One sample ``k`` for states ``x`` ``(rows, nx)``; returns ``u`` ``(rows, nu)`` (a view of a buffer)."""
        H = self.H
        self.XT[...] = x.T
        G = self.G
        np.dot(self.WT[k], self.V, out=G)
        self._sigmoid(G[: 3 * H])
        np.tanh(G[3 * H :], out=self.GT)
        np.multiply(G[: 2 * H], self.CG, out=self.P)
        np.add(self.P[:H], self.P[H:], out=self.CT)
        np.tanh(self.CT, out=self.T)
        np.multiply(G[2 * H : 3 * H], self.T, out=self.HT)
        out = self.OUT
        np.dot(self.WoutT[k], self.V, out=out)
        if self.M_fun is not None:
            Ms = np.stack([np.asarray(self.M_fun(row), dtype=float).reshape(self.nu, self.nx) for row in x])
            u = np.einsum("bij,jb->bi", Ms, out)
            if self.bounded:
                self._clip(u, self.lb, self.ub)
            return u
        if self.bounded:
            self._clip(out, self.lbT, self.ubT)
        return out.T


class TorchBatchPolicy:
    """The fused policy of :class:`NumpyPolicy` in torch (float64 or float32, no autograd), for batches.

    Same arithmetic as :meth:`NumpyPolicy.step` up to rounding (transposed layout, one column
    per state, preallocated tensors written in place), with every nonlinearity written
    through one exponential, which torch vectorises far better than its float64 ``sigmoid``
    and ``tanh``: the gate matrices are pre-scaled so that one product gives ``-a`` for the
    sigmoid gates and ``-2a`` for the cell gate, ``sigmoid(a) = 1 / (1 + exp(-a))`` and
    ``tanh(a) = 2 sigmoid(2a) - 1``.
    Needs a constant control matrix.

    Parameters
    ----------
    policy : NumpyPolicy
        Source of the fused arrays and the box.
    device : torch.device
    dtype : torch.dtype
        float64 (default) or float32 (faster; agrees to about 1e-6).
    """

    def __init__(self, policy: NumpyPolicy, device: torch.device, dtype: torch.dtype = torch.float64) -> None:
        if policy.M_fun is not None:
            raise ValueError("the fused torch path needs a constant control matrix")
        kw = {"dtype": dtype, "device": device}
        self.N, self.nx, self.H, self.nv = policy.N, policy.nx, policy.H, policy.nv
        H = self.H
        WT = np.stack(policy.WT)  # (N, 4H, nv), rows f, i, o, g
        WT[:, : 3 * H] *= -1.0
        WT[:, 3 * H :] *= -2.0
        self.WT = torch.as_tensor(WT, **kw)
        self.WoutT = torch.as_tensor(np.stack(policy.WoutT), **kw)
        self.init_WT = torch.as_tensor(np.ascontiguousarray(policy.init_W.T), **kw)
        self.init_b = torch.as_tensor(policy.init_b[:, None], **kw)
        self.bounded = policy.bounded
        self.lb = torch.as_tensor(policy.lbT.copy(), **kw)
        self.ub = torch.as_tensor(policy.ubT.copy(), **kw)
        self.kw = kw
        self.rows = 0
        self.started = False

    def allocate(self, rows: int) -> None:
        """(Re)allocate the buffers for ``rows`` states; forgets the hidden state."""
        H, nx, kw = self.H, self.nx, self.kw
        self.rows = int(rows)
        self.V = torch.zeros(self.nv, rows, **kw)
        self.V[nx] = 1.0
        self.XT, self.HT = self.V[:nx], self.V[nx + 1 :]
        self.G = torch.zeros(4 * H, rows, **kw)
        self.CG = torch.zeros(2 * H, rows, **kw)
        self.CT, self.GT = self.CG[:H], self.CG[H:]
        self.P = torch.zeros(2 * H, rows, **kw)
        self.T = torch.zeros(H, rows, **kw)
        self.OUT = torch.zeros(self.WoutT.shape[1], rows, **kw)
        self.started = False

    def start(self, xT: torch.Tensor) -> None:
        """Initialise the hidden state from the states ``xT`` ``(nx, rows)``."""
        a = torch.addmm(self.init_b, self.init_WT, xT)
        torch.tanh(a[: self.H], out=self.HT)
        self.CT.copy_(a[self.H :])
        self.started = True

    def step(self, x: np.ndarray, k: int) -> np.ndarray:
        """One sample ``k`` (in ``[0, N)``) for states ``x`` ``(rows, nx)``; returns ``u`` ``(rows, nu)``."""
        H = self.H
        with torch.no_grad():
            self.XT.copy_(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)).T)  # casts if float32
            if not self.started or k == 0:
                self.start(self.XT)
            G = self.G
            torch.mm(self.WT[k], self.V, out=G)  # -a (f, i, o) and -2a (g)
            G.exp_().add_(1.0).reciprocal_()  # sigmoid(a), sigmoid(2a)
            torch.mul(G[3 * H :], 2.0, out=self.GT).sub_(1.0)  # tanh(a_g)
            torch.mul(G[: 2 * H], self.CG, out=self.P)
            torch.add(self.P[:H], self.P[H:], out=self.CT)
            T = self.T
            torch.mul(self.CT, -2.0, out=T).exp_().add_(1.0).reciprocal_()
            T.mul_(2.0).sub_(1.0)  # tanh(c)
            torch.mul(G[2 * H : 3 * H], T, out=self.HT)
            out = self.OUT
            torch.mm(self.WoutT[k], self.V, out=out)
            if self.bounded:
                torch.clamp(out, self.lb, self.ub, out=out)
            return out.T.cpu().numpy().astype(np.float64)  # a copy, float64 whatever the arithmetic
