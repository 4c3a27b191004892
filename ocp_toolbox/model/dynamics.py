"""The model part of a problem: its dynamics, the reset between phases and the noise, compiled and questioned.

:func:`dynamics_part` checks the keywords of :class:`~ocp_toolbox.model.problem.OCP` that define
the model (``diffusion``, ``discretization``, ``reset``) and returns :class:`Dynamics`, which holds
the compiled step, continuous dynamics and reset, and answers the structural questions about
them: is the step affine (and its matrices), is the reset affine, is the model control-affine, do
the controls act in the range of the noise, do the parameters reach the model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ProblemDefinitionError
from .discretization import DISCRETIZATIONS, discrete_step
from .parts import ProblemPart
from .structure import OTHER_BACKENDS, AffineModel, refusal
from .symbols import affine_parts, is_affine
from .validation import expression, finite_array

__all__ = ["Dynamics", "dynamics_part"]


@dataclass(frozen=True, eq=False)
class Dynamics(ProblemPart):
    """The compiled model ``x+ = F(x, u, p)``, the reset ``x+ = reset(x, p)`` and the diffusion ``Sigma``.

    Attributes
    ----------
    dynamics_expr : casadi.SX
        ``f(x, u, p)`` as given (continuous right-hand side, or the step for ``"discrete"``).
    discretization : str
    continuous_time : bool
        ``discretization != "discrete"``.
    continuous_dynamics : casadi.Function or None
        ``xdot = f(x, u, p)`` of a continuous-time model.
    step : casadi.Function
        The discrete step ``(x, u, p) -> x_next``.
    reset_expr : casadi.SX
    reset : casadi.Function
        ``(x, p) -> x_reset``.
    diffusion : ndarray, shape (nx, nw)
        Read-only.
    """

    dynamics_expr: ca.SX
    discretization: str
    continuous_time: bool
    continuous_dynamics: ca.Function | None
    step: ca.Function
    reset_expr: ca.SX
    reset: ca.Function
    diffusion: np.ndarray

    @property
    def nw(self) -> int:
        """Number of noise channels (columns of the diffusion)."""
        return int(self.diffusion.shape[1])

    # ------------------------------------------------------------------ affine structure
    @property
    def has_affine_dynamics(self) -> bool:
        """Whether the discrete step is affine in ``(x, u)``."""
        return is_affine(self.step(self.x, self.u, self.p), ca.vertcat(self.x, self.u))

    @property
    def has_affine_reset(self) -> bool:
        """Whether the reset map is affine in ``x``."""
        return is_affine(self.reset_expr, self.x)

    def affine_dynamics(self, who: str) -> AffineModel:
        """Matrices of the discrete step ``x+ = A x + B u + c``; refused where it is not affine."""
        step = self.step(self.x, self.u, self.p)
        if not is_affine(step, ca.vertcat(self.x, self.u)):
            raise refusal(who, "affine_dynamics", f"the dynamics of {self.name!r} are nonlinear")
        self.parameter_free_model_check(who)
        return AffineModel(*affine_parts(step, self.x, self.u))

    def parameter_free_model_check(self, who: str) -> None:
        """Refuse a model whose dynamics or reset use the parameters (its matrices would move with the table)."""
        for what, expr in (("dynamics", self.dynamics_expr), ("reset", self.reset_expr)):
            if self.p.size1() and ca.depends_on(expr, self.p):
                raise refusal(who, "parameter_free_model", f"the {what} of {self.name!r} use the parameters")

    def linearize(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> AffineModel:
        """First-order model of the step around checked ``(x, u)`` at parameter vector ``p``."""
        nx = self.x.size1()
        z = ca.vertcat(self.x, self.u)
        step = self.step(self.x, self.u, self.p)
        J = ca.Function("J", [self.x, self.u, self.p], [ca.jacobian(step, z), step])
        jac, val = J(x, u, p)
        jac = np.array(jac, dtype=float).reshape(nx, nx + self.u.size1())
        A, B = jac[:, :nx], jac[:, nx:]
        return AffineModel(A, B, np.array(val, dtype=float).reshape(-1) - A @ x - B @ u)

    def affine_reset(self, who: str, p: np.ndarray) -> AffineModel:
        """The reset as ``AffineModel(S, B=(nx, 0), s)``; refused where it is not affine."""
        if not self.has_affine_reset:
            raise refusal(
                who,
                "affine_reset",
                f"the reset of {self.name!r} is nonlinear",
                f"{OTHER_BACKENDS}, or give it as (S, s)",
            )
        self.parameter_free_model_check(who)
        return self.linearize_reset(np.zeros(self.x.size1()), p)

    def linearize_reset(self, x: np.ndarray, p: np.ndarray) -> AffineModel:
        """First-order model of the reset around a checked ``x`` at parameter vector ``p``."""
        nx = self.x.size1()
        J = ca.Function("J", [self.x, self.p], [ca.jacobian(self.reset_expr, self.x), self.reset_expr])
        jac, val = J(x, p)
        S = np.array(jac, dtype=float).reshape(nx, nx)
        return AffineModel(S, np.zeros((nx, 0)), np.array(val, dtype=float).reshape(-1) - S @ x)

    # ------------------------------------------------------------------ control-affine structure
    def control_affine(self, who: str) -> tuple[ca.Function, ca.Function]:
        """``xdot = f(x) + G(x) u`` as CasADi functions ``f(x)`` and ``G(x)``; refused otherwise."""
        if not self.continuous_time:
            raise refusal(who, "continuous_time", f"{self.name!r} is given as a discrete-time model")
        self.parameter_free_model_check(who)
        f = self.dynamics_expr
        G = ca.jacobian(f, self.u)
        if ca.depends_on(G, self.u):
            raise refusal(who, "control_affine", f"the dynamics of {self.name!r} are nonlinear in the controls")
        drift = ca.substitute(f, self.u, ca.DM.zeros(self.u.size1()))
        return (
            ca.Function("drift", [self.x], [drift], ["x"], ["f"]),
            ca.Function("G", [self.x], [G], ["x"], ["G"]),
        )

    def controls_in_noise_range(self, who: str, probes: list[np.ndarray]) -> None:
        """Refuse unless ``G(x)`` lies in the range of the diffusion at each of the states ``probes``."""
        _, G = self.control_affine(who)
        nx, nu = self.x.size1(), self.u.size1()
        sigma = np.asarray(self.diffusion, dtype=float)
        proj = sigma @ np.linalg.pinv(sigma) if np.abs(sigma).max(initial=0.0) > 0 else np.zeros((nx, nx))
        for x in probes:
            Gx = np.array(G(x), dtype=float).reshape(nx, nu)
            resid = Gx - proj @ Gx
            scale = max(1.0, float(np.abs(Gx).max(initial=0.0)))
            if np.abs(resid).max(initial=0.0) > 1e-9 * scale:
                why = " (the diffusion is zero)" if not proj.any() else ""
                raise refusal(who, "controls_in_noise_range", f"for {self.name!r} they are not{why}")


def dynamics_part(
    name: str, x: ca.SX, u: ca.SX, p: ca.SX, dynamics: ca.SX, dt: float, diffusion: Any, discretization: str, reset: Any
) -> Dynamics:
    """Check the model keywords of :class:`~ocp_toolbox.model.problem.OCP` and compile them.

    ``dynamics`` is the checked expression; ``diffusion``, ``discretization`` and ``reset`` are as
    the user gave them (see the OCP's parameters).

    Raises
    ------
    ProblemDefinitionError
        On a diffusion of the wrong shape, an unknown discretization, ``"exact"`` on dynamics it
        cannot take, or a reset that is not ``None``, ``(S, s)`` or an SX expression of the states
        and parameters.
    """
    nx = x.size1()
    if diffusion is None:
        diffusion = np.zeros((nx, 1))
    sigma = finite_array(diffusion, "diffusion")
    if sigma.ndim == 1:
        sigma = np.diag(sigma) if sigma.shape[0] == nx else sigma
    if sigma.ndim != 2 or sigma.shape[0] != nx:
        raise ProblemDefinitionError(
            f"diffusion must be an (nx, nw) = ({nx}, nw) matrix or a length-{nx} diagonal; "
            f"got shape {np.shape(diffusion)}."
        )
    sigma.setflags(write=False)
    if discretization not in DISCRETIZATIONS:
        raise ProblemDefinitionError(
            f"unknown discretization {discretization!r}; use one of {', '.join(DISCRETIZATIONS)}."
        )
    continuous = discretization != "discrete"
    step = discrete_step(x, u, p, dynamics, dt, discretization)
    reset_expr = _reset_expression(reset, x, u, p)
    return Dynamics(
        name=name,
        x=x,
        u=u,
        p=p,
        dynamics_expr=dynamics,
        discretization=discretization,
        continuous_time=continuous,
        continuous_dynamics=(
            ca.Function("f", [x, u, p], [dynamics], ["x", "u", "p"], ["xdot"]) if continuous else None
        ),
        step=ca.Function("step", [x, u, p], [step], ["x", "u", "p"], ["x_next"]),
        reset_expr=reset_expr,
        reset=ca.Function("reset", [x, p], [reset_expr], ["x", "p"], ["x_reset"]),
        diffusion=sigma,
    )


def _reset_expression(reset: Any, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
    """The reset map as an SX expression in ``x`` (and ``p``), from any of the forms ``OCP(reset=...)`` takes."""
    nx = x.size1()
    if reset is None:
        return ca.SX(x)
    if isinstance(reset, tuple) and len(reset) == 2:
        S = finite_array(reset[0], "reset matrix S", None)
        s = finite_array(reset[1], "reset offset s", (nx,))
        if S.shape != (nx, nx):
            raise ProblemDefinitionError(f"reset matrix S must be ({nx}, {nx}); got {S.shape}.")
        return ca.mtimes(ca.DM(S), x) + ca.DM(s)
    if isinstance(reset, ca.SX):
        declared = {"states": x, "controls": u, "parameters": p}
        return expression(reset, "reset", (nx, 1), {"states": x, "parameters": p}, declared)
    raise ProblemDefinitionError(
        "reset must be None (identity), a pair (S, s) for x+ = S x + s, or a CasADi SX expression in the "
        "states (and parameters)."
    )
