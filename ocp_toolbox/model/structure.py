"""The structural questions backends ask of a problem, answered with CasADi from its expressions.

Is the discrete step affine (and with which matrices)? Is the reset affine? Are the dynamics
control-affine, ``xdot = f(x) + G(x) u``? Is the running cost ``q(x, p) + u^T R u``? Are the
costs quadratic (constant Hessian), and what are their parts? What are the first-order model
of the step and the reset, and the second-order expansion of the costs, around a point? And,
all at once, which of these structures does the problem have (:class:`ProblemFeatures`), which
is what backends declare their needs against (see :mod:`ocp_toolbox.contract.capabilities`)?

:class:`~ocp_toolbox.model.problem.OCP` is composed of parts, and each part answers the
questions about what it holds (:class:`~ocp_toolbox.model.dynamics.Dynamics` the model's,
:class:`~ocp_toolbox.model.costs.Costs` the costs'); the OCP asks them for a backend, so a
backend asks ``ocp.affine_dynamics(who)``. A question that a backend needs answered yes raises
:class:`~ocp_toolbox.errors.UnsupportedProblemError` when the answer is no, naming the backend
(``who``). This module holds the forms of the answers (:class:`AffineModel`,
:class:`QuadraticCost`), the refusal, and :func:`problem_features`, all the answers at once.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from ..errors import UnsupportedProblemError
from .symbols import is_affine, nonsmooth_operations

__all__ = [
    "AffineModel",
    "QuadraticCost",
    "ProblemFeatures",
    "FEATURE_TEXT",
    "problem_features",
    "refusal",
    "OTHER_BACKENDS",
]

#: Where a refusal points the user (the backends that take a problem are known to the registry, not here).
OTHER_BACKENDS = "ot.available_solvers(ocp) lists the backends that take it"


@dataclass(frozen=True)
class AffineModel:
    """Affine map ``x+ = A x + B u + c`` (``B`` is ``(nx, 0)`` for a reset map)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class QuadraticCost:
    """A cost ``1/2 z^T H z + h(p)^T z + c0(p)`` in ``z`` (``[x; u]`` or ``x``).

    ``hessian`` is constant; ``linear`` and ``constant`` are CasADi functions of the
    parameter vector ``p``.
    """

    hessian: np.ndarray
    linear: ca.Function
    constant: ca.Function


#: What each field of :class:`ProblemFeatures` means, in the words a refusal uses ("needs ...").
FEATURE_TEXT: dict[str, str] = {
    "phased": "phases (OCP(..., phase_duration=T))",
    "affine_dynamics": "linear (affine) dynamics x+ = A x + B u + c",
    "affine_reset": "an affine reset map x+ = S x + s",
    "quadratic_costs": "quadratic running and terminal costs with constant Hessians",
    "convex_costs": "convex costs (positive semi-definite Hessians)",
    "affine_path_constraints": "path constraints affine in the states and controls",
    "affine_terminal_constraints": "terminal constraints affine in the state",
    "continuous_time": "a continuous-time model xdot = f(x, u, p) (not discretization='discrete')",
    "parameter_free_model": "a model (dynamics and reset) that does not depend on the parameters",
    "state_path_constraints": "path constraints of the states alone (no row that involves the controls)",
    "no_terminal_constraints": "no terminal constraints",
    "hard_constraints": "hard constraints only (no soft rows)",
    "control_affine": "control-affine dynamics xdot = f(x) + G(x) u",
    "separable_control_cost": "a running cost q(x, p) + u^T R u with R positive-definite (no x-u cross terms, "
    "no linear term in u)",
    "controls_in_noise_range": "the control channels G(x) in the range of the diffusion Sigma",
    "smooth": "twice-differentiable dynamics, reset, costs and constraints (no fabs, fmin, fmax, if_else, floor, "
    "sign or comparisons)",
}


@dataclass(frozen=True)
class ProblemFeatures:
    """Which structures a problem has: the answers to every structural question at once, as data.

    Each boolean field is one structure (its meaning in :data:`FEATURE_TEXT`); ``details`` says,
    for a structure the problem lacks, what is in the way (e.g. the Hessian eigenvalue). Backends
    declare which of them they need (:class:`ocp_toolbox.contract.capabilities.Capabilities`),
    so the backends that take a problem are known without building any.

    Attributes
    ----------
    phased : bool
        The problem has phases (``phase_duration``); false for a time-invariant one.
    affine_dynamics, affine_reset : bool
        The discrete step is affine in ``(x, u)``; the reset is affine in ``x``.
    quadratic_costs : bool
        Running and terminal costs are quadratic with Hessians that depend on nothing.
    convex_costs : bool
        Quadratic with positive semi-definite Hessians.
    affine_path_constraints : bool
        ``h`` is affine in the states and controls (true without path constraints).
    affine_terminal_constraints : bool
        ``h_T`` is affine in the state (true without terminal constraints).
    continuous_time : bool
        The dynamics are continuous in time (not ``discretization="discrete"``).
    parameter_free_model : bool
        Neither the dynamics nor the reset use the parameters.
    state_path_constraints : bool
        No path-constraint row involves the controls.
    no_terminal_constraints : bool
        The problem has no terminal constraints.
    hard_constraints : bool
        No constraint row is soft.
    control_affine : bool
        ``xdot = f(x) + G(x) u``.
    separable_control_cost : bool
        The running cost is ``q(x, p) + u^T R u`` with ``R`` positive definite.
    controls_in_noise_range : bool
        ``G(x)`` lies in the range of the diffusion at the nominal start and four sampled starts.
    smooth : bool
        No expression of the problem uses an operation that is not twice differentiable.
    path_constraints, control_bounds, parameters : bool
        The problem has path constraints, a finite control bound, parameters.
    details : dict
        Feature name -> what is in the way, for the features the problem lacks.
    """

    phased: bool
    affine_dynamics: bool
    affine_reset: bool
    quadratic_costs: bool
    convex_costs: bool
    affine_path_constraints: bool
    affine_terminal_constraints: bool
    continuous_time: bool
    parameter_free_model: bool
    state_path_constraints: bool
    no_terminal_constraints: bool
    hard_constraints: bool
    control_affine: bool
    separable_control_cost: bool
    controls_in_noise_range: bool
    smooth: bool
    path_constraints: bool
    control_bounds: bool
    parameters: bool
    details: dict[str, str]

    def lacking(self) -> list[str]:
        """Names of the structures of :data:`FEATURE_TEXT` the problem does not have."""
        return [f.name for f in fields(self) if f.name in FEATURE_TEXT and not getattr(self, f.name)]


