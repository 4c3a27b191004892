"""Backend ``fbsde``: the deep FBSDE learner of the seed paper, as a :class:`~ocp_toolbox.solver.Solver`.

See :mod:`solvers.fbsde` for the algorithm and the options.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ocp_toolbox.errors import CheckpointError, SolverOptionError, UnsupportedProblemError
from ocp_toolbox.lq import quadratic_cost_data
from ocp_toolbox.problem import OCP
from ocp_toolbox.progress import ProgressOption, show_progress
from ocp_toolbox.riccati import LQApproximation
from ocp_toolbox.solver import Solution, Solver, check_options
from ocp_toolbox.status import Status

from .checkpoint import read_checkpoint, read_meta, save_checkpoint
from .controller import FBSDEController, NumpyPolicy
from .learner import calibrate, fit_value, riccati_skip, train_network
from .model import TORCH_DTYPES, TorchProblem, check_fbsde_problem, control_map
from .network import HEADS, FBSDENetwork

_ARCHITECTURE = ("hidden", "value_hidden", "head")

__all__ = ["FBSDESolver", "DEFAULT_OPTIONS", "CHECKPOINT_DIR", "shipped_checkpoints", "find_pretrained"]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"

#: Every option of the backend, with its default. Architecture: ``hidden``, ``value_hidden``.
DEFAULT_OPTIONS: dict[str, Any] = {
    # network
    "hidden": 32,
    "value_hidden": 32,
    "head": "affine",  # "affine": Vx_k = W h_k + c + s * (A_k z_k + b_k) (per-sample skip); "lstm": paper's W h_k + c
    "skip_scale": 1.0,  # s, the affine skip's output scale: a number, or "auto" (RMS terminal-cost gradient)
    "skip_init": "auto",  # "riccati": skip starts at the LQ (Riccati) feedback; "zero"; "auto": riccati where exact
    # loss
    "loss": "cost",  # "cost": E[J] + value_weight E|y_N - g|^2 ; "paper": the seed paper's loss
    "value_weight": 0.1,
    "value_grad": "value",  # "value": the value term trains V(x0) only; "full": also the policy
    "periodicity_weight": None,  # lambda1; None: 1 for loss="paper", 0 for loss="cost"
    "weight_decay": 0.0,  # lambda2 |theta|^2
    # sampling
    "train_noise": 0.1,  # multiplies the OCP's diffusion during training
    "spread_scale": 1.0,  # scales the OCP's initial-state spread during training
    "near_fraction": 0.5,  # this fraction of every batch starts near the nominal state ...
    "near_scale": 0.2,  # ... with its offset from the nominal start scaled by this factor
    # optimisation
    "iterations": 600,
    "batch_size": 256,
    "lr": 1e-2,
    "lr_schedule": "cosine",  # or "constant"
    "lr_min_factor": 0.02,
    "grad_clip": 1.0,  # global gradient-norm clip (0: none)
    "dtype": "float64",
    "device": "cpu",
    "threads": 1,  # torch.set_num_threads during training (None: leave as is); 1 is fastest for batch 256 on CPU
    "log_every": 10,
    # final value fit (policy frozen, V(x0) regressed on E[J | x0]; 0 iterations: none)
    "value_fit_iterations": 2000,
    "value_fit_samples": 16384,
    "value_fit_lr": 1e-2,
    # state constraints (penalty added to the running cost, weight adapted)
    "penalty_weight": 100.0,
    "penalty_adapt": True,
    "penalty_every": 25,
    "penalty_tol": 1e-3,
    "penalty_growth": 2.0,
    "penalty_max": 1e4,
    "constraint_margin": 0.0,
    # evaluation of the OCP's pieces in torch
    "evaluation": "auto",  # "auto": matrix forms where the OCP has the structure; "bridge": always the bridge
}
_LOSSES = ("cost", "paper")
_SKIP_INITS = ("auto", "riccati", "zero")


def _dtype_name(dtype: Any) -> str:
    if isinstance(dtype, torch.dtype):
        for name, value in TORCH_DTYPES.items():
            if value == dtype:
                return name
    if isinstance(dtype, str) and dtype.replace("torch.", "") in TORCH_DTYPES:
        return dtype.replace("torch.", "")
    raise SolverOptionError(
        f"fbsde: dtype must be one of {', '.join(TORCH_DTYPES)} (or the torch dtypes); got {dtype!r}."
    )


def _validate(opts: dict[str, Any]) -> dict[str, Any]:
    if opts["loss"] not in _LOSSES:
        raise SolverOptionError(f"fbsde: loss must be one of {', '.join(_LOSSES)}; got {opts['loss']!r}.")
    if opts["value_grad"] not in ("value", "full"):
        raise SolverOptionError(f"fbsde: value_grad must be 'value' or 'full'; got {opts['value_grad']!r}.")
    if opts["lr_schedule"] not in ("cosine", "constant"):
        raise SolverOptionError(f"fbsde: lr_schedule must be 'cosine' or 'constant'; got {opts['lr_schedule']!r}.")
    if opts["head"] not in HEADS:
        raise SolverOptionError(f"fbsde: head must be one of {', '.join(HEADS)}; got {opts['head']!r}.")
    sk = opts["skip_scale"]
    if sk != "auto" and (isinstance(sk, bool) or not isinstance(sk, (int, float)) or not sk > 0 or sk == math.inf):
        raise SolverOptionError(f"fbsde: skip_scale must be 'auto' or a positive number; got {sk!r}.")
    if opts["skip_init"] not in _SKIP_INITS:
        raise SolverOptionError(f"fbsde: skip_init must be one of {', '.join(_SKIP_INITS)}; got {opts['skip_init']!r}.")
    if opts["evaluation"] not in ("auto", "bridge"):
        raise SolverOptionError(f"fbsde: evaluation must be 'auto' or 'bridge'; got {opts['evaluation']!r}.")
    ints = ("hidden", "value_hidden", "iterations", "batch_size", "penalty_every", "log_every", "value_fit_samples")
    for key in ints:
        v = opts[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise SolverOptionError(f"fbsde: {key} must be a positive integer; got {v!r}.")
    v = opts["value_fit_iterations"]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise SolverOptionError(f"fbsde: value_fit_iterations must be a non-negative integer; got {v!r}.")
    for key in (
        "lr",
        "train_noise",
        "value_weight",
        "weight_decay",
        "grad_clip",
        "penalty_weight",
        "spread_scale",
        "value_fit_lr",
        "near_fraction",
        "near_scale",
    ):
        v = opts[key]
        if (
            not isinstance(v, (int, float, np.floating, np.integer))
            or isinstance(v, bool)
            or not math.isfinite(v)
            or v < 0
        ):
            raise SolverOptionError(f"fbsde: {key} must be a non-negative number; got {v!r}.")
    if opts["near_fraction"] > 1:
        raise SolverOptionError(f"fbsde: near_fraction must be in [0, 1]; got {opts['near_fraction']!r}.")
    for key in ("lr", "value_fit_lr"):
        if not opts[key] > 0:
            raise SolverOptionError(f"fbsde: {key} must be positive; got {opts[key]!r}.")
    opts["dtype"] = _dtype_name(opts["dtype"])
    if str(opts["device"]).startswith("cuda") and not torch.cuda.is_available():
        raise SolverOptionError(f"fbsde: device {opts['device']!r} requested but CUDA is not available here.")
    return opts


def shipped_checkpoints() -> list[dict[str, Any]]:
    """Entries of the shipped-checkpoint index (``checkpoints/index.json``), each with its ``path``."""
    index = CHECKPOINT_DIR / "index.json"
    if not index.is_file():
        return []
    try:
        entries = json.loads(index.read_text())["checkpoints"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"the shipped checkpoint index {str(index)!r} is corrupt ({exc}).") from exc
    for entry in entries:
        entry["path"] = str(CHECKPOINT_DIR / entry["file"])
    return entries


def find_pretrained(ocp: OCP, which: bool | str = True) -> Path:
    """The shipped checkpoint for ``ocp``: the default-options one whose fingerprint matches.

    Parameters
    ----------
    ocp : OCP
    which : True or str
        ``True``: the default checkpoint for this problem; a string: the shipped scenario of that name.

    Raises
    ------
    CheckpointError
        If none fits, listing the shipped scenarios and how to train one.
    """
    entries = shipped_checkpoints()
    fp = ocp.fingerprint()
    listing = "; ".join(f"{e['scenario']} ({e['problem']}, fingerprint {e['fingerprint']})" for e in entries) or "none"
    if isinstance(which, str):
        match = [e for e in entries if e["scenario"] == which]
        if not match:
            raise CheckpointError(f"fbsde: no shipped checkpoint named {which!r}. Shipped scenarios: {listing}.")
        if match[0]["fingerprint"] != fp:
            raise CheckpointError(
                f"fbsde: the shipped checkpoint {which!r} is for {match[0]['problem']} (fingerprint "
                f"{match[0]['fingerprint']}), not for this problem (fingerprint {fp})."
            )
        return Path(match[0]["path"])
    match = [e for e in entries if e["fingerprint"] == fp]
    match.sort(key=lambda e: not e.get("default", False))
    if not match:
        raise CheckpointError(
            f"fbsde: no shipped checkpoint fits this problem (fingerprint {fp}: {ocp.describe()}). "
            f"Shipped scenarios: {listing}. Train one with FBSDESolver.train or 'ocp-toolbox train fbsde'."
        )
    return Path(match[0]["path"])


class FBSDESolver(Solver):
    """Deep FBSDE learner: an LSTM feedback policy over one phase, trained on sampled stochastic rollouts.

    Parameters
    ----------
    ocp : OCP
        Control-affine, running cost ``q(x, p) + u^T R u``, control channels in the range of
        the diffusion (else :class:`~ocp_toolbox.errors.UnsupportedProblemError`).
    horizon : int, optional
        Samples planned by :meth:`solve` (default one phase; longer horizons cross phase resets).
    checkpoint : path-like, optional
        Load weights and options from this checkpoint (it must be for this problem).
    pretrained : bool or str
        ``True``: load the shipped checkpoint that fits ``ocp``; a string: the shipped scenario of that name.
    **options
        See :data:`DEFAULT_OPTIONS`. Options given here override those of a loaded checkpoint,
        except the architecture (``hidden``, ``value_hidden``, ``head``), which a checkpoint fixes.

    Raises
    ------
    CheckpointError
        For a checkpoint that is missing, corrupt, or made for another problem.
    """

    name = "fbsde"
    description = "deep FBSDE: LSTM feedback policy trained on sampled stochastic rollouts of one phase (PyTorch)"

    def __init__(
        self,
        ocp: OCP,
        horizon: int | None = None,
        checkpoint: Any = None,
        pretrained: bool | str = False,
        **options: Any,
    ) -> None:
        super().__init__(ocp, horizon)
        if checkpoint is not None and pretrained:
            raise SolverOptionError("fbsde: give either checkpoint= or pretrained=, not both.")
        self.training_info: dict[str, Any] = {}
        self.history: dict[str, list[float]] = {}
        self.trained = False
        arrays = None
        base = dict(DEFAULT_OPTIONS)
        if pretrained:
            checkpoint = find_pretrained(ocp, pretrained)
        if checkpoint is not None:
            arrays, meta = read_checkpoint(checkpoint)
            if meta.get("fingerprint") != ocp.fingerprint():
                raise CheckpointError(
                    f"fbsde: checkpoint {str(checkpoint)!r} was trained for another problem "
                    f"({meta.get('problem', '?')}, fingerprint {meta.get('fingerprint')}); this problem is "
                    f"{ocp.describe()} (fingerprint {ocp.fingerprint()})."
                )
            saved = dict(meta.get("options", {}))
            saved.setdefault("head", "lstm")  # checkpoints from before the option had the paper's head
            base.update({k: v for k, v in saved.items() if k in base})
            for key in _ARCHITECTURE:
                if key in options and options[key] != base[key]:
                    raise SolverOptionError(
                        f"fbsde: option {key}={options[key]!r} contradicts the checkpoint's {base[key]!r}; "
                        "the architecture comes from the checkpoint."
                    )
            self.training_info = dict(meta.get("training", {}))
            self.checkpoint_path = str(checkpoint)
        self.options = _validate(check_options(self.name, options, base))
        self.network = FBSDENetwork(
            ocp.nx, self.options["hidden"], self.options["value_hidden"], ocp.N, self.options["head"]
        ).to(torch.float64)
        if arrays is not None:
            try:
                self.network.load_arrays(arrays)
            except (KeyError, ValueError) as exc:
                raise CheckpointError(
                    f"fbsde: checkpoint {str(checkpoint)!r} does not fit the network ({exc})."
                ) from exc
            self.trained = bool(self.training_info.get("iterations", 1))
        self._M_fun, self._M_constant = control_map(ocp)
        if self.options["skip_init"] == "riccati" and not self.trained:
            self._riccati_gains(self.options)  # refuse an impossible Riccati start now, not at train()
        self._policy_cache: NumpyPolicy | None = None
        self._torch_cache: dict[Any, tuple[FBSDENetwork, TorchProblem]] = {}
        self._compiled_cache: tuple[Any, str | None] | None = None

    check_problem = staticmethod(check_fbsde_problem)  # type: ignore[assignment]

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Refused: the policy and its value were trained for the OCP's own table."""
        raise UnsupportedProblemError(
            "fbsde cannot change its parameter table at run time: the policy (and V(x0)) was trained for the "
            "reference of the OCP it was built on, and would not track another. Build a solver per reference, "
            "FBSDESolver(OCP(..., parameter_values=table)), and train it (or load a checkpoint made for it)."
        )

    # ------------------------------------------------------------------ training
    def train(
        self,
        iterations: int | None = None,
        batch_size: int | None = None,
        seed: int = 0,
        device: str | None = None,
        dtype: Any = None,
        progress: ProgressOption = None,
        callback: Any = None,
        **overrides: Any,
    ) -> dict[str, list[float]]:
        """Train the policy (continuing from the current weights if already trained).

        Parameters
        ----------
        iterations, batch_size : int, optional
            Default the options ``iterations`` (600) and ``batch_size`` (256).
        seed : int
            Seeds the initial weights (first training only), the sampled starts and the noise:
            the same seed on the same device and dtype gives the same numbers.
        device : {"cpu", "cuda"}, optional
        dtype : {"float64", "float32"} or torch dtype, optional
        progress : bool, "auto" or None
            A tqdm bar with the loss and its parts: ``None``/``"auto"`` (default) only when stderr
            is a terminal (nothing goes into a log file), ``True`` always, ``False`` never.
        callback : callable, optional
            ``callback(iteration, row)`` at every logged iteration.
        **overrides
            Any other option of :data:`DEFAULT_OPTIONS` for this training (kept in ``options``).

        Returns
        -------
        dict of str to list of float
            The history: ``iteration``, ``loss``, ``cost`` (mean realised OCP cost of the batch),
            ``value_mismatch``, ``periodicity``, ``violation``, ``penalty_weight``, ``lr``, ``time``;
            plus ``wall_time`` and ``final_penalty_weight``.
        """
        given = dict(overrides)
        for key, value in (("iterations", iterations), ("batch_size", batch_size), ("device", device)):
            if value is not None:
                given[key] = value
        if dtype is not None:
            given["dtype"] = dtype
        for key in _ARCHITECTURE:
            if key in given and given[key] != self.options[key]:
                raise SolverOptionError(f"fbsde: {key} is fixed when the solver is built; make a new solver.")
        opts = _validate(check_options(self.name, given, self.options))
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise SolverOptionError(f"fbsde: seed must be an integer; got {seed!r}.")
        show_progress(progress)  # a bad value fails here, not after the set-up
        self.options = opts
        tdtype, tdevice = TORCH_DTYPES[opts["dtype"]], torch.device(opts["device"])
        old_threads = torch.get_num_threads()
        if opts["threads"]:
            torch.set_num_threads(int(opts["threads"]))
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            if not self.trained:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(int(seed))
                    net = FBSDENetwork(self.ocp.nx, opts["hidden"], opts["value_hidden"], self.ocp.N, opts["head"])
            else:
                net = copy.deepcopy(self.network)
            net = net.to(device=tdevice, dtype=tdtype)
            prob = TorchProblem(self.ocp, tdtype, tdevice, opts["evaluation"])
            if not self.trained:
                calibrate(
                    net,
                    self.ocp,
                    prob,
                    opts["batch_size"],
                    opts["train_noise"],
                    np.random.default_rng(seed + 1),
                    opts["skip_scale"],
                )
                gains = self._riccati_gains(opts)
                if gains is not None:
                    riccati_skip(net, *gains)
            history = train_network(
                net,
                self.ocp,
                prob,
                opts,
                iterations=int(opts["iterations"]),
                batch_size=int(opts["batch_size"]),
                seed=int(seed),
                progress=progress,
                callback=callback,
            )
            fit: dict[str, float] = {}
            if int(opts["value_fit_iterations"]) > 0:
                fit_opts = {**opts, "_final_penalty": history["final_penalty_weight"][0]}
                fit = fit_value(net, self.ocp, prob, fit_opts, seed=int(seed))
        finally:
            torch.set_num_threads(old_threads)
        self.network = net.to(device="cpu", dtype=torch.float64)
        self._policy_cache = None
        self._torch_cache = {}
        self._compiled_cache = None
        previous = int(self.training_info.get("iterations", 0)) if self.trained else 0
        self.trained = True
        self.history = history
        self.training_info = {
            "iterations": previous + int(opts["iterations"]),
            "seed": int(seed),
            "wall_time_s": time.perf_counter() - t0,
            "cpu_time_s": time.process_time() - c0,
            "device": str(tdevice),
            "dtype": opts["dtype"],
            "torch_threads": int(opts["threads"] or old_threads),
            "final_cost": history["cost"][-1] if history["cost"] else float("nan"),
            "final_penalty_weight": history["final_penalty_weight"][0],
            **fit,
        }
        return history

    def _riccati_gains(self, opts: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(K, k, M)`` for :func:`riccati_skip`, or ``None`` where the skip starts at zero.

        ``skip_init="riccati"`` needs the affine head, a constant control map and an exactly
        linear-quadratic problem (affine dynamics and reset, quadratic costs), and says which
        condition fails; ``"auto"`` uses the Riccati start exactly where those hold.
        """
        mode = opts["skip_init"]
        if mode == "zero" or (mode == "auto" and opts["head"] != "affine"):
            return None
        try:
            if opts["head"] != "affine":
                raise UnsupportedProblemError("it needs head='affine' (the paper's head has no skip)")
            if not self._M_constant:
                raise UnsupportedProblemError("it needs a constant control matrix G (the control map depends on x)")
            if not self.ocp.is_linear():
                raise UnsupportedProblemError("it needs affine dynamics and reset")
            quadratic_cost_data(self.ocp, self.name)  # convex quadratic costs (cached on the OCP)
            K, kff, _ = LQApproximation(self.ocp, who=self.name).backward_pass(0, self.ocp.N)
        except UnsupportedProblemError as exc:
            if mode == "auto":
                return None
            raise UnsupportedProblemError(
                f"fbsde: skip_init='riccati' cannot be used on this problem: {exc}. Use skip_init='zero'."
            ) from exc
        return K, kff, self._constant_control_map()

    def _constant_control_map(self) -> np.ndarray | None:
        """``M = -1/2 R^{-1} G^T`` ``(nu, nx)`` where it does not depend on the state, else ``None``."""
        if not self._M_constant:
            return None
        return np.array(self._M_fun(np.zeros(self.ocp.nx)), dtype=float).reshape(self.ocp.nu, self.ocp.nx)

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: Any, **extra: Any) -> Path:
        """Write weights, options, training information and the problem's fingerprint to ``path`` (``.npz``).

        ``extra`` entries (e.g. ``command=...``) are stored in the training information.
        """
        info = dict(self.training_info)
        info.update(extra)
        meta = {
            "fingerprint": self.ocp.fingerprint(),
            "problem": self.ocp.describe(),
            "problem_name": self.ocp.name,
            "options": self.options,
            "training": info,
        }
        return save_checkpoint(path, self.network.arrays(), meta)

    @staticmethod
    def checkpoint_info(path: Any) -> dict[str, Any]:
        """The header of a checkpoint file (fingerprint, problem, options, training information)."""
        return read_meta(path)

    # ------------------------------------------------------------------ inference
    def numpy_policy(self) -> NumpyPolicy:
        """A fresh fused numpy evaluator of the current weights (its own buffers)."""
        return NumpyPolicy(
            self.network.arrays(),
            self.ocp.N,
            self._constant_control_map(),
            None if self._M_constant else self._M_fun,
            np.asarray(self.ocp.u_lb, dtype=float),
            np.asarray(self.ocp.u_ub, dtype=float),
        )

    def policy_function(self, name: str = "fbsde_policy") -> Any:
        """The policy step as a CasADi ``Function`` ``(x, s, k, restart) -> (u, s_next)``.

        ``s = [h; c]`` is the LSTM state (``2 * hidden``), ``k`` the sample within the phase,
        and a non-zero ``restart`` re-initialises the state from ``x`` first (phase start).
        Same numbers as the controller's other paths; usable inside other CasADi graphs and
        for code generation (see :mod:`solvers.fbsde.export`).
        """
        from .export import policy_function

        return policy_function(self.numpy_policy(), name)

    def compiled_policy(self, required: bool = False) -> Any:
        """The policy compiled to C through CasADi's code generator (cached per weights), or ``None``.

        ``None`` where no C compiler is found or the build fails, unless ``required``, in
        which case that raises :class:`~ocp_toolbox.errors.SolverOptionError` saying why.
        """
        from .export import compiled_policy

        if self._compiled_cache is None:
            try:
                built = compiled_policy(self.numpy_policy())
                self._compiled_cache = (built, None if built is not None else "no C compiler found (set $CC)")
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                self._compiled_cache = (None, str(exc))
        built, why = self._compiled_cache
        if built is None:
            if required:
                raise SolverOptionError(
                    f"fbsde: the compiled controller path is unavailable ({why}); use backend='numpy'."
                )
            return None
        return built.clone()

    def torch_policy(self, device: Any = "cpu") -> tuple[FBSDENetwork, TorchProblem]:
        """The network and the torch view of the problem on ``device`` (float64), for batched evaluation."""
        key = str(device)
        if key not in self._torch_cache:
            net = copy.deepcopy(self.network).to(device=torch.device(device), dtype=torch.float64).eval()
            prob = TorchProblem(self.ocp, torch.float64, device, self.options["evaluation"])
            self._torch_cache[key] = (net, prob)
        return self._torch_cache[key]

    def value(self, x0: Any) -> Any:
        """The learned ``V(x0)`` (expected one-phase cost under the training noise), ``float`` or ``(B,)``."""
        x = self.ocp.check_state(x0, batch=True)
        with torch.no_grad():
            v = self.network.value(torch.as_tensor(np.atleast_2d(x), dtype=torch.float64)).numpy()
        return float(v[0]) if x.ndim == 1 else v

    def controller(
        self, backend: str = "auto", device: str | None = None, batch_dtype: str = "float64"
    ) -> FBSDEController:
        """Stateful feedback policy (hidden state re-initialised at each phase start).

        Parameters
        ----------
        backend : {"auto", "compiled", "numpy", "torch"}
            ``auto``: the policy compiled to C for one state (fused numpy where no C compiler
            is found), torch for batches. See :class:`~solvers.fbsde.controller.FBSDEController`.
        device : str, optional
            Device of the torch path.
        batch_dtype : {"float64", "float32"}
            Arithmetic of the batched torch path. ``float32`` is about twice as fast on CPU
            and agrees with the float64 paths to about 1e-6 (relative to the control's scale).
        """
        return FBSDEController(self, backend=backend, device=device, batch_dtype=batch_dtype)

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """Open-loop plan: the noiseless rollout of the policy from ``x0`` over the horizon."""
        t0 = time.perf_counter()
        ocp = self.ocp
        ctrl = self.controller(backend="numpy")
        layout = ocp.horizon_layout(start_sample, self.horizon)
        U = np.empty((self.horizon, ocp.nu))
        status = Status.SOLVED if self.trained else Status.NOT_SOLVED

        def control(j: int, x: np.ndarray) -> np.ndarray:
            nonlocal status
            U[j] = ctrl(x, start_sample + j)
            if ctrl.last_status[0] is not Status.SOLVED:
                status = Status.NUMERICAL_ERROR
            return U[j]

        states, _ = layout.walk(
            x0,
            control,
            step=lambda x, u: np.array(ocp.step(x, u)).reshape(-1),
            reset=lambda x: np.array(ocp.reset(x)).reshape(-1),
        )
        X = np.array(states)
        if not np.isfinite(X).all():
            status = Status.NUMERICAL_ERROR
        _, cost = ocp.plan_cost(x0, U, start_sample)
        stats = {"trained": self.trained, "value": self.value(x0)}
        return Solution(X, U, cost, status, time.perf_counter() - t0, stats=stats, start_sample=start_sample)
