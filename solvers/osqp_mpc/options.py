"""The options of ``osqp-mpc``: :class:`OSQPMPCOptions`, checked against the QP solvers installed here."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ocp_toolbox.contract.options import SolverOptions, doc
from ocp_toolbox.errors import SolverOptionError

from .backends import qp_solver_names

__all__ = ["OSQPMPCOptions", "STAGE_WISE_QP", "resolved_qp_solver"]

#: The ``qp_solver`` name of the stage-wise (multiple-shooting) QP on HPIPM (:mod:`solvers.osqp_mpc.sparse_qp`).
STAGE_WISE_QP = "hpipm"


#: The cold starts of ``initial_guess`` written here; any other string names a backend whose plan starts SQP.
PLAIN_GUESSES = ("terminal", "hold", "rollout")


@dataclass(frozen=True)
class OSQPMPCOptions(SolverOptions):
    """Options of ``osqp-mpc`` (see :class:`CondensedMPC`)."""

    warm_start: bool = doc(
        True,
        "Warm start. The direct adapters (OSQP, DAQP, ProxQP) start from their own last solution of the same "
        "phase offset; qpsolvers backends that take a guess get the previous plan shifted by one step as "
        "initvals. False turns OSQP's warm starting off and passes no guess.",
    )
    solver_options: Mapping[str, Any] | None = doc(
        None,
        "Settings of the QP solver (qp_solver), passed to it as they are (e.g. {'rho': 0.1} for OSQP); with "
        "qp_solver='auto' name the solver too, since the settings of one are not the other's.",
    )
    qp_solver: str = doc(
        "auto",
        "QP solver: 'osqp', 'daqp', 'proxqp' (through their own APIs, set up once per phase offset and warm "
        "started), or any other solver qpsolvers offers here (set up at each call); see qp_solver_names(). "
        "'auto': OSQP on linear-quadratic problems (the condensed OSQP MPC), DAQP on nonlinear ones where it is "
        "installed (each SQP iteration changes the QP's matrices, which DAQP takes in 1.5-2x less time than OSQP "
        "on every nonlinear problem measured, 4 to 39 states; docs/backends/osqp-mpc.rst), else OSQP. 'hpipm': "
        "the stage-wise (multiple-shooting) QP of each linearisation on HPIPM through casadi.conic, no condensing "
        "(SQP and the real-time iteration, linear-quadratic problems included; hard rows only; what HPIPM does not "
        "solve goes to the condensed QP on 'auto''s solver); solver_options are then HPIPM's settings.",
    )
    interface: Literal["direct", "qpsolvers"] = doc(
        "direct", "'qpsolvers' routes even osqp/daqp/proxqp through qpsolvers (same formulation)."
    )
    eps: float = doc(1e-7, "Tolerance of iterative QP solvers (OSQP, ProxQP, PIQP, Clarabel, SCS).")
    max_iter: int = doc(10000, "Iteration limit of the QP solver.")
    soft_penalty: float = doc(
        1e3,
        "Weight of the exact L1 penalty on row violations in the soft re-solve, per unit of h; it must exceed "
        "the largest constraint multiplier for the soft QP to return the hard optimum whenever that exists.",
    )
    soft_quadratic: float = doc(1.0, "Small quadratic weight on the slacks (keeps dense solvers' Hessian definite).")
    soft_qp_solver: str = doc(
        "auto",
        "QP solver of the soft re-solve; 'auto': DAQP when qp_solver is OSQP and DAQP is installed (OSQP's ADMM "
        "often hits its iteration limit on the nearly-LP exact-penalty QP), else qp_solver.",
    )
    box_tolerance: float = doc(
        1e-6, "A QP answer further than this outside the control box is a failed solve; closer ones are clipped."
    )
    row_tolerance: float = doc(
        1e-4, "A hard answer violating a row by more than this is treated as failed (re-solved softly)."
    )
    hessian: Literal["auto", "gauss-newton", "exact"] = doc(
        "auto",
        "Nonlinear problems: the QP's Hessian. 'gauss-newton': 2 J^T J of the costs' residuals (found in their "
        "expressions) plus the Hessian of the rest of the cost, no model curvature; 'exact': the Hessian of the "
        "Lagrangian (costs, dynamics and reset times their costates); both made positive definite block by block. "
        "'auto': gauss-newton when both costs are sums of squares (plus a convex quadratic), else exact.",
    )
    kkt_tol: float = doc(
        1e-6,
        "Nonlinear problems: SQP stops with SOLVED when the KKT residual (stationarity |H d|_inf of the QP step d "
        "in the lifted coordinates, largest defect, largest hard row violation) is below this.",
    )
    sqp_max_iter: int = doc(
        100, "Nonlinear problems: SQP iteration limit of solve() and of a closed loop's first call."
    )
    sqp_iterations_per_call: int = doc(
        1,
        "Nonlinear problems: SQP iterations per controller call after the first; 1 is the real-time iteration "
        "(one QP about the previous plan shifted), more run SQP from there (stopping early at kkt_tol).",
    )
    hessian_floor: float = doc(
        1e-8,
        "Nonlinear problems: smallest eigenvalue of each stage's Hessian block where it is made positive definite.",
    )
    jit: bool = doc(
        False,
        "Nonlinear problems: compile the per-step linearisation, values and Riccati functions to C with gcc "
        "(CasADi's shell JIT; gcc must be on PATH): 2-4x faster preparations, about a second of compilation when "
        "the solver is built (kept on the OCP for later solvers of the same horizon).",
    )
    initial_guess: Literal["terminal", "hold", "rollout"] | str | Callable[..., Any] = doc(
        "terminal",
        "Nonlinear problems: cold-start plan. 'terminal': states interpolated from x0 to the minimiser of the "
        "terminal cost (found by Newton's method from 0; 'hold' where there is none), controls at the safe control, "
        "as ipopt-ms starts; 'hold': x0 at every node; 'rollout': the safe control simulated by the model; the "
        "name of another backend, e.g. 'ipopt-ms': the plan of its solve() of the same problem and horizon (an "
        "interior-point cold start, as acados users do by hand; 'terminal' where it fails); or a callable "
        "f(x0, start_sample) -> (X, U) with X (H, nx) the states x_1..x_H and U (H, nu).",
    )

    restart_from: str | None = doc(
        "ipopt-ms",
        "Nonlinear problems: where SQP from initial_guess has not converged on a cold start within restart_after "
        "iterations (or a QP failed), it starts once more from this backend's plan of the same problem (as "
        "initial_guess=<name>), with what is left of sqp_max_iter; the stats say restarted_from, guess_status, "
        "guess_time, and sqp_iterations counts both runs. None: one run of sqp_max_iter iterations.",
    )
    restart_after: int = doc(
        20,
        "Nonlinear problems: SQP iterations of a cold start before restart_from's plan is tried (a cold start ended "
        "sooner when it is not solved: a QP failure, or the softened subproblems' fixed point). From the default "
        "guess SQP converged within 14 iterations on 6 of the 8 problems of benchmarks/bench_sqp_cold_starts.py, "
        "in 27 on the pendulum swing-up, not in 30 on the cart-pole swing-up; restarted after 20, both take 22.",
    )

    @property
    def stage_wise_qp(self) -> bool:
        """Whether the QPs are posed stage-wise on HPIPM (``qp_solver="hpipm"``) rather than condensed."""
        return self.qp_solver == STAGE_WISE_QP

    def validate(self, who: str) -> None:
        """Solver names installed here; positive finite tolerances and penalties; a positive iteration limit."""
        names = qp_solver_names()
        if self.qp_solver != "auto" and self.qp_solver not in [*names, STAGE_WISE_QP]:
            raise SolverOptionError(
                f"{who}: qp_solver {self.qp_solver!r} is not available here; choose 'auto' or one of "
                f"{', '.join(names)} (install more with pip install 'ocp-toolbox[qp]')."
            )
        if self.soft_qp_solver != "auto" and self.soft_qp_solver not in names:
            raise SolverOptionError(
                f"{who}: soft_qp_solver {self.soft_qp_solver!r} is not available here; choose one of "
                f"{', '.join(names)} or 'auto'."
            )
        for key in ("eps", "soft_penalty", "soft_quadratic", "box_tolerance", "row_tolerance"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise SolverOptionError(f"{who}: {key} must be a positive finite number; got {value!r}.")
        if self.max_iter < 1:
            raise SolverOptionError(f"{who}: max_iter must be a positive integer; got {self.max_iter!r}.")
        for key in ("kkt_tol", "hessian_floor"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise SolverOptionError(f"{who}: {key} must be a positive finite number; got {value!r}.")
        for key in ("sqp_max_iter", "sqp_iterations_per_call", "restart_after"):
            value = getattr(self, key)
            if not (isinstance(value, int) and value >= 1):
                raise SolverOptionError(f"{who}: {key} must be a positive integer; got {value!r} (1 = one QP).")
        if self.hessian not in ("auto", "gauss-newton", "exact"):
            raise SolverOptionError(f"{who}: hessian must be 'auto', 'gauss-newton' or 'exact'; got {self.hessian!r}.")
        if not (callable(self.initial_guess) or isinstance(self.initial_guess, str)):
            raise SolverOptionError(
                f"{who}: initial_guess must be 'terminal', 'hold', 'rollout', the name of another backend (e.g. "
                f"'ipopt-ms') or a callable f(x0, start_sample) -> (X, U); got {self.initial_guess!r}."
            )
        named = {"initial_guess": self.initial_guess if self.initial_guess not in PLAIN_GUESSES else None}
        named["restart_from"] = self.restart_from
        for key, name in named.items():
            if name is not None and not callable(name):
                _check_backend_name(who, key, name)


def _check_backend_name(who: str, key: str, name: Any) -> None:
    """``name`` names another backend installed here (only that one is loaded: cheap where it is)."""
    from ocp_toolbox.contract.registry import solver_class
    from ocp_toolbox.errors import UnknownSolverError

    if not isinstance(name, str) or name == "osqp-mpc":
        raise SolverOptionError(f"{who}: {key} must name another backend, e.g. 'ipopt-ms'; got {name!r}.")
    try:
        solver_class(name)
    except UnknownSolverError as exc:
        raise SolverOptionError(f"{who}: {key} must name another backend, e.g. 'ipopt-ms': {exc}") from exc


def resolved_qp_solver(asked: str, nonlinear: bool) -> str:
    """The condensed QPs' solver that ``qp_solver=asked`` names (``"auto"`` resolved; see :class:`OSQPMPCOptions`).

    With ``"hpipm"`` (the stage-wise QP) the condensed QP still serves what HPIPM cannot (a soft
    re-solve, a linearisation it does not solve): on ``"auto"``'s choice for a nonlinear problem.
    """
    if asked == STAGE_WISE_QP:
        return resolved_qp_solver("auto", True)
    if asked != "auto":
        return asked
    return "daqp" if nonlinear and "daqp" in qp_solver_names() else "osqp"
