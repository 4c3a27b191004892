"""The options of the ``fbsde`` backend: :class:`FBSDEOptions`, over the base options of every backend.

The options come in groups, one frozen dataclass each: :class:`NetworkOptions` (the network's
shape and start), :class:`ObjectiveOptions` (the loss and the path-constraint penalty),
:class:`SamplingOptions` (the training rollouts), :class:`ScheduleOptions` (the optimisation
and the value fit), :class:`ReportOptions` (the closing report) and :class:`ComputeOptions`
(dtype, device, threads). :class:`FBSDEOptions` holds one of each beside the base fields, and
the backend reads them grouped (``options.network.hidden``).

The user gives them flat, as before: ``make_solver("fbsde", ocp, hidden=32, iterations=500)``;
:meth:`FBSDEOptions.from_kwargs` routes each keyword to its group (a whole group may also be
given, ``network=NetworkOptions(...)``). Every option name is unique across the groups, so the
flat names are the keywords, the CLI's ``--option KEY=VALUE`` and the checkpoint's keys.
Each field's documentation says what it means; the measurements behind the defaults are on
``docs/backends/fbsde.rst``. Of the base fields only ``horizon`` is used (the samples
:meth:`FBSDESolver.solve` plans); ``warm_start`` and ``solver_options`` are refused with the
reason (see :attr:`FBSDEOptions.unsupported`).

Checkpoints store the training options as a plain flat dict (the non-base fields,
:meth:`FBSDEOptions.training_dict`); :meth:`FBSDEOptions.from_checkpoint` reads such a dict
back from any checkpoint version: keys it does not know are dropped (with a note saying
which), missing ones take their defaults.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Literal, TypeVar

import torch

from ocp_toolbox.contract.options import OptionInfo, SolverOptions, doc
from ocp_toolbox.errors import SolverOptionError

from .model import TORCH_DTYPES

__all__ = [
    "FBSDEOptions",
    "NetworkOptions",
    "ObjectiveOptions",
    "SamplingOptions",
    "ScheduleOptions",
    "ReportOptions",
    "ComputeOptions",
    "GROUPS",
    "DEFAULT_OPTIONS",
    "ARCHITECTURE",
    "BASE_FIELDS",
]

T = TypeVar("T", bound="FBSDEOptions")

#: Options a checkpoint fixes: they define the network's shape.
ARCHITECTURE = ("hidden", "value_hidden", "head", "time_invariant_policy", "parameter_spread")

#: The fields every backend shares (:class:`~ocp_toolbox.contract.options.SolverOptions`); not stored in checkpoints.
BASE_FIELDS = tuple(f.name for f in dataclasses.fields(SolverOptions))

_POSITIVE_INTS = (
    "hidden",
    "value_hidden",
    "max_iterations",
    "patience",
    "batch_size",
    "penalty_every",
    "log_every",
    "value_fit_samples",
    "report_rollouts",
)
_NON_NEGATIVE = (
    "train_noise",
    "value_weight",
    "weight_decay",
    "grad_clip",
    "penalty_weight",
    "spread_scale",
    "value_fit_lr",
    "near_fraction",
    "near_scale",
    "far_violation",
    "visited_fraction",
)


def _dtype_name(dtype: Any) -> str:
    """The option name (``"float64"``, ``"float32"``) of a dtype given by name or as a torch dtype."""
    if isinstance(dtype, torch.dtype):
        for name, value in TORCH_DTYPES.items():
            if value == dtype:
                return name
    if isinstance(dtype, str) and dtype.replace("torch.", "") in TORCH_DTYPES:
        return dtype.replace("torch.", "")
    raise SolverOptionError(
        f"fbsde: dtype must be one of {', '.join(TORCH_DTYPES)} (or the torch dtypes); got {dtype!r}."
    )


@dataclass(frozen=True)
class NetworkOptions:
    """The network: its shape (fixed by a loaded checkpoint) and where its affine skip starts."""

    hidden: int = doc(32, "Width of the LSTM's hidden state (fixed by a loaded checkpoint).")
    value_hidden: int = doc(32, "Width of the two tanh layers of the V(x0) network (fixed by a loaded checkpoint).")
    head: Literal["affine", "lstm"] = doc(
        "affine",
        "Value-gradient head: 'affine' is Vx_k = s (W h_k + c + A_k z_k + b_k), the LSTM head plus a per-sample "
        "affine skip on the normalised state; 'lstm' is the paper's W h_k + c (fixed by a loaded checkpoint).",
    )
    parameter_spread: float | tuple[float, ...] | None = doc(
        None,
        "Time-invariant problems with parameters: the stationary policy takes the parameter vector as an input, "
        "trained on parameters drawn uniformly from the OCP's row +- this (one number or one per parameter), so "
        "that set_parameter_values changes them at run time within that box; None: the policy is trained for the "
        "OCP's row only and refuses a new one (fixed by a loaded checkpoint).",
    )
    time_invariant_policy: Literal["first_sample", "stationary"] = doc(
        "first_sample",
        "The policy of a time-invariant problem: 'first_sample' trains the phased LSTM policy on the horizon as "
        "one phase and applies its first-sample law receding (the LSTM restarted from the state at every call, "
        "the first control of the learned time-varying policy, as a receding controller applies); 'stationary' "
        "an MLP u = pi(x[, p]) trained on the horizon's expected cost (the one that takes parameter_spread). "
        "Fixed by a loaded checkpoint.",
    )
    skip_scale: float | Literal["start", "auto"] = doc(
        "start",
        "Output scale s of the affine head, per component: 'start' is the RMS value gradient of the start law "
        "(skip_init) over a pilot rollout under it, or for a zero start the value gradient whose control is the "
        "box's half-width; 'auto' the RMS terminal-cost gradient; or a positive number.",
    )
    skip_init: Literal["auto", "riccati", "tvlqr", "zero"] = doc(
        "auto",
        "Start of the affine skip: 'riccati' at the unconstrained one-phase LQ (Riccati) feedback (exactly "
        "linear-quadratic problems only); 'tvlqr' at the time-varying LQR about the open-loop plan of "
        "reference_solver from the nominal start (any problem; on a linear-quadratic one it is the Riccati "
        "feedback); 'zero' at nothing; 'auto' is 'riccati' where it applies, else 'tvlqr', else zero (with a "
        "logged reason).",
    )


@dataclass(frozen=True)
class ObjectiveOptions:
    """The training loss: its kind, its weights, its scale and the path-constraint penalty."""

    loss: Literal["cost", "paper"] = doc(
        "cost",
        "Training loss: 'cost' is E[J] + value_weight E|y_N - g(x_N)|^2 (J the realised rollout cost); 'paper' is "
        "the seed paper's terminal mismatch plus periodicity and weight decay.",
    )
    value_weight: float = doc(0.1, "Weight of the value-process mismatch E|y_N - g(x_N)|^2 in loss='cost'.")
    value_grad: Literal["value", "full"] = doc(
        "value", "What the value mismatch trains: 'value' only V(x0); 'full' also the policy."
    )
    periodicity_weight: float | None = doc(
        None, "lambda1, weight of E|reset(x_N) - x_0|^2; None: 1 for loss='paper', 0 for loss='cost'."
    )
    weight_decay: float = doc(0.0, "lambda2, weight of |theta|^2 in the loss.")
    loss_scale: float | Literal["auto"] = doc(
        "auto",
        "The loss is divided by this: 'auto' is the mean realised cost of the first batch (the start policy's), "
        "so the loss starts near 1 whatever the problem's cost magnitude; or a positive number.",
    )
    penalty_weight: float = doc(
        100.0, "Initial weight of the squared path-constraint violation added to the running cost."
    )
    penalty_adapt: bool = doc(True, "Grow the penalty weight while the mean violation exceeds penalty_tol.")
    penalty_every: int = doc(25, "Iterations between adaptations of the penalty weight.")
    penalty_tol: float = doc(1e-3, "Mean violation above which the penalty weight grows.")
    penalty_growth: float = doc(2.0, "Factor the penalty weight grows by at an adaptation.")
    penalty_max: float = doc(1e4, "Largest penalty weight.")
    constraint_margin: float = doc(
        0.0, "Tightening of the path-constraint bounds the penalty measures against (a safety margin)."
    )


@dataclass(frozen=True)
class SamplingOptions:
    """The training rollouts: their noise, their starts and the box homotopy."""

    train_noise: float = doc(0.1, "Multiplies the OCP's diffusion in the training rollouts.")
    spread_scale: float = doc(1.0, "Scales the OCP's initial-state spread of the sampled training starts.")
    near_fraction: float = doc(
        0.5, "Fraction (in [0, 1]) of every batch that starts near the nominal state (offsets scaled by near_scale)."
    )
    near_scale: float = doc(0.2, "Factor on the offset from the nominal start of the near-nominal starts.")
    visited_fraction: float = doc(
        0.5,
        "Stationary policy only: fraction (in [0, 1]) of every batch (after the first) that starts at states of "
        "the previous batch's rollouts, drawn at random samples (on-policy starts, the states the receding "
        "closed loop visits); the phased LSTM's starts are phase starts and ignore it.",
    )
    box_relaxation: float | Literal["auto"] = doc(
        "auto",
        "Training starts on the problem with its control box widened this many times (about its centre) and "
        "narrows it back to the true box over the first relaxation_ramp of the iterations: 'auto' is 1 (none) "
        "where the start law's noiseless cost on the report's held-out starts is within far_ratio of the "
        "reference's, else the first of 1.25, 1.5, 2, 3, 4 at which it is (1 where none is, or without a start "
        "law, a box or a reference); or a number >= 1.",
    )
    relaxation_ramp: float = doc(
        0.5, "Fraction of the iterations over which a widened box narrows back to the true one (linearly)."
    )


@dataclass(frozen=True)
class ScheduleOptions:
    """The optimisation: iterations or their budget, batch, learning rate, clipping, logging, value fit."""

    iterations: int | Literal["auto"] = doc(
        600,
        "Training iterations (Adam steps) of train(); 'auto' trains until the held-out ratio J/ref reaches "
        "target_ratio, stops improving (after two learning-rate cuts) or time_limit passes, at most max_iterations.",
    )
    target_ratio: float = doc(1.02, "iterations='auto' stops once the held-out ratio J/ref is at most this.")
    time_limit: float = doc(1800.0, "iterations='auto' stops after this many seconds of training.")
    max_iterations: int = doc(5000, "The most iterations of iterations='auto'.")
    patience: int = doc(
        150, "iterations='auto': iterations without a 0.2% better J/ref before the learning rate is cut (by 0.3)."
    )
    batch_size: int = doc(256, "Sampled rollouts per iteration.")
    lr: float | Literal["auto"] = doc(
        "auto",
        "Adam learning rate (the peak of the schedule): 'auto' is 1e-2 where the skip starts at a law "
        "(skip_init 'riccati' or 'tvlqr') or training continues, which refines it, 1e-3 where that law needs the "
        "box homotopy (box_relaxation above 1: the policy follows a problem that narrows under it, from a start "
        "that larger steps lose), and 1e-1 from a zero start, which has the gains to learn; or a positive number.",
    )
    lr_schedule: Literal["cosine", "constant"] = doc(
        "cosine", "Learning-rate schedule over the iterations: cosine decay to lr * lr_min_factor, or constant."
    )
    lr_min_factor: float = doc(0.02, "Final learning rate of the cosine schedule, as a fraction of lr.")
    grad_clip: float = doc(1.0, "Global gradient-norm clip (0: none), applied to the gradient of the scaled loss.")
    log_every: int = doc(10, "Iterations between the entries of the training history.")
    value_fit_iterations: int = doc(
        2000, "Iterations of the final value fit (policy frozen, V(x0) regressed on E[J | x0]); 0: no fit."
    )
    value_fit_samples: int = doc(16384, "Sampled rollouts the value fit regresses on.")
    value_fit_lr: float = doc(1e-2, "Adam learning rate of the value fit.")


@dataclass(frozen=True)
class ReportOptions:
    """The report that ends every training: its reference, its held-out starts and its thresholds."""

    reference_solver: str = doc(
        "ipopt-ms",
        "Registered solver whose open-loop plans give the 'tvlqr' start (from the nominal start) and the "
        "training report's reference cost (from held-out starts); '' for none.",
    )
    report_starts: int = doc(
        16, "Held-out starts of the report's reference: reference_solver's open loop against the noiseless policy."
    )
    report_rollouts: int = doc(
        4096, "Held-out noisy rollouts (training noise) on which the report prices the policy and checks V(x0)."
    )
    far_ratio: float = doc(
        1.5, "The report warns (TrainingWarning) when the policy's cost exceeds the reference's by this factor."
    )
    far_violation: float = doc(
        1e-2,
        "The report warns (TrainingWarning) when the noiseless policy violates a path constraint by more than "
        "this on the reference's held-out starts.",
    )


@dataclass(frozen=True)
class ComputeOptions:
    """Where and how training computes: torch dtype, device and threads, and the OCP's evaluation."""

    dtype: Literal["float64", "float32"] = doc(
        "float64", "Arithmetic of training ('float64', 'float32', or the torch dtypes)."
    )
    device: str = doc("cpu", "Torch device of training ('cpu', 'cuda', 'cuda:1', ...).")
    threads: int | None = doc(1, "torch.set_num_threads during training (None: leave as is).")
    evaluation: Literal["auto", "bridge"] = doc(
        "auto",
        "How training evaluates the OCP in torch: 'auto' as matrix products where the OCP has the structure "
        "(affine step, quadratic costs), else through the CasADi bridge; 'bridge' always through the bridge.",
    )


