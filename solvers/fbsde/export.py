"""The trained policy as a CasADi ``Function``, and a compiled C step for fast single-state calls.

:func:`policy_function` writes one step of the fused policy (the arithmetic of
:class:`~solvers.fbsde.fused.NumpyPolicy`) as a CasADi MX graph::

    u, s_next = fbsde_policy(x, s, k, restart)

with ``s = [h; c]`` the LSTM state ``(2H,)``, ``k`` the sample within the phase and
``restart`` a flag: where it is non-zero the state is first re-initialised from ``x``
(``H0(x)``, the phase start). The per-sample affine skip is selected branch-free by a
one-hot of ``k``, so the function is smooth in ``x`` and usable inside other CasADi graphs
(an MPC's terminal policy, a shooting guess) or code-generated for a robot
(``fun.generate(...)``).

Calling a CasADi ``Function`` from Python costs far more than the step's arithmetic (the call
times are on ``docs/backends/fbsde.rst``). For Python-side real-time use :class:`CompiledPolicy`
runs the same step as a small C loop kernel (:func:`kernel_source`), compiled once per network
size with the system's C compiler (cached by a hash of the source), with the weights passed at
run time and the call made through ``ctypes`` with preallocated buffers. Without a C compiler
:func:`compiled_policy` returns ``None`` and the controller keeps the fused numpy path.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["policy_function", "CompiledPolicy", "compiled_policy", "compiler", "kernel_source", "kernel_weights"]


def _same_for_all_samples(a: np.ndarray) -> bool:
    return bool(np.array_equal(a, np.broadcast_to(a[:1], a.shape)))


def _sample_arrays(policy: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The fused per-sample arrays split into what the samples share and what they do not.

    Both exports rely on the samples differing only in the gates' constant row (the phase
    time, linear in ``k``) and in the head's ``[x; 1]`` rows (the per-sample affine skip).

    Returns
    -------
    gate0 : ndarray, shape (nv, 4H)
        The gate matrix of sample 0 (gates in the order f, i, o, g).
    tau_row : ndarray, shape (4H,)
        Change of the constant row per sample: ``gate[k] = gate0`` plus ``k * tau_row`` in that row.
    head_h : ndarray, shape (H, nout)
        The head's rows on ``h``, shared by every sample.
    skip : ndarray, shape (N, nx + 1, nout)
        The head's rows on ``[x; 1]``, per sample.
    """
    nx = policy.nx
    gate = np.stack(policy.W)  # (N, nv, 4H)
    out = np.stack(policy.Wout)  # (N, nv, nout)
    tau_row = gate[1, nx] - gate[0, nx] if policy.N > 1 else np.zeros(gate.shape[2])
    time_row_linear = np.allclose(np.diff(gate[:, nx], axis=0), tau_row, rtol=1e-12, atol=1e-12)
    if not (_same_for_all_samples(np.delete(gate, nx, axis=1)) and time_row_linear):
        raise ValueError("the fused gate matrices vary between samples beyond the time row")
    if not _same_for_all_samples(out[:, nx + 1 :]):
        raise ValueError("the fused head matrices vary between samples beyond the affine skip")
    return gate[0], tau_row, out[0, nx + 1 :], out[:, : nx + 1]


