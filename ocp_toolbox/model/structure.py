"""The structural questions backends ask of a problem, answered with CasADi from its expressions.

Is the discrete step affine (and with which matrices)? Is the reset affine? Are the dynamics
control-affine, ``xdot = f(x) + G(x) u``? Is the running cost ``q(x, p) + u^T R u``? Are the
costs quadratic (constant Hessian), and what are their parts? What are the first-order model
of the step and the reset, and the second-order expansion of the costs, around a point? And,
all at once, which of these structures does the problem have (:class:`ProblemFeatures`), which
is what backends declare their needs against (see :mod:`ocp_toolbox.contract.capabilities`)?

:class:`StructureQueries` holds the questions as methods; :class:`~ocp_toolbox.model.problem.OCP`
inherits them, so a backend asks ``ocp.affine_dynamics(who)``. A question that a backend needs
answered yes raises :class:`~ocp_toolbox.errors.UnsupportedProblemError` when the answer is no,
naming the backend (``who``). :class:`AffineModel` and :class:`QuadraticCost` are the forms of
the answers.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from ..errors import UnsupportedProblemError
from .least_squares import LeastSquaresSplit, split_least_squares
from .symbols import affine_parts, is_affine, nonsmooth_operations

__all__ = [
    "AffineModel",
    "QuadraticCost",
    "ProblemFeatures",
    "FEATURE_TEXT",
    "StructureQueries",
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


class StructureQueries:
    """The structural questions, as methods of the problem (mixed into :class:`~ocp_toolbox.model.problem.OCP`).

    They read the problem's symbols and expressions (the attributes declared below) and never
    change it.
    """

    name: str
    x: ca.SX
    u: ca.SX
    p: ca.SX
    nx: int
    nu: int
    np: int
    nh: int
    step: ca.Function
    reset: ca.Function
    path_rows: Any
    terminal_rows: Any
    continuous_time: bool
    dynamics_expr: ca.SX
    reset_expr: ca.SX
    running_cost_expr: ca.SX
    terminal_cost_expr: ca.SX
    path_expr: ca.SX
    diffusion: np.ndarray
    u_lb: np.ndarray
    u_ub: np.ndarray
    time_invariant: bool
    initial_state: np.ndarray
    parameter_values: np.ndarray
    check_state: Any
    check_parameter_values: Any
    sample_initial_states: Any
    cached: Any

    # ------------------------------------------------------------------ dynamics and reset
    @property
    def has_affine_dynamics(self) -> bool:
        """Whether the discrete step is affine in ``(x, u)``."""
        return is_affine(self.step(self.x, self.u, self.p), ca.vertcat(self.x, self.u))

    @property
    def has_affine_reset(self) -> bool:
        """Whether the reset map is affine in ``x``."""
        return is_affine(self.reset_expr, self.x)

    def is_linear(self) -> bool:
        """Whether dynamics and reset are affine (a linear(-affine) problem)."""
        return self.has_affine_dynamics and self.has_affine_reset

    def affine_dynamics(self, who: str = "this backend") -> AffineModel:
        """Matrices of the discrete step ``x+ = A x + B u + c``.

        Raises
        ------
        UnsupportedProblemError
            If the discrete step is not affine.
        """
        step = self.step(self.x, self.u, self.p)
        if not is_affine(step, ca.vertcat(self.x, self.u)):
            raise refusal(who, "affine_dynamics", f"the dynamics of {self.name!r} are nonlinear")
        self.parameter_free_model_check(who)
        return AffineModel(*affine_parts(step, self.x, self.u))

    def parameter_free_model_check(self, who: str = "this backend") -> None:
        """Check that neither the dynamics nor the reset use the parameters.

        Raises
        ------
        UnsupportedProblemError
            If one of them does (its matrices would then change with the parameter table).
        """
        for what, expr in (("dynamics", self.dynamics_expr), ("reset", self.reset_expr)):
            if self.np and ca.depends_on(expr, self.p):
                raise refusal(who, "parameter_free_model", f"the {what} of {self.name!r} use the parameters")

    def linearize(self, x: Any, u: Any, p: Any = None) -> AffineModel:
        """First-order model of the discrete step around ``(x, u)``: ``x+ ~ A x + B u + c``.

        ``p`` is the parameter vector the model is taken at (default the table's first row).
        """
        x = self.check_state(x, "linearization state")
        u = np.asarray(u, dtype=float).reshape(self.nu)
        p = self.parameter_values[0] if p is None else np.asarray(p, dtype=float).reshape(self.np)
        z = ca.vertcat(self.x, self.u)
        step = self.step(self.x, self.u, self.p)
        J = ca.Function("J", [self.x, self.u, self.p], [ca.jacobian(step, z), step])
        jac, val = J(x, u, p)
        jac = np.array(jac, dtype=float).reshape(self.nx, self.nx + self.nu)
        A, B = jac[:, : self.nx], jac[:, self.nx :]
        return AffineModel(A, B, np.array(val, dtype=float).reshape(-1) - A @ x - B @ u)

    def affine_reset(self, who: str = "this backend") -> AffineModel:
        """The reset as ``x+ = S x + s``, returned as ``AffineModel(S, B=(nx, 0), s)``.

        Raises
        ------
        UnsupportedProblemError
            If the reset map is not affine.
        """
        if not self.has_affine_reset:
            raise refusal(
                who,
                "affine_reset",
                f"the reset of {self.name!r} is nonlinear",
                f"{OTHER_BACKENDS}, or give it as (S, s)",
            )
        self.parameter_free_model_check(who)
        return self.linearize_reset(np.zeros(self.nx))

    def linearize_reset(self, x: Any, p: Any = None) -> AffineModel:
        """First-order model of the reset around ``x``: ``x+ ~ S x + s`` (exact for affine resets).

        ``p`` is the parameter vector the reset is taken at (default the table's first row).
        """
        x = self.check_state(x, "linearization state")
        p = self.parameter_values[0] if p is None else np.asarray(p, dtype=float).reshape(self.np)
        J = ca.Function("J", [self.x, self.p], [ca.jacobian(self.reset_expr, self.x), self.reset_expr])
        jac, val = J(x, p)
        S = np.array(jac, dtype=float).reshape(self.nx, self.nx)
        return AffineModel(S, np.zeros((self.nx, 0)), np.array(val, dtype=float).reshape(-1) - S @ x)

    def control_affine(self, who: str = "this backend") -> tuple[ca.Function, ca.Function]:
        """Continuous dynamics as ``xdot = f(x) + G(x) u``; returns CasADi functions ``f(x)`` and ``G(x)``.

        Raises
        ------
        UnsupportedProblemError
            If the dynamics are nonlinear in the controls.
        """
        if not self.continuous_time:
            raise refusal(who, "continuous_time", f"{self.name!r} is given as a discrete-time model")
        self.parameter_free_model_check(who)
        f = self.dynamics_expr
        G = ca.jacobian(f, self.u)
        if ca.depends_on(G, self.u):
            raise refusal(who, "control_affine", f"the dynamics of {self.name!r} are nonlinear in the controls")
        drift = ca.substitute(f, self.u, ca.DM.zeros(self.nu))
        return (
            ca.Function("drift", [self.x], [drift], ["x"], ["f"]),
            ca.Function("G", [self.x], [G], ["x"], ["G"]),
        )

    def controls_in_noise_range(self, who: str = "this backend") -> None:
        """Check that the control channels ``G(x)`` lie in the range of the diffusion ``Sigma``.

        Checked at the nominal start and four starts sampled from the start distribution (seed 0).

        Raises
        ------
        UnsupportedProblemError
            If the dynamics are not control-affine, or ``G(x)`` has a part outside the range of ``Sigma``.
        """
        _, G = self.control_affine(who)
        sigma = np.asarray(self.diffusion, dtype=float)
        probes = [self.initial_state] + list(self.sample_initial_states(4, 0))
        proj = sigma @ np.linalg.pinv(sigma) if np.abs(sigma).max(initial=0.0) > 0 else np.zeros((self.nx, self.nx))
        for x in probes:
            Gx = np.array(G(x), dtype=float).reshape(self.nx, self.nu)
            resid = Gx - proj @ Gx
            scale = max(1.0, float(np.abs(Gx).max(initial=0.0)))
            if np.abs(resid).max(initial=0.0) > 1e-9 * scale:
                why = " (the diffusion is zero)" if not proj.any() else ""
                raise refusal(who, "controls_in_noise_range", f"for {self.name!r} they are not{why}")

    # ------------------------------------------------------------------ costs
    def control_cost_matrix(self, who: str = "this backend") -> np.ndarray:
        """``R`` such that the running cost is ``q(x, p) + u^T R u``, ``R`` symmetric positive definite.

        Raises
        ------
        UnsupportedProblemError
            If the running cost has another form (x-u cross terms, a linear term in ``u``, a
            curvature in ``u`` that depends on the state) or ``R`` is not positive definite.
        """
        lu = ca.gradient(self.running_cost_expr, self.u)
        H = ca.jacobian(lu, self.u)
        zero_u = ca.substitute(lu, self.u, ca.DM.zeros(self.nu))
        if ca.depends_on(H, ca.vertcat(self.x, self.u, self.p)) or ca.depends_on(
            ca.vertcat(zero_u, ca.SX(1)), ca.vertcat(self.x, self.p)
        ):
            raise refusal(
                who,
                "separable_control_cost",
                f"the running cost of {self.name!r} is not quadratic in u, has x-u cross terms or a curvature in u "
                "that depends on the state",
            )
        linear = np.array(ca.evalf(zero_u), dtype=float).reshape(-1)
        if np.abs(linear).max(initial=0.0) > 0:
            detail = f"the running cost of {self.name!r} has a linear term in u"
            raise refusal(who, "separable_control_cost", detail)
        R = 0.5 * np.array(ca.evalf(H), dtype=float).reshape(self.nu, self.nu)
        if self.nu and np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
            raise refusal(
                who,
                "separable_control_cost",
                f"the running cost of {self.name!r} has R with eigenvalues {np.linalg.eigvalsh(R)}",
                "add a strictly positive u^T R u term",
            )
        return R

    def _quadratic(self, expr: ca.SX, z: ca.SX, what: str, who: str, psd: bool) -> QuadraticCost:
        grad = ca.gradient(expr, z)
        H = ca.jacobian(grad, z)
        if ca.depends_on(H, ca.vertcat(z, self.p)):
            raise refusal(
                who,
                "quadratic_costs",
                f"the {what} of {self.name!r} is not quadratic (or its curvature depends on parameters)",
            )
        hessian = np.array(ca.evalf(H), dtype=float).reshape(z.size1(), z.size1())
        hessian = 0.5 * (hessian + hessian.T)
        if psd and z.size1() and np.linalg.eigvalsh(hessian).min() < -1e-10 * max(1.0, np.abs(hessian).max()):
            raise refusal(
                who,
                "convex_costs",
                f"the {what} of {self.name!r} has Hessian eigenvalues down to {np.linalg.eigvalsh(hessian).min():.3g}",
            )
        zero = ca.DM.zeros(z.size1())
        linear = ca.Function("h", [self.p], [ca.substitute(grad, z, zero)], ["p"], ["h"])
        constant = ca.Function("c0", [self.p], [ca.substitute(expr, z, zero)], ["p"], ["c0"])
        return QuadraticCost(hessian, linear, constant)

    def quadratic_running_cost(self, who: str = "this backend", psd: bool = True) -> QuadraticCost:
        """The running cost *rate* as ``1/2 z^T H z + h(p)^T z + c0(p)`` with ``z = [x; u]``.

        Raises
        ------
        UnsupportedProblemError
            If it is not quadratic with a constant Hessian (or, with ``psd``, not convex).
        """
        return self._quadratic(self.running_cost_expr, ca.vertcat(self.x, self.u), "running cost", who, psd)

    def quadratic_terminal_cost(self, who: str = "this backend", psd: bool = True) -> QuadraticCost:
        """The terminal cost as ``1/2 x^T H x + h(p)^T x + c0(p)``.

        Raises
        ------
        UnsupportedProblemError
            If it is not quadratic with a constant Hessian (or, with ``psd``, not convex).
        """
        return self._quadratic(self.terminal_cost_expr, self.x, "terminal cost", who, psd)

    def quadratic_expansion(self, x: Any, u: Any, parameter_values: Any = None) -> tuple[QuadraticCost, QuadraticCost]:
        """Second-order Taylor expansions of running and terminal cost around ``(x, u)``, in absolute coordinates.

        Exact for quadratic costs. Returned in the same form as :meth:`quadratic_running_cost`;
        a Hessian that depends on the parameters is taken at the first row of
        ``parameter_values`` (default the problem's own table).
        """
        table = self.check_parameter_values(parameter_values)
        xs = self.check_state(x, "expansion state")
        us = np.asarray(u, dtype=float).reshape(self.nu)
        p = self.p

        def expand(expr: ca.SX, z: ca.SX, zbar: np.ndarray) -> QuadraticCost:
            grad = ca.gradient(expr, z)
            Hfun = ca.Function("H", [z, p], [ca.jacobian(grad, z), grad, expr])
            Hv, gv, ev = Hfun(ca.DM(zbar), p)
            lin = gv - ca.mtimes(Hv, ca.DM(zbar))
            const = ev - ca.dot(gv, ca.DM(zbar)) + 0.5 * ca.dot(ca.DM(zbar), ca.mtimes(Hv, ca.DM(zbar)))
            hess = ca.Function("H", [p], [Hv])(table[0]) if self.np else ca.evalf(Hv)
            hess = np.array(hess, dtype=float).reshape(z.size1(), z.size1())
            return QuadraticCost(0.5 * (hess + hess.T), ca.Function("h", [p], [lin]), ca.Function("c0", [p], [const]))

        z = ca.vertcat(self.x, self.u)
        return (
            expand(self.running_cost_expr, z, np.concatenate([xs, us])),
            expand(self.terminal_cost_expr, self.x, xs),
        )

    # ------------------------------------------------------------------ all at once
    def least_squares_costs(self) -> tuple[LeastSquaresSplit, LeastSquaresSplit]:
        """The running and terminal costs split into ``sum(residuals**2) + rest`` (read from their expressions).

        The running cost's split is in ``[x; u]``, the terminal cost's in ``x``; see
        :mod:`ocp_toolbox.model.least_squares`. Both are least squares (``is_least_squares``)
        when a Gauss-Newton Hessian of theirs is a positive semi-definite model of the cost.
        """

        def split() -> tuple[LeastSquaresSplit, LeastSquaresSplit]:
            running = split_least_squares(self.running_cost_expr, ca.vertcat(self.x, self.u))
            return running, split_least_squares(self.terminal_cost_expr, self.x)

        return self.cached("least_squares_costs", split)

    @property
    def features(self) -> ProblemFeatures:
        """Which structures the problem has (:class:`ProblemFeatures`), answered once and kept."""
        return self.cached("features", self._features)

    def _features(self) -> ProblemFeatures:
        details: dict[str, str] = {}

        def holds(name: str, question: Any) -> bool:
            try:
                question()
            except UnsupportedProblemError as exc:
                details[name] = exc.detail or str(exc)
                return False
            return True

        quadratic = holds("quadratic_costs", lambda: self._quadratic_pair(psd=False))
        xu = ca.vertcat(self.x, self.u)
        affine_path = is_affine(self.path_expr, xu)
        if not affine_path:
            details["affine_path_constraints"] = f"h(x, u, p) of {self.name!r} is nonlinear in x or u"
        affine_terminal = is_affine(self.terminal_rows.expr, self.x)
        if not affine_terminal:
            details["affine_terminal_constraints"] = f"h_T(x, p) of {self.name!r} is nonlinear in x"
        if self.time_invariant:
            details["phased"] = f"{self.name!r} is time-invariant (phase_duration=None)"
        if not self.continuous_time:
            details["continuous_time"] = f"{self.name!r} is given as a discrete-time model"
        mixed = np.flatnonzero(self.path_rows.mixed)
        if mixed.size:
            details["state_path_constraints"] = (
                f"path-constraint row(s) {mixed.tolist()} of {self.name!r} involve the controls"
            )
        if self.terminal_rows.n:
            details["no_terminal_constraints"] = f"{self.name!r} has {self.terminal_rows.n} terminal-constraint row(s)"
        kinks = {
            what: ops
            for what, expr in (
                ("dynamics", self.dynamics_expr),
                ("reset", self.reset_expr),
                ("running_cost", self.running_cost_expr),
                ("terminal_cost", self.terminal_cost_expr),
                ("path_constraints", self.path_expr),
                ("terminal_constraints", self.terminal_rows.expr),
            )
            if (ops := nonsmooth_operations(expr))
        }
        if kinks:
            details["smooth"] = "; ".join(
                f"{what} of {self.name!r} uses {', '.join(ops)}" for what, ops in kinks.items()
            )
        soft = self.path_rows.any_soft or self.terminal_rows.any_soft
        if soft:
            details["hard_constraints"] = f"{self.name!r} declares soft constraint rows"
        return ProblemFeatures(
            phased=not self.time_invariant,
            affine_dynamics=holds("affine_dynamics", self.affine_dynamics),
            affine_reset=holds("affine_reset", self.affine_reset),
            quadratic_costs=quadratic,
            convex_costs=quadratic and holds("convex_costs", lambda: self._quadratic_pair(psd=True)),
            affine_path_constraints=affine_path,
            affine_terminal_constraints=affine_terminal,
            continuous_time=self.continuous_time,
            parameter_free_model=holds("parameter_free_model", self.parameter_free_model_check),
            state_path_constraints=not mixed.size,
            no_terminal_constraints=not self.terminal_rows.n,
            hard_constraints=not soft,
            control_affine=holds("control_affine", self.control_affine),
            separable_control_cost=holds("separable_control_cost", self.control_cost_matrix),
            controls_in_noise_range=holds("controls_in_noise_range", self.controls_in_noise_range),
            smooth=not kinks,
            path_constraints=bool(self.nh),
            control_bounds=bool(np.isfinite(self.u_lb).any() or np.isfinite(self.u_ub).any()),
            parameters=bool(self.np),
            details=details,
        )

    def _quadratic_pair(self, psd: bool) -> tuple[QuadraticCost, QuadraticCost]:
        return self.quadratic_running_cost(psd=psd), self.quadratic_terminal_cost(psd=psd)
