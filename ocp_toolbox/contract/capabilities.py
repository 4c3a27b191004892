"""What each backend takes, declared as data, so the backends that take a problem are known without building any.

A backend declares a :class:`Capabilities` (its class attribute ``capabilities``): which kinds of
problem it takes (nonlinear dynamics, non-quadratic costs, nonlinear path constraints,
time-invariant problems), which further structures it needs (fields of
:class:`~ocp_toolbox.model.structure.ProblemFeatures`, e.g. control-affine dynamics), what it
does with the constraints it takes (enforces, penalises or ignores them), whether it follows new
parameters at run time and how its controller answers a batch. :meth:`Capabilities.refusal`
checks a problem's :attr:`~ocp_toolbox.model.problem.OCP.features` against the declaration; the
base :meth:`~ocp_toolbox.contract.solver.Solver.check_problem`, ``ot.available_solvers(ocp)`` and
the refusal messages that suggest another backend all read it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from ..model.structure import FEATURE_TEXT, ProblemFeatures

__all__ = ["Capabilities", "LINEAR_QUADRATIC"]

# Structures that only mean something when another one holds: not listed as missing beside it.
_IMPLIED_BY = {
    "convex_costs": ("quadratic_costs",),
    "control_affine": ("continuous_time", "parameter_free_model"),
    "controls_in_noise_range": ("control_affine", "continuous_time", "parameter_free_model"),
    "affine_terminal_constraints": ("no_terminal_constraints",),
}


@dataclass(frozen=True)
class Capabilities:
    """What a backend takes (the defaults: everything; a backend declares what it does not).

    Attributes
    ----------
    nonlinear_dynamics : bool
        Takes dynamics and resets that are not affine.
    nonquadratic_costs : bool
        Takes costs that are not convex quadratics.
    nonlinear_path_constraints : bool
        Takes path constraints that are not affine in the state.
    time_invariant : bool
        Takes problems without phases (``phase_duration=None``).
    discrete_models : bool
        Takes models given as their step (``discretization="discrete"``).
    parametric_models : bool
        Takes dynamics and resets that use the parameters (changed at run time with the table).
    mixed_constraints : bool
        Takes path-constraint rows that involve the controls.
    soft_constraints : bool
        Takes declared soft rows (and prices them as the problem says).
    path_constraints : {"enforced", "penalised", "ignored"}
        What it does with path constraints: hard constraints (softened only as a flagged fallback),
        a penalty in the cost, or nothing (documented; ``ot.evaluate`` still reports violations).
    terminal_constraints : {"enforced", "penalised", "ignored", "refused"}
        What it does with terminal constraints; ``"refused"``: it does not take a problem with them.
    control_bounds : {"enforced", "ignored"}
        What it does with the control box (the simulator clips applied controls either way).
    parameters_at_run_time : bool
        Follows ``solver.set_parameter_values(table)`` without a rebuild.
    batch : {"per row", "vectorised"}
        How its controller answers a batch ``(B, nx)``: one solve per row, or one vectorised call.
    needs : tuple of str
        Further structures the problem must have (fields of
        :class:`~ocp_toolbox.model.structure.ProblemFeatures`, e.g. ``"control_affine"``).
    hints : mapping
        Structure -> the backend's own words on why it needs it and what to do, added to a refusal.
    """

    nonlinear_dynamics: bool = True
    nonquadratic_costs: bool = True
    nonlinear_path_constraints: bool = True
    time_invariant: bool = True
    discrete_models: bool = True
    parametric_models: bool = True
    mixed_constraints: bool = True
    soft_constraints: bool = True
    path_constraints: Literal["enforced", "penalised", "ignored"] = "enforced"
    terminal_constraints: Literal["enforced", "penalised", "ignored", "refused"] = "enforced"
    control_bounds: Literal["enforced", "ignored"] = "enforced"
    parameters_at_run_time: bool = True
    batch: Literal["per row", "vectorised"] = "per row"
    needs: tuple[str, ...] = ()
    hints: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [n for n in (*self.needs, *self.hints) if n not in FEATURE_TEXT]
        if unknown:
            raise ValueError(f"unknown structure(s) {unknown}; use names of {', '.join(FEATURE_TEXT)}.")

    def required(self) -> list[str]:
        """The structures (fields of ``ProblemFeatures``) a problem must have for this backend."""
        needed = []
        if not self.nonlinear_dynamics:
            needed += ["affine_dynamics", "affine_reset"]
        if not self.nonquadratic_costs:
            needed += ["quadratic_costs", "convex_costs"]
        if not self.nonlinear_path_constraints:
            needed += ["affine_path_constraints", "affine_terminal_constraints"]
        if not self.time_invariant:
            needed.append("phased")
        if not self.discrete_models:
            needed.append("continuous_time")
        if not self.parametric_models:
            needed.append("parameter_free_model")
        if not self.mixed_constraints:
            needed.append("state_path_constraints")
        if self.terminal_constraints == "refused":
            needed.append("no_terminal_constraints")
        if not self.soft_constraints:
            needed.append("hard_constraints")
        return needed + [n for n in self.needs if n not in needed]

    def missing(self, features: ProblemFeatures) -> list[str]:
        """The required structures the problem lacks (one implied by another missing one is not repeated)."""
        lacking = [n for n in self.required() if not getattr(features, n)]
        return [n for n in lacking if not set(_IMPLIED_BY.get(n, ())) & set(lacking)]

    def refusal(self, who: str, features: ProblemFeatures) -> str | None:
        """Why backend ``who`` refuses a problem with these ``features``, or ``None`` when it takes it."""
        missing = self.missing(features)
        if not missing:
            return None
        parts = []
        for name in missing:
            part = f"{FEATURE_TEXT[name]}, but {features.details.get(name, 'the problem does not have it')}"
            hint = self.hints.get(name)
            parts.append(f"{part} ({hint})" if hint else part)
        return f"{who} needs " + "; it also needs ".join(parts) + "."


#: What a backend built on the linear-quadratic tables (:func:`ocp_toolbox.lq.tables.linear_quadratic_data`)
#: takes: affine models that do not use the parameters, convex quadratic costs, affine constraint rows.
LINEAR_QUADRATIC = Capabilities(
    nonlinear_dynamics=False,
    nonquadratic_costs=False,
    nonlinear_path_constraints=False,
    parametric_models=False,
)