def policy_function(policy: Any, name: str = "fbsde_policy") -> ca.Function:
    """One policy step as a CasADi ``Function`` ``(x, s, k, restart) -> (u, s_next)``.

    Parameters
    ----------
    policy : NumpyPolicy
        Source of the fused arrays, the control map and the box.
    name : str
        Name of the function (and of the generated C symbol).
    """
    nx, H, N = policy.nx, policy.H, policy.N
    x = ca.MX.sym("x", nx)
    s = ca.MX.sym("s", 2 * H)
    k = ca.MX.sym("k")
    restart = ca.MX.sym("restart")
    a0 = ca.mtimes(ca.DM(policy.init_W.T), x) + ca.DM(policy.init_b)
    h = ca.if_else(restart, ca.tanh(a0[:H]), s[:H])
    c = ca.if_else(restart, a0[H:], s[H:])
    gate0, tau_row, head_h, skip = _sample_arrays(policy)
    kk = ca.fmod(k, N)
    v = ca.vertcat(x, 1.0, h)
    pre = ca.mtimes(ca.DM(gate0.T), v) + kk * ca.DM(tau_row)
    sig = 1.0 / (1.0 + ca.exp(-pre[: 3 * H]))
    f, i, o = sig[:H], sig[H : 2 * H], sig[2 * H : 3 * H]
    g = ca.tanh(pre[3 * H :])
    c_next = f * c + i * g
    h_next = o * ca.tanh(c_next)
    # Every sample's skip at once; a one-hot of k picks sample k's.
    nout = skip.shape[2]
    xs1 = ca.vertcat(x, 1.0)
    skips = ca.reshape(ca.mtimes(ca.DM(skip.transpose(0, 2, 1).reshape(N * nout, nx + 1)), xs1), nout, N)
    onehot = ca.DM(np.arange(N, dtype=float)) == kk
    u = ca.mtimes(ca.DM(head_h.T), h_next) + ca.mtimes(skips, onehot)
    if policy.M_fun is not None:
        u = ca.mtimes(policy.M_fun(x), u)
    if policy.bounded:
        u = ca.fmin(ca.fmax(u, ca.DM(policy.lb)), ca.DM(policy.ub))
    return ca.Function(name, [x, s, k, restart], [u, ca.vertcat(h_next, c_next)],
                       ["x", "s", "k", "restart"], ["u", "s_next"])  # fmt: skip


def compiler() -> str | None:
    """The C compiler used for the compiled path: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the path."""
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def _cache_dir() -> Path:
    """Where compiled policies are kept: ``$OCP_TOOLBOX_CACHE``, else a private folder under the temp dir.

    The folder must belong to this user and not be writable by others (a shared library
    found there is loaded and run); otherwise a fresh private folder is used.
    """
    root = os.environ.get("OCP_TOOLBOX_CACHE")
    user = os.getuid() if hasattr(os, "getuid") else 0
    path = Path(root) if root else Path(tempfile.gettempdir()) / f"ocp_toolbox-{user}"
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    if hasattr(os, "getuid"):
        st = path.stat()
        if st.st_uid != os.getuid() or st.st_mode & 0o022:
            return Path(tempfile.mkdtemp(prefix="ocp_toolbox-"))
    return path