#: The groups of :class:`FBSDEOptions`: attribute name -> its dataclass, in the order options are listed.
GROUPS: Mapping[str, type] = MappingProxyType(
    {
        "network": NetworkOptions,
        "objective": ObjectiveOptions,
        "sampling": SamplingOptions,
        "schedule": ScheduleOptions,
        "report": ReportOptions,
        "compute": ComputeOptions,
    }
)

#: Flat option name -> the group that holds it.
_GROUP_OF = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}

_UNSUPPORTED = {
    "warm_start": "a learned policy is evaluated, not solved, so there is no solve to warm start.",
    "solver_options": "the policy is evaluated directly; there is no inner solver to pass options to.",
}


def _flat_view() -> type[SolverOptions]:
    """The options as one flat dataclass over :class:`SolverOptions`: the keywords the user gives.

    Made from the groups' fields (names, types, defaults, documentation), so that the
    contract's own checks (names with a "did you mean", types, numbers coerced, refused base
    fields) and its :meth:`~SolverOptions.describe` apply to the flat keywords unchanged.
    """
    specs = []
    for cls in GROUPS.values():
        hints = typing.get_type_hints(cls)
        specs += [
            (f.name, hints[f.name], field(default=f.default, metadata=f.metadata)) for f in dataclasses.fields(cls)
        ]
    flat = dataclasses.make_dataclass(
        "FBSDEFlatOptions", specs, bases=(SolverOptions,), frozen=True, namespace={"unsupported": _UNSUPPORTED}
    )
    flat.__module__ = __name__
    return flat


