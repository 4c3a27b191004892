"""Backend ``fbsde``: the deep FBSDE learner of the seed paper, as a :class:`~ocp_toolbox.contract.solver.Solver`.

The solver owns the network and its options: it loads them from a checkpoint
(:mod:`solvers.fbsde.checkpoint`, shipped ones found by :mod:`solvers.fbsde.pretrained`),
trains them (:mod:`solvers.fbsde.training`), saves them, and makes from the weights a
:class:`~solvers.fbsde.policy.TrainedPolicy`, from which it makes its controllers
(:class:`~solvers.fbsde.controller.FBSDEController`). Nothing it makes refers back to it.
See :mod:`solvers.fbsde` for the algorithm and :class:`~solvers.fbsde.options.FBSDEOptions`
for the options.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from ocp_toolbox.contract.capabilities import Capabilities
from ocp_toolbox.contract.solution import Solution, plan_violation, safe_solution, solver_stats
from ocp_toolbox.contract.solver import Solver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import CheckpointError, SolverOptionError
from ocp_toolbox.model.problem import OCP
from ocp_toolbox.progress import ProgressOption, show_progress

from .checkpoint import read_meta, save_checkpoint
from .controller import FBSDEController, FirstSampleController
from .loading import load_for
from .model import TorchProblem, control_map
from .network import FBSDENetwork
from .options import ARCHITECTURE, BASE_FIELDS, DEFAULT_OPTIONS, FBSDEOptions
from .policy import TrainedPolicy
from .pretrained import CHECKPOINT_DIR, find_pretrained, shipped_checkpoints
from .report import warn_if_poor
from .stationary import (
    NETWORK_KIND,
    STATIONARY,
    StationaryNetwork,
    check_stationary_problem,
    checked_parameter_row,
    parameter_box,
    parameter_refusal,
    phased_twin,
    training_ocp,
)
from .stationary_policy import StationaryController, StationaryPolicy
from .training import PHASED, train_policy

__all__ = ["FBSDESolver", "DEFAULT_OPTIONS", "CHECKPOINT_DIR", "shipped_checkpoints", "find_pretrained"]


class FBSDESolver(Solver):
    """Deep FBSDE learner: a feedback policy trained on sampled stochastic rollouts.

    With phases, an LSTM over the samples of one phase (restarted at each phase start); on a
    time-invariant problem (``phase_duration=None``) by default the same LSTM trained on the
    horizon as one phase, its first-sample law applied receding
    (:class:`~solvers.fbsde.controller.FirstSampleController`), or with
    ``time_invariant_policy="stationary"`` an MLP policy ``u = pi(x[, p])`` trained on the
    horizon's expected cost (:mod:`solvers.fbsde.stationary`).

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
        The fields of :class:`~solvers.fbsde.options.FBSDEOptions`. Options given here override
        those of a loaded checkpoint, except the architecture (``hidden``, ``value_hidden``,
        ``head``), which a checkpoint fixes.

    Attributes
    ----------
    options : FBSDEOptions
    network : FBSDENetwork or StationaryNetwork
        The weights (float64, CPU): the phased LSTM network, or for a time-invariant problem the
        stationary one (over ``[x; p]`` where it takes the parameters, ``parameter_spread``).
    stationary : bool
        Whether the policy is the stationary MLP (a time-invariant problem, ``time_invariant_policy="stationary"``).
    first_sample : bool
        Whether the policy is the phased one's first-sample law applied receding (a time-invariant
        problem, ``time_invariant_policy="first_sample"``, the default).
    trained : bool
    training_info : dict
        What the checkpoint or the last :meth:`train` recorded (iterations, seed, times, ...).
    checkpoint_path : str or None
        The checkpoint loaded, if any.
    checkpoint_notes : list of str
        What loading the checkpoint noted (options of another version it ignored); also logged at WARNING.

    Raises
    ------
    CheckpointError
        For a checkpoint that is missing, corrupt, or made for another problem.
    """

    name = "fbsde"
    description = (
        "deep FBSDE: feedback policy trained on sampled stochastic rollouts (PyTorch): an LSTM over a phase, or a "
        "stationary MLP on a time-invariant problem"
    )
    Options: ClassVar[type[FBSDEOptions]] = FBSDEOptions
    options: FBSDEOptions

    capabilities = Capabilities(
        time_invariant=True,
        discrete_models=False,
        parametric_models=False,
        mixed_constraints=False,
        soft_constraints=False,
        terminal_constraints="refused",
        path_constraints="penalised",
        parameters_at_run_time=False,
        batch="vectorised",
        needs=("control_affine", "separable_control_cost", "controls_in_noise_range"),
        hints={
            "continuous_time": "its control is the minimiser of the continuous-time Hamiltonian, from xdot = f(x) + "
            "G(x) u",
            "state_path_constraints": "its control is the closed-form minimiser of the Hamiltonian over the box; a "
            "constraint on the controls would change it",
            "parameter_free_model": "its control map and model are those of the table it was trained on; a "
            "stationary policy (time-invariant problem) takes parameters of the costs as an input with "
            "parameter_spread, not of the model",
            "no_terminal_constraints": "its penalty covers the path rows along a phase; a terminal set at the "
            "phase end has no term in its loss",
            "hard_constraints": "its penalty on the path rows has a weight of its own, adapted in training, not "
            "the declared prices",
            "controls_in_noise_range": "the deep FBSDE requires G = Sigma Gamma; give the OCP noise in the actuated "
            "channels: OCP(..., diffusion=Sigma) with G(x) in the range of Sigma (problems.lipm.walking_ocp and "
            "problems.pendulum.swing_up_ocp build it from a positive noise_scale)",
        },
    )
    logger = logging.getLogger("ocp_toolbox.solvers.fbsde")
    extra_keywords: ClassVar[dict[str, str]] = {
        "checkpoint": "path of a saved policy to load (its options come with it)",
        "pretrained": "True (or a checkpoint name) loads the policy shipped for this problem",
    }

    @classmethod
    def training_command(cls) -> Any:
        """This backend's training command, the lab's plug-in point (:class:`~solvers.fbsde.cli.FBSDETraining`)."""
        from .cli import TRAINING  # here, not at the top: the command module is a client of this one

        return TRAINING

    def __init__(
        self,
        ocp: OCP,
        horizon: int | None = None,
        checkpoint: Any = None,
        pretrained: bool | str = False,
        **options: Any,
    ) -> None:
        self.training_info: dict[str, Any] = {}
        self.history: dict[str, list[float]] = {}
        self.trained = False
        self.checkpoint_path: str | None = None
        self.checkpoint_notes: list[str] = []
        self._source = (checkpoint, pretrained)
        self._arrays: dict[str, np.ndarray] | None = None
        super().__init__(ocp, horizon, **options)  # checks the problem, then _parse_options
        opts = self.options
        #: A time-invariant problem's policy: the phased one's first-sample law (first_sample), or the MLP.
        self.first_sample = ocp.time_invariant and opts.network.time_invariant_policy == "first_sample"
        self.stationary = ocp.time_invariant and not self.first_sample
        if self.first_sample and opts.network.parameter_spread is not None:
            raise SolverOptionError(
                "fbsde: parameter_spread (the parameters as an input of the policy) is for the stationary MLP; "
                "use time_invariant_policy='stationary' with it."
            )
        check_stationary_problem(ocp, opts)
        #: The kind of network, and the problem it is trained and evaluated on: the OCP itself, its horizon as
        #: one phase (first_sample), or the stationary MLP's (its [x; p] form where it takes the parameters).
        self._kind = STATIONARY if self.stationary else PHASED
        if self.stationary:
            self._policy_ocp = training_ocp(ocp, opts)
        else:
            self._policy_ocp = phased_twin(ocp) if self.first_sample else ocp
        #: The parameter vector a stationary policy that takes p reads (changed in place by set_parameter_values).
        self._parameter: np.ndarray | None = None
        self._parameter_box = parameter_box(ocp, opts.network.parameter_spread) if self.stationary else None
        if self._parameter_box is not None:
            self._parameter = np.array(ocp.parameter_values[0], dtype=float)
        self.network: FBSDENetwork | StationaryNetwork = self._kind.build(self._policy_ocp, opts).to(torch.float64)
        if self._arrays is not None:
            try:
                self.network.load_arrays(self._arrays)
            except (KeyError, ValueError) as exc:
                raise CheckpointError(
                    f"fbsde: checkpoint {self.checkpoint_path!r} does not fit the network ({exc})."
                ) from exc
            self.trained = bool(self.training_info.get("iterations", 1))
        self._arrays = None
        self._control = control_map(self._policy_ocp)
        if opts.network.skip_init == "riccati" and not self.trained:
            self._kind.start(self._policy_ocp, opts, self._control)  # refuse an impossible Riccati start now
        self._policy: TrainedPolicy | StationaryPolicy | None = None

    def _parse_options(self, given: dict[str, Any]) -> FBSDEOptions:
        """The options: those of the checkpoint (if one is loaded), overridden by ``given``."""
        checkpoint, pretrained = self._source
        if checkpoint is not None and pretrained:
            raise SolverOptionError("fbsde: give either checkpoint= or pretrained=, not both.")
        if pretrained:
            checkpoint = find_pretrained(self.ocp, pretrained)
        if checkpoint is None:
            return FBSDEOptions.from_kwargs(self.name, given)
        loaded = load_for(self.ocp, checkpoint, given, self.name, self.logger)
        self._arrays = loaded.arrays
        self.training_info = loaded.training_info
        self.checkpoint_path = loaded.path
        self.checkpoint_notes = loaded.notes
        return FBSDEOptions.from_kwargs(self.name, given, loaded.options)

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """A stationary policy that takes ``p`` reads the new row; refused otherwise (trained for the OCP's table)."""
        if self.stationary and self._parameter is not None:
            assert self._parameter_box is not None
            # In place: the policy and every controller made from it read this vector.
            self._parameter[...] = checked_parameter_row(table, self._parameter_box)
            return
        raise parameter_refusal(self.stationary, self.first_sample)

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
        iterations : int or "auto", optional
            Default the option ``iterations`` (600). ``"auto"`` trains until the held-out ratio
            ``J/ref`` reaches ``target_ratio``, stops improving or ``time_limit`` passes (see
            :class:`~solvers.fbsde.learner.AutoBudget`; why it stopped is ``training_info["stop_reason"]``).
        batch_size : int, optional
            Default the option ``batch_size`` (256).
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
            Any other field of :class:`~solvers.fbsde.options.FBSDEOptions` for this training
            (kept in :attr:`options`), except the architecture and the base fields.

        Returns
        -------
        dict of str to list of float
            The history: ``iteration``, ``loss``, ``cost`` (mean realised OCP cost of the batch),
            ``value_mismatch``, ``periodicity``, ``violation``, ``penalty_weight``, ``lr``, ``time``;
            ``box_widening`` (the box homotopy's widening of that iteration, 1 on the true box);
            plus ``wall_time``, ``final_penalty_weight`` and ``iterations_run``.
        """
        named = {"iterations": iterations, "batch_size": batch_size, "device": device, "dtype": dtype}
        given = {**overrides, **{k: v for k, v in named.items() if v is not None}}
        current = self.options.as_dict()
        for key in ARCHITECTURE + BASE_FIELDS:
            if key in given and given[key] != current[key]:
                raise SolverOptionError(f"fbsde: {key} is fixed when the solver is built; make a new solver.")
        opts = FBSDEOptions.from_kwargs(self.name, given, self.options)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise SolverOptionError(f"fbsde: seed must be an integer; got {seed!r}.")
        show_progress(progress)  # a bad value fails here, not after the set-up
        self.options = opts
        run = train_policy(
            self._policy_ocp,
            opts,
            self.network if self.trained else None,
            self._control,
            seed=int(seed),
            progress=progress,
            callback=callback,
            kind=self._kind,
        )
        self.network = run.network
        self._policy = None
        previous = int(self.training_info.get("iterations", 0)) if self.trained else 0
        self.trained = True
        self.history = run.history
        self.training_info = {**run.info, "iterations": previous + run.info["iterations"]}
        warn_if_poor(self.training_report, self.ocp.name)
        return run.history

    @property
    def training_report(self) -> dict[str, Any]:
        """The last training's report (also in the checkpoint header); empty for a checkpoint without one.

        Keys: ``policy_cost_mean`` (held-out noisy rollouts at the training noise),
        ``value_mean`` and ``value_error`` (``V(x0)`` against that mean), ``worst_violation``,
        ``reference_solver``, ``reference_cost_mean``, ``policy_cost_noiseless_mean`` and
        ``cost_ratio`` (noiseless policy against the reference's open loop on held-out starts),
        ``loss_first``/``loss_last``/``loss_decreased``, ``warnings`` (the reasons the policy is
        poor, if any) and ``far`` (whether there are any; the policy's controls then report
        ``SOLVED_INACCURATE``). See :mod:`solvers.fbsde.report`.
        """
        return dict(self.training_info.get("report", {}))

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: Any, **extra: Any) -> Path:
        """Write weights, options, training information and the problem's fingerprint to ``path`` (``.npz``).

        ``extra`` entries (e.g. ``command=...``) are stored in the training information.
        """
        info = dict(self.training_info)
        info.update(extra)
        meta = {
            "network": NETWORK_KIND if self.stationary else "lstm",
            "fingerprint": self.ocp.fingerprint(),
            "problem": self.ocp.describe(),
            "problem_name": self.ocp.name,
            "options": self.options.training_dict(),
            "training": info,
        }
        return save_checkpoint(path, self.network.arrays(), meta)

    @staticmethod
    def checkpoint_info(path: Any) -> dict[str, Any]:
        """The header of a checkpoint file (fingerprint, problem, options, training information)."""
        return read_meta(path)

    # ------------------------------------------------------------------ inference
    @property
    def policy(self) -> Any:
        """The current weights as a policy (made again when they are replaced).

        A :class:`~solvers.fbsde.policy.TrainedPolicy`, or for a time-invariant problem a
        :class:`~solvers.fbsde.stationary.StationaryPolicy`.
        """
        if self._policy is None or self._policy.network is not self.network:
            report = self.training_info.get("report", {})
            # A policy its training report found poor answers, but does not promise a solution; weights that
            # were never trained promise nothing (their controls are answered, flagged NOT_SOLVED).
            status = (
                Status.NOT_SOLVED
                if not self.trained
                else (Status.SOLVED_INACCURATE if report.get("far") else Status.SOLVED)
            )
            judged = {"status": status, "value_floor": float(self.training_info.get("value_floor", -math.inf))}
            evaluation = self.options.compute.evaluation
            if self.stationary:
                assert isinstance(self.network, StationaryNetwork)
                self._policy = StationaryPolicy(
                    self.network, self.ocp, self._policy_ocp, evaluation, self._parameter, **judged
                )
            else:
                assert isinstance(self.network, FBSDENetwork)
                self._policy = TrainedPolicy(self.network, self._policy_ocp, evaluation, self._control, **judged)
        return self._policy

    def numpy_policy(self) -> Any:
        """A fresh numpy evaluator of the current weights (its own buffers).

        A :class:`~solvers.fbsde.fused.NumpyPolicy`, or for a time-invariant problem a
        :class:`~solvers.fbsde.stationary.StationaryNumpyPolicy` (``u = pol(x)``).
        """
        return self.policy.numpy()

    def export_onnx(self, path: Any) -> Path:
        """Write one policy step as an ONNX model (see :func:`~solvers.fbsde.onnx_export.export_onnx`).

        Needs the ``onnx`` extra (``pip install -e ".[onnx]"``); the deployment loop is in the docs.
        """
        if self.stationary:
            raise SolverOptionError(
                "fbsde: the stationary policy (time-invariant problem) has no ONNX export; use policy_function() "
                "(a CasADi Function (x) -> u, code-generatable with fun.generate()) or the controller."
            )
        from .onnx_export import export_onnx

        return export_onnx(self, path)

    def policy_function(self, name: str = "fbsde_policy") -> Any:
        """The policy step as a CasADi ``Function`` ``(x, s, k, restart) -> (u, s_next)``.

        ``s = [h; c]`` is the LSTM state (``2 * hidden``), ``k`` the sample within the phase,
        and a non-zero ``restart`` re-initialises the state from ``x`` first (phase start).
        Same numbers as the controller's other paths; usable inside other CasADi graphs and
        for code generation (see :mod:`solvers.fbsde.export`). For a time-invariant problem
        the stationary policy has no state: ``(x) -> u``, or ``(x, p) -> u`` where it takes the
        parameters (``parameter_spread``).
        """
        return self.policy.casadi_function(name)

    def compiled_policy(self, required: bool = False) -> Any:
        """The policy compiled to C through CasADi's code generator (cached per weights), or ``None``.

        ``None`` where no C compiler is found or the build fails, unless ``required``, in
        which case that raises :class:`~ocp_toolbox.errors.SolverOptionError` saying why. The
        stationary policy (time-invariant problem) has none: ``None``, or the error.
        """
        return self.policy.compiled(required)

    def torch_policy(self, device: Any = "cpu") -> tuple[Any, TorchProblem]:
        """The network and the torch view of the problem on ``device`` (float64), for batched evaluation.

        For a stationary policy that takes the parameters, the problem is the ``[x; p]`` one it trained on.
        """
        return self.policy.torch(device)

    def value(self, x0: Any) -> Any:
        """The learned ``V(x0)`` (expected one-phase cost under the training noise), ``float`` or ``(B,)``."""
        return self.policy.value(x0)

    def _prepare(self, offsets: list[int]) -> str:
        """Build the compiled single-state path (where a C compiler is found) and the CPU torch path now."""
        self.policy.compiled()
        self.policy.torch("cpu")
        return "the controller paths"

    def controller(
        self, backend: str = "auto", device: str | None = None, batch_dtype: str = "float64"
    ) -> FBSDEController | FirstSampleController | StationaryController:
        """Stateful feedback policy (hidden state re-initialised at each phase start).

        For a time-invariant problem the same control for the same state at every ``k``: a
        :class:`~solvers.fbsde.controller.FirstSampleController` (the default
        ``time_invariant_policy="first_sample"``: the phased controller of the horizon, restarted
        at every call), or a :class:`~solvers.fbsde.stationary.StationaryController` (numpy for one
        state, torch for batches; ``backend="compiled"`` is refused, saying what to use).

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
        if self.stationary:
            return StationaryController(self.policy, backend=backend, device=device, batch_dtype=batch_dtype)
        inner = FBSDEController(self.policy, backend=backend, device=device, batch_dtype=batch_dtype)
        return FirstSampleController(inner) if self.first_sample else inner

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """Open-loop plan: the noiseless rollout of the policy from ``x0`` over the horizon.

        Without trained weights, or where the policy's control is not finite at some step, the
        answer is the safe plan (:func:`~ocp_toolbox.contract.solution.safe_solution`) with ``NOT_SOLVED``
        or ``NUMERICAL_ERROR`` and ``stats["note"]`` saying why.
        """
        t0 = time.perf_counter()
        ocp = self.ocp
        if not self.trained:
            why = "fbsde has no trained policy: train() it, or load one (checkpoint= or pretrained=True)"
            return safe_solution(self, x0, start_sample, Status.NOT_SOLVED, why, solver_stats(trained=False), t0)
        ctrl = self.controller(backend="numpy")
        U = np.empty((self.horizon, ocp.nu))
        failed: list[int] = []

        def control(j: int, x: np.ndarray) -> np.ndarray:
            U[j] = ctrl(x, start_sample + j)
            if not ctrl.last_status[0].success:
                failed.append(j)
            return U[j]

        with np.errstate(invalid="ignore", over="ignore"):  # a diverging rollout is answered below
            X, cost = ocp.rollout(x0, control, start_sample, self.horizon, self.parameter_values)
        # A policy rollout has no solver: no iterations, no inner status, no inner time.
        stats = solver_stats(trained=True, value=self.value(x0))
        if failed or not np.isfinite(X).all():
            why = f"the policy's control is not finite at step {failed[0]}" if failed else "the rollout diverged"
            return safe_solution(self, x0, start_sample, Status.NUMERICAL_ERROR, why, stats, t0)
        stats["violation"] = plan_violation(ocp, X, U, start_sample)
        status = self.policy.status
        return Solution(X, U, cost, status, time.perf_counter() - t0, stats=stats, start_sample=start_sample)