_KERNEL = r"""
/* One step of the fused FBSDE policy (the arithmetic of NumpyPolicy.step1, with tanh through
   exp: the controls agree to round-off, not bit for bit), generated by solvers/fbsde/export.py.
   Weights are passed at run time, so one build serves every network of these sizes. Layout of w (doubles, row-major):
   init_W (NX, 2H) | init_b (2H) | gate (NV, 4H), gates f, i, o, g, time row at sample 0 |
   tau_row (4H) | head_h (H, NOUT) | skip (NS, NX + 1, NOUT) | lb (NOUT) | ub (NOUT)      */
#include <math.h>
#define NX %(nx)d
#define H %(H)d
#define NS %(N)d
#define NOUT %(nout)d
#define NV (NX + 1 + H)

/* tanh through exp: (1 - e) / (1 + e) with e = exp(-2|x|), signed. libm's tanh costs about 12 ns a
   call here against 2 for exp, and the cell has 64 of them; this form is within a few units in the
   last place of tanh where |tanh| > 1e-3 and within 1e-16 absolutely everywhere. NaN stays NaN. */
static inline double tanh_exp(double x)
{
    const double e = exp(-2.0 * fabs(x)), t = (1.0 - e) / (1.0 + e);
    return x < 0.0 ? -t : t;
}

/* Built for AVX2 and for the baseline ISA, picked at load time where the compiler supports it. The
   build passes -ffp-contract=off, so neither clone fuses a multiply and an add: the same bits on both. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

/* ctx holds the buffers: w, x, s[0], s[1], u. flags: bit 0 restart, bit 1 which s holds the input
   (the other receives the output). Three arguments: ctypes converts each one on every call. */
CLONES int fbsde_policy_step(void *const *ctx, int k, int flags)
{
    const double *w = (const double *)ctx[0], *x = (const double *)ctx[1];
    const double *s_in = (const double *)ctx[2 + ((flags >> 1) & 1)];
    double *s_out = (double *)ctx[3 - ((flags >> 1) & 1)], *u = (double *)ctx[4];
    const int restart = flags & 1;
    const double *init_W = w, *init_b = init_W + NX * 2 * H, *gate = init_b + 2 * H;
    const double *tau_row = gate + NV * 4 * H, *head_h = tau_row + 4 * H;
    const double *skip = head_h + H * NOUT, *lb = skip + NS * (NX + 1) * NOUT, *ub = lb + NOUT;
    double v[NV], c[H], g[4 * H];
    int i, j, o, kk = k %% NS, bad = 0;
    for (i = 0; i < NX; ++i) v[i] = x[i];
    v[NX] = 1.0;
    if (restart) { /* H0(x): a = x init_W + init_b, h = tanh(a[:H]), c = a[H:] */
        double a[2 * H];
        for (j = 0; j < 2 * H; ++j) a[j] = init_b[j];
        for (i = 0; i < NX; ++i) for (j = 0; j < 2 * H; ++j) a[j] += x[i] * init_W[i * 2 * H + j];
        for (j = 0; j < H; ++j) { v[NX + 1 + j] = tanh_exp(a[j]); c[j] = a[H + j]; }
    } else {
        for (j = 0; j < H; ++j) { v[NX + 1 + j] = s_in[j]; c[j] = s_in[H + j]; }
    }
    for (j = 0; j < 4 * H; ++j) g[j] = kk * tau_row[j];
    /* Four rows a pass, added in the order of one row at a time (the same bits), with a quarter
       of the loads and stores of g. */
    for (i = 0; i + 4 <= NV; i += 4) {
        const double v0 = v[i], v1 = v[i + 1], v2 = v[i + 2], v3 = v[i + 3];
        const double *r0 = gate + i * 4 * H, *r1 = r0 + 4 * H, *r2 = r1 + 4 * H, *r3 = r2 + 4 * H;
        for (j = 0; j < 4 * H; ++j) g[j] = (((g[j] + v0 * r0[j]) + v1 * r1[j]) + v2 * r2[j]) + v3 * r3[j];
    }
    for (; i < NV; ++i) {
        const double vi = v[i], *row = gate + i * 4 * H;
        for (j = 0; j < 4 * H; ++j) g[j] += vi * row[j];
    }
    for (j = 0; j < 3 * H; ++j) g[j] = 1.0 / (1.0 + exp(-g[j]));
    for (j = 0; j < H; ++j) {
        const double cn = g[j] * c[j] + g[H + j] * tanh_exp(g[3 * H + j]);
        s_out[H + j] = cn;
        s_out[j] = g[2 * H + j] * tanh_exp(cn);
    }
    for (o = 0; o < NOUT; ++o) {
        double acc = 0.0;
        const double *sk = skip + kk * (NX + 1) * NOUT;
        for (i = 0; i <= NX; ++i) acc += v[i] * sk[i * NOUT + o];
        for (j = 0; j < H; ++j) acc += s_out[j] * head_h[j * NOUT + o];
        u[o] = acc < lb[o] ? lb[o] : (acc > ub[o] ? ub[o] : acc);
        if (!(u[o] - u[o] == 0.0)) bad = 1; /* NaN or inf */
    }
    return bad;
}
"""


def kernel_source(nx: int, H: int, N: int, nout: int) -> str:
    """C source of the single-state step for these sizes (see :data:`_KERNEL`)."""
    return _KERNEL % {"nx": nx, "H": H, "N": N, "nout": nout}


def kernel_weights(policy: Any) -> np.ndarray:
    """The policy's fused arrays packed in the kernel's layout (one contiguous float64 vector)."""
    gate0, tau_row, head_h, skip = _sample_arrays(policy)
    parts = [policy.init_W, policy.init_b, gate0, tau_row, head_h, skip, policy.lb, policy.ub]
    return np.ascontiguousarray(np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in parts]))


_CFLAGS = ("-O3", "-ffp-contract=off", "-shared", "-fPIC")  # no fused multiply-add: the same bits on every CPU


def _build(source: str, cc: str) -> Path:
    """Compile ``source`` to a shared library, cached by the hash of the source, the compiler and its flags."""
    digest = hashlib.sha256((source + cc + " ".join(_CFLAGS)).encode()).hexdigest()[:16]
    lib = _cache_dir() / f"fbsde_policy-{digest}.so"
    if lib.is_file():
        return lib
    work = Path(tempfile.mkdtemp(prefix="fbsde-build-"))
    try:
        (work / "policy.c").write_text(source)
        tmp_lib = work / "policy.so"
        cmd = [cc, *_CFLAGS, "-o", str(tmp_lib), str(work / "policy.c"), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"compiling the policy failed ({' '.join(cmd)}): {done.stderr.strip()[:500]}")
        os.replace(tmp_lib, lib)  # atomic: a concurrent builder never sees half a library
        return lib
    finally:
        shutil.rmtree(work, ignore_errors=True)