_FLAT = _flat_view()


def _group_default(cls: type) -> Any:
    return field(default_factory=cls, metadata={"doc": cls.__doc__})


@dataclass(frozen=True)
class FBSDEOptions(SolverOptions):
    """Options of the deep FBSDE learner, in groups (network, objective, sampling, schedule, report, compute)."""

    network: NetworkOptions = _group_default(NetworkOptions)
    objective: ObjectiveOptions = _group_default(ObjectiveOptions)
    sampling: SamplingOptions = _group_default(SamplingOptions)
    schedule: ScheduleOptions = _group_default(ScheduleOptions)
    report: ReportOptions = _group_default(ReportOptions)
    compute: ComputeOptions = _group_default(ComputeOptions)

    unsupported: ClassVar[dict[str, str]] = _UNSUPPORTED

    @classmethod
    def from_kwargs(cls: type[T], who: str, given: Mapping[str, Any], base: T | None = None) -> T:
        """As :meth:`SolverOptions.from_kwargs`, from flat keywords routed to their groups.

        ``dtype`` is also taken as a torch dtype (stored by name), ``parameter_spread`` as any
        sequence of numbers (stored as a tuple), and a whole group by its name (e.g.
        ``network=NetworkOptions(hidden=64)``), which the flat keywords then override.
        """
        given = dict(given)
        for group, group_cls in GROUPS.items():
            value = given.pop(group, None)
            if isinstance(value, group_cls):
                given = {**dataclasses.asdict(value), **given}
            elif value is not None:
                raise SolverOptionError(f"{who}: option {group!r} must be {group_cls.__name__}; got {value!r}.")
        if "dtype" in given:
            given["dtype"] = _dtype_name(given["dtype"])
        spread = given.get("parameter_spread")
        if isinstance(spread, (list, tuple)):  # one form, a tuple of floats: a checkpoint's list then compares equal
            try:
                given["parameter_spread"] = tuple(float(v) for v in spread)
            except (TypeError, ValueError) as exc:
                raise SolverOptionError(f"{who}: parameter_spread must hold numbers; got {spread!r}.") from exc
        start = _FLAT(**(cls() if base is None else base).as_dict())
        flat = _FLAT.from_kwargs(who, given, start).as_dict()
        parts = {g: c(**{k: flat[k] for k in (f.name for f in dataclasses.fields(c))}) for g, c in GROUPS.items()}
        opts = cls(**{k: flat[k] for k in BASE_FIELDS}, **parts)
        opts.validate(who)
        return opts

    @classmethod
    def describe(cls) -> list[OptionInfo]:
        """Every keyword the options take, with its type, default and documentation: base fields, then each group's."""
        return _FLAT.describe()

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The flat keywords (base fields first, then each group's fields, in order)."""
        return tuple(f.name for f in dataclasses.fields(_FLAT))

    def as_dict(self) -> dict[str, Any]:
        """The options as one flat dict, keyword -> value (as given to :meth:`from_kwargs`)."""
        flat = {k: getattr(self, k) for k in BASE_FIELDS}
        for group in GROUPS:
            flat.update(dataclasses.asdict(getattr(self, group)))
        return flat

    def validate(self, who: str) -> None:
        """Ranges beyond the types: positive sizes and rates, non-negative weights, a usable device."""
        v = self.as_dict()
        if v["box_relaxation"] != "auto" and (isinstance(v["box_relaxation"], str) or not v["box_relaxation"] >= 1):
            raise SolverOptionError(
                f"{who}: box_relaxation must be 'auto' or a number >= 1; got {v['box_relaxation']!r}."
            )
        if not 0 < v["relaxation_ramp"] <= 1:
            raise SolverOptionError(f"{who}: relaxation_ramp must be in (0, 1]; got {v['relaxation_ramp']!r}.")
        for key, words in (("skip_scale", ("start", "auto")), ("loss_scale", ("auto",)), ("lr", ("auto",))):
            if v[key] not in words and (isinstance(v[key], str) or not (v[key] > 0 and v[key] != math.inf)):
                allowed = " or ".join(repr(w) for w in words)
                raise SolverOptionError(f"{who}: {key} must be {allowed} or a positive number; got {v[key]!r}.")
        if v["report_starts"] < 0:
            raise SolverOptionError(f"{who}: report_starts must be a non-negative integer; got {v['report_starts']!r}.")
        if not v["far_ratio"] > 1:
            raise SolverOptionError(f"{who}: far_ratio must be a number above 1; got {v['far_ratio']!r}.")
        its = v["iterations"]
        if its != "auto" and (isinstance(its, (str, bool)) or its < 1):
            raise SolverOptionError(f"{who}: iterations must be a positive integer or 'auto'; got {its!r}.")
        for key in ("target_ratio", "time_limit"):
            if not (v[key] > 0):
                raise SolverOptionError(f"{who}: {key} must be a positive number; got {v[key]!r}.")
        for key in _POSITIVE_INTS:
            if v[key] < 1:
                raise SolverOptionError(f"{who}: {key} must be a positive integer; got {v[key]!r}.")
        if v["value_fit_iterations"] < 0:
            raise SolverOptionError(
                f"{who}: value_fit_iterations must be a non-negative integer; got {v['value_fit_iterations']!r}."
            )
        for key in _NON_NEGATIVE:
            if not math.isfinite(v[key]) or v[key] < 0:
                raise SolverOptionError(f"{who}: {key} must be a non-negative number; got {v[key]!r}.")
        for key in ("near_fraction", "visited_fraction"):
            if v[key] > 1:
                raise SolverOptionError(f"{who}: {key} must be in [0, 1]; got {v[key]!r}.")
        if not v["value_fit_lr"] > 0:
            raise SolverOptionError(f"{who}: value_fit_lr must be positive; got {v['value_fit_lr']!r}.")
        if v["device"].startswith("cuda") and not torch.cuda.is_available():
            raise SolverOptionError(f"{who}: device {v['device']!r} requested but CUDA is not available here.")

    def peak_lr(self, zero_start: bool, relaxed: bool = False) -> float:
        """The peak learning rate: ``lr``, or for ``"auto"`` 1e-1 from a zero start, 1e-3 from a law that
        needs the box homotopy (``relaxed``) and 1e-2 from any other law."""
        if self.schedule.lr != "auto":
            return float(self.schedule.lr)
        if zero_start:
            return 1e-1
        return 1e-3 if relaxed else 1e-2

    def training_dict(self) -> dict[str, Any]:
        """The options a checkpoint stores, flat: every field but the base ones (which say how to plan, not train)."""
        return {k: v for k, v in self.as_dict().items() if k not in BASE_FIELDS}

    @classmethod
    def from_checkpoint(cls: type[T], saved: Mapping[str, Any], who: str = "fbsde") -> tuple[T, list[str]]:
        """The options stored in a checkpoint header, from any version of the format.

        Keys this version does not know (and base fields, which checkpoints do not hold) are
        dropped; missing keys take their defaults, except ``head`` and ``loss_scale``: a header
        without them is of an earlier format version, whose network has the paper's head
        (``"lstm"``) and was trained on an unscaled loss (``1``).

        Returns
        -------
        options : FBSDEOptions
        notes : list of str
            One line per dropped key, saying which and why.

        Raises
        ------
        SolverOptionError
            If a stored value does not fit its option (a damaged or hand-edited header).
        """
        known = set(cls.names()) - set(BASE_FIELDS)
        saved = dict(saved)
        saved.setdefault("head", "lstm")  # checkpoints from before the option had the paper's head
        saved.setdefault("loss_scale", 1.0)  # ... and an unscaled loss
        dropped = sorted(k for k in saved if k not in known)
        notes = [
            f"{who}: the checkpoint's option {k}={saved[k]!r} is not an option of this version; ignored."
            for k in dropped
        ]
        return cls.from_kwargs(who, {k: v for k, v in saved.items() if k in known}), notes


#: Every training option with its default: a read-only view of ``FBSDEOptions().training_dict()`` (compatibility).
DEFAULT_OPTIONS: Mapping[str, Any] = MappingProxyType(FBSDEOptions().training_dict())
