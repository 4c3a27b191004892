"""fatrop's return statuses and what they mean to the toolbox.

CasADi's fatrop interface reports ``return_status`` 0 for a converged solve and 1 for every
other outcome (the iteration limit, a failed restoration, a NaN in a user function), so the
iteration count tells the iteration limit from the rest.
"""

from __future__ import annotations

from ocp_toolbox.contract.status import Status

__all__ = ["EXCEPTION", "FATROP_STATUS", "fatrop_status"]

#: The raw status recorded where the ``nlpsol`` call raised (an evaluation error inside fatrop).
EXCEPTION = "exception"

#: fatrop's return status (as CasADi reports it) -> the toolbox's status; ``"1"`` after ``max_iter``
#: iterations is ``ITERATION_LIMIT`` (:func:`fatrop_status`).
FATROP_STATUS: dict[str, Status] = {
    "0": Status.SOLVED,
    "1": Status.NUMERICAL_ERROR,
    EXCEPTION: Status.NUMERICAL_ERROR,
}


def fatrop_status(return_status: str, iterations: int, max_iter: int) -> Status:
    """The toolbox status of fatrop's return status after ``iterations`` of at most ``max_iter`` iterations.

    Unknown strings map to ``NOT_SOLVED``.
    """
    status = FATROP_STATUS.get(str(return_status), Status.NOT_SOLVED)
    if status is Status.NUMERICAL_ERROR and str(return_status) != EXCEPTION and iterations >= max_iter:
        return Status.ITERATION_LIMIT
    return status