def refusal(who: str, feature: str, detail: str, hint: str = OTHER_BACKENDS) -> UnsupportedProblemError:
    """The error for a problem lacking ``feature`` (a key of :data:`FEATURE_TEXT`); ``detail``: what is in the way."""
    return UnsupportedProblemError(
        f"{who} needs {FEATURE_TEXT[feature]}, but {detail}; {hint}.", feature=feature, detail=detail
    )


def problem_features(ocp: Any) -> ProblemFeatures:
    """Which structures ``ocp`` has, asked of its parts (what :attr:`ocp_toolbox.OCP.features` keeps).

    Parameters
    ----------
    ocp : OCP
        Read through its parts (``model``, ``costs``, ``constraints``) and its public questions.
    """
    details: dict[str, str] = {}

    def holds(name: str, question: Any) -> bool:
        try:
            question()
        except UnsupportedProblemError as exc:
            details[name] = exc.detail or str(exc)
            return False
        return True

    name, model, costs, rows = ocp.name, ocp.model, ocp.costs, ocp.constraints
    quadratic = holds("quadratic_costs", lambda: costs.quadratic_pair(psd=False))
    affine_path = is_affine(rows.path_rows.expr, ca.vertcat(ocp.x, ocp.u))
    if not affine_path:
        details["affine_path_constraints"] = f"h(x, u, p) of {name!r} is nonlinear in x or u"
    affine_terminal = is_affine(rows.terminal_rows.expr, ocp.x)
    if not affine_terminal:
        details["affine_terminal_constraints"] = f"h_T(x, p) of {name!r} is nonlinear in x"
    if ocp.time_invariant:
        details["phased"] = f"{name!r} is time-invariant (phase_duration=None)"
    if not model.continuous_time:
        details["continuous_time"] = f"{name!r} is given as a discrete-time model"
    mixed = np.flatnonzero(rows.path_rows.mixed)
    if mixed.size:
        details["state_path_constraints"] = f"path-constraint row(s) {mixed.tolist()} of {name!r} involve the controls"
    if rows.terminal_rows.n:
        details["no_terminal_constraints"] = f"{name!r} has {rows.terminal_rows.n} terminal-constraint row(s)"
    kinks = _nonsmooth_parts(model, costs, rows)
    if kinks:
        details["smooth"] = "; ".join(f"{what} of {name!r} uses {', '.join(ops)}" for what, ops in kinks.items())
    soft = rows.path_rows.any_soft or rows.terminal_rows.any_soft
    if soft:
        details["hard_constraints"] = f"{name!r} declares soft constraint rows"
    return ProblemFeatures(
        phased=not ocp.time_invariant,
        affine_dynamics=holds("affine_dynamics", ocp.affine_dynamics),
        affine_reset=holds("affine_reset", ocp.affine_reset),
        quadratic_costs=quadratic,
        convex_costs=quadratic and holds("convex_costs", lambda: costs.quadratic_pair(psd=True)),
        affine_path_constraints=affine_path,
        affine_terminal_constraints=affine_terminal,
        continuous_time=model.continuous_time,
        parameter_free_model=holds("parameter_free_model", ocp.parameter_free_model_check),
        state_path_constraints=not mixed.size,
        no_terminal_constraints=not rows.terminal_rows.n,
        hard_constraints=not soft,
        control_affine=holds("control_affine", ocp.control_affine),
        separable_control_cost=holds("separable_control_cost", ocp.control_cost_matrix),
        controls_in_noise_range=holds("controls_in_noise_range", ocp.controls_in_noise_range),
        smooth=not kinks,
        path_constraints=bool(rows.path_rows.n),
        control_bounds=rows.has_control_bounds,
        parameters=bool(ocp.np),
        details=details,
    )


def _nonsmooth_parts(model: Any, costs: Any, rows: Any) -> dict[str, list[str]]:
    """Expression name -> the operations in it that are not twice differentiable, for the expressions that have any."""
    named = {
        "dynamics": model.dynamics_expr,
        "reset": model.reset_expr,
        "running_cost": costs.running_cost_expr,
        "terminal_cost": costs.terminal_cost_expr,
        "path_constraints": rows.path_rows.expr,
        "terminal_constraints": rows.terminal_rows.expr,
    }
    return {what: ops for what, expr in named.items() if (ops := nonsmooth_operations(expr))}