class CompiledPolicy:
    """The single-state policy step as compiled C, called through ``ctypes``.

    Parameters
    ----------
    weights : ndarray
        :func:`kernel_weights` of the policy.
    library : path
        Shared library built from :func:`kernel_source` for the policy's sizes.
    nx, H, nu : int
        State dimension, LSTM width, control dimension.

    Notes
    -----
    Written as a loop kernel over a weight vector rather than CasADi's generated code for
    :func:`policy_function`: expanded to scalars that code is about 400 kB of straight-line
    instructions, fast in a tight loop but two to three times slower once other work between
    calls has evicted it from the instruction cache; the loop kernel is a few kB. Buffers
    are preallocated and their pointers packed once into one context array; a call copies ``x``
    in and says which of the two state buffers holds the input (no allocation besides the
    returned copy of ``u``).
    """

    def __init__(self, weights: np.ndarray, library: Path, nx: int, H: int, nu: int) -> None:
        self.weights = np.ascontiguousarray(weights, dtype=np.float64)
        self.library = Path(library)
        self._lib = ctypes.CDLL(str(self.library))
        self._fn = self._lib.fbsde_policy_step
        # No argtypes: every argument is passed as a ready ctypes object or a small int, and
        # per-call conversion through argtypes costs about 2 us, more than the rest of the call.
        self._fn.restype = ctypes.c_int
        self.nx, self.H, self.nu = int(nx), int(H), int(nu)
        self.x = np.zeros(self.nx)
        self.s = [np.zeros(2 * self.H), np.zeros(2 * self.H)]
        self.u = np.zeros(self.nu)

        # The kernel's context: pointers to w, x, s[0], s[1], u (the arrays above stay in place).
        buffers = (self.weights, self.x, self.s[0], self.s[1], self.u)
        self._ctx = (ctypes.c_void_p * 5)(*[a.ctypes.data for a in buffers])
        self._cur = 0  # the state buffer holding the current state
        self.started = False
        self.finite = True  # whether the last step's controls are finite

    @property
    def state(self) -> np.ndarray:
        """The LSTM state ``[h; c]`` after the last call."""
        return self.s[self._cur]

    def clone(self) -> CompiledPolicy:
        """The same compiled step with its own buffers, carrying over the current LSTM state."""
        new = CompiledPolicy(self.weights, self.library, self.nx, self.H, self.nu)
        new.s[0][...] = self.state
        new.started = self.started
        return new

    def __deepcopy__(self, memo: dict) -> CompiledPolicy:
        # The ctypes pointers point into this object's buffers: a copy needs its own.
        return self.clone()

    def step1(self, x: np.ndarray, k: int, restart: bool) -> np.ndarray:
        """Control for one state ``x`` at phase sample ``k``; ``restart`` re-initialises the state from ``x``.

        Returns the internal ``u`` buffer (copy it to keep it); :attr:`finite` says whether it is finite.
        """
        self.x[...] = x
        cur = self._cur
        # The kernel returns 1 where a control is NaN or infinite: the caller needs no test of its own.
        self.finite = not self._fn(self._ctx, int(k), (cur << 1) | (1 if restart else 0))
        self._cur = 1 - cur
        self.started = True
        return self.u


def compiled_policy(policy: Any) -> CompiledPolicy | None:
    """Compile ``policy`` (a :class:`~solvers.fbsde.fused.NumpyPolicy`) for single states.

    Returns ``None`` without a C compiler, or where the control map depends on the state
    (the kernel folds a constant ``-1/2 R^{-1} G^T`` into its head).
    """
    cc = compiler()
    if cc is None or policy.M_fun is not None:
        return None
    weights = kernel_weights(policy)
    library = _build(kernel_source(policy.nx, policy.H, policy.N, policy.nout), cc)
    return CompiledPolicy(weights, library, policy.nx, policy.H, policy.nu)
