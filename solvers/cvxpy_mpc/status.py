"""cvxpy's problem statuses and what they mean to the toolbox."""

from __future__ import annotations

from ocp_toolbox.contract.status import Status

__all__ = ["CVX_STATUS", "cvx_status"]

#: cvxpy's problem status -> the toolbox's. Inaccurate outcomes are unverified answers: never a success
#: (an inaccurate answer is re-solved with ``retry_qp_solver`` instead).
CVX_STATUS: dict[str, Status] = {
    "optimal": Status.SOLVED,
    "optimal_inaccurate": Status.NUMERICAL_ERROR,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "unbounded": Status.NUMERICAL_ERROR,  # the QP is strictly convex in the controls: numerics, not the model
    "unbounded_inaccurate": Status.NUMERICAL_ERROR,
    "user_limit": Status.ITERATION_LIMIT,
    "solver_error": Status.NUMERICAL_ERROR,
}


def cvx_status(status: str) -> Status:
    """The toolbox status of a cvxpy problem status (an unknown one, or a solver error, is ``NUMERICAL_ERROR``)."""
    return CVX_STATUS.get(status, Status.NUMERICAL_ERROR)
