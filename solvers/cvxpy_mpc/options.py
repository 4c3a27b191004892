"""Options of ``cvxpy-mpc``, and how ``eps`` and ``max_iter`` read in each cvxpy solver's own keywords."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ocp_toolbox.contract.options import SolverOptions, doc
from ocp_toolbox.errors import SolverOptionError

__all__ = ["CvxpyMPCOptions", "solve_keywords"]


@dataclass(frozen=True)
class CvxpyMPCOptions(SolverOptions):
    """Options of ``cvxpy-mpc`` (see :class:`~solvers.cvxpy_mpc.solver.CvxpyMPC`)."""

    warm_start: bool = doc(True, "cvxpy's warm_start: re-use the solver's set-up and its last solution.")
    direct_resolve: bool = doc(
        True,
        "With CLARABEL and warm_start: re-solve a compiled problem by updating only the rows of Clarabel's data "
        "that the measured state enters, and read the controls from its solution, instead of cvxpy's "
        "Problem.solve (which recomputes all the problem data from the parameters and maps the whole solution "
        "back at every call). The same answers bit for bit: checked on each problem at its first solve, which "
        "keeps Problem.solve where they are not; False: Problem.solve at every call.",
    )
    solver_options: Mapping[str, Any] | None = doc(
        None, "Extra keywords of cvxpy's Problem.solve with qp_solver (not passed to retry_qp_solver)."
    )
    qp_solver: str = doc(
        "CLARABEL",
        "cvxpy solver name: 'CLARABEL' (interior point, ships with cvxpy), 'OSQP', 'PIQP', 'PROXQP', ... where "
        "installed (any case).",
    )
    retry_qp_solver: str | None = doc(
        "CLARABEL",
        "Solver that re-solves a problem qp_solver did not solve to 'optimal' (inaccurate, iteration limit, "
        "solver error; not a certified infeasibility) before the answer is given up or the soft problem is "
        "tried; None, or the same name as qp_solver, means no retry.",
    )
    eps: float = doc(
        1e-9,
        "Solver tolerance, mapped onto each solver's own keywords (1e-7 leaves up to 1e-3 of acceleration in a "
        "nearly active position constraint of the point mass; the soft problem's relative gap is "
        "eps / soft_penalty for CLARABEL).",
    )
    max_iter: int = doc(10000, "Iteration limit of each solver.")
    soft_penalty: float = doc(1e3, "Exact L1 penalty on the slacks of the soft re-solve, per unit of h.")
    soft_quadratic: float = doc(1.0, "Small quadratic weight on the slacks of the soft re-solve.")
    box_tolerance: float = doc(
        1e-6, "Answers further outside the control box than this are refused; closer ones are clipped into it."
    )

    def validate(self, who: str) -> None:
        """Solvers installed for cvxpy; positive finite tolerances and penalties; a positive iteration limit."""
        import cvxpy as cp

        installed = cp.installed_solvers()
        for key in ("qp_solver", "retry_qp_solver"):
            value = getattr(self, key)
            if value is None and key == "retry_qp_solver":
                continue
            if value is None or value.upper() not in installed:
                none = " (or None for no retry)" if key == "retry_qp_solver" else ""
                raise SolverOptionError(
                    f"{who}: {key} {value!r} is not installed for cvxpy; choose one of {', '.join(installed)}{none}."
                )
        for key in ("eps", "soft_penalty", "soft_quadratic", "box_tolerance"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise SolverOptionError(f"{who}: {key} must be a positive finite number; got {value!r}.")
        if self.max_iter < 1:
            raise SolverOptionError(f"{who}: max_iter must be a positive integer; got {self.max_iter!r}.")


# Tolerance keywords of cvxpy's solver interfaces, so that ``eps`` means the same for each.
_TOLERANCES = {
    "OSQP": ("eps_abs", "eps_rel"),  # cvxpy turns polishing on itself
    "PROXQP": ("eps_abs",),
    "PIQP": ("eps_abs", "eps_rel"),
    "CLARABEL": ("tol_gap_abs", "tol_gap_rel", "tol_feas"),
    "SCS": ("eps_abs", "eps_rel"),
}
_ITERATIONS = {"OSQP": "max_iter", "PROXQP": "max_iter", "PIQP": "max_iter", "CLARABEL": "max_iter", "SCS": "max_iters"}

# Relative duality-gap keyword, tightened for the soft problem (see solve_keywords).
_GAP_RELATIVE = {"CLARABEL": "tol_gap_rel"}


def solve_keywords(options: CvxpyMPCOptions, solver: str, soft: bool) -> dict[str, Any]:
    """``Problem.solve`` keywords of ``solver`` (upper case): ``eps`` and ``max_iter`` under the solver's own names.

    Parameters
    ----------
    options : CvxpyMPCOptions
    solver : str
        A cvxpy solver name, upper case.
    soft : bool
        Whether the keywords are the soft problem's (a tighter relative gap, where the solver has one).

    Returns
    -------
    dict
        Keywords of ``Problem.solve`` (without ``solver_options``).
    """
    eps = float(options.eps)
    kwargs: dict[str, Any] = {key: eps for key in _TOLERANCES.get(solver, ())}
    if soft and solver in _GAP_RELATIVE:
        # The penalty dominates the soft objective (1e3 x violation against a cost of ~1 on the LIPM), so a
        # relative gap of eps would be eps * soft_penalty in the cost's units; eps / soft_penalty keeps it ~eps.
        kwargs[_GAP_RELATIVE[solver]] = eps / float(options.soft_penalty)
    if solver in _ITERATIONS:
        kwargs[_ITERATIONS[solver]] = int(options.max_iter)
    return kwargs
