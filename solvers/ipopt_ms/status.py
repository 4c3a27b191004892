"""IPOPT's return statuses and what they mean to the toolbox."""

from __future__ import annotations

from ocp_toolbox.contract.status import Status

__all__ = ["IPOPT_STATUS", "ipopt_status", "NO_SOFTEN"]

#: IPOPT's return status (as CasADi reports it) -> the toolbox's status.
IPOPT_STATUS: dict[str, Status] = {
    "Solve_Succeeded": Status.SOLVED,
    "Solved_To_Acceptable_Level": Status.SOLVED_INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Search_Direction_Becomes_Too_Small": Status.NUMERICAL_ERROR,
    "Diverging_Iterates": Status.NUMERICAL_ERROR,
    "User_Requested_Stop": Status.NOT_SOLVED,
    "Feasible_Point_Found": Status.NOT_SOLVED,
    "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
    "Restoration_Failed": Status.NUMERICAL_ERROR,
    "Error_In_Step_Computation": Status.NUMERICAL_ERROR,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
    "Not_Enough_Degrees_Of_Freedom": Status.NUMERICAL_ERROR,
    "Invalid_Problem_Definition": Status.NUMERICAL_ERROR,
    "Invalid_Option": Status.NOT_SOLVED,
    "Invalid_Number_Detected": Status.NUMERICAL_ERROR,
    "Unrecoverable_Exception": Status.NUMERICAL_ERROR,
    "NonIpopt_Exception_Thrown": Status.NUMERICAL_ERROR,
    "Insufficient_Memory": Status.NUMERICAL_ERROR,
    "Internal_Error": Status.NUMERICAL_ERROR,
}

#: The one IPOPT outcome without a usable answer after which the soft problem is *not* tried: the user
#: stopped the solve. Every other failure (infeasibility, iteration or time limits, a failed restoration,
#: numerical trouble) leaves the closed loop without a plan, which the soft problem may still give.
NO_SOFTEN = frozenset({"User_Requested_Stop"})


def ipopt_status(return_status: str) -> Status:
    """The toolbox status of an IPOPT return status (unknown strings map to ``NOT_SOLVED``)."""
    return IPOPT_STATUS.get(str(return_status), Status.NOT_SOLVED)
