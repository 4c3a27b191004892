"""The receding-horizon controller of ``ipopt-ms``."""

from __future__ import annotations

import logging

from ocp_toolbox.contract.solver import RecedingHorizonController

__all__ = ["IpoptController"]


class IpoptController(RecedingHorizonController):
    """Receding-horizon controller of :class:`~solvers.ipopt_ms.IpoptMultipleShooting`.

    At global sample ``k`` it plans from phase sample ``k % N`` (so it knows where each
    phase ends inside the horizon) through the solver's public :meth:`~ocp_toolbox.Solver.plan`,
    applies the first control and keeps the plan, shifted by one sample with its multipliers,
    as the next call's warm start (unless the solver's option ``warm_start`` is off). A failed
    solve falls back as :class:`ocp_toolbox.RecedingHorizonController` does (the last good
    plan's next control, else the safe control) and reports ``Status.SAFE_FALLBACK``; a
    softened solve is applied and reported as ``Status.SOFT_FALLBACK``. Both are logged on
    the ``ocp_toolbox.solvers.ipopt_ms`` logger (see :meth:`~ocp_toolbox.Controller.log_fallback`).
    """

    logger = logging.getLogger("ocp_toolbox.solvers.ipopt_ms")
