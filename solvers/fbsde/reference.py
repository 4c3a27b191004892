"""The FBSDE learner's reference solver: a registered backend's open-loop plans over one phase.

``reference_solver`` (an option, ``ipopt-ms`` by default: it takes any problem, the box and
the path constraints included) is asked for by name through the registry. Its plan from the
nominal start is what the ``"tvlqr"`` start linearises about (:func:`nominal_plan`,
:mod:`solvers.fbsde.training`); its plans from held-out starts are the training report's
reference cost (:mod:`solvers.fbsde.report`). One training builds it once and uses it for both.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ocp_toolbox.contract.registry import make_solver
from ocp_toolbox.errors import OCPToolboxError, UnsupportedProblemError
from ocp_toolbox.model.problem import OCP

from .options import FBSDEOptions

__all__ = ["reference_solver", "nominal_plan"]


def reference_solver(ocp: OCP, opts: FBSDEOptions) -> Any:
    """``reference_solver`` built over one phase: the planner of the ``"tvlqr"`` start and of the report.

    Raises
    ------
    UnsupportedProblemError
        If no reference solver is set, or it is not installed or refuses the problem.
    """
    name = opts.report.reference_solver
    if not name:
        raise UnsupportedProblemError("no reference_solver is set")
    try:
        return make_solver(name, ocp, horizon=ocp.N)
    except OCPToolboxError as exc:
        raise UnsupportedProblemError(f"the reference solver {name!r} cannot be used ({exc})") from exc


def nominal_plan(ocp: OCP, opts: FBSDEOptions, solver: Any = None) -> Any:
    """The open-loop plan of ``reference_solver`` (or of ``solver``, already built) from the nominal start.

    Raises
    ------
    UnsupportedProblemError
        If no reference solver can be used (see :func:`reference_solver`), or its plan is not usable.
    """
    name = opts.report.reference_solver
    solver = solver if solver is not None else reference_solver(ocp, opts)
    sol = solver.solve(ocp.initial_state)
    if not sol.status.success or not np.isfinite(sol.x).all():
        raise UnsupportedProblemError(
            f"the reference solver {name!r} found no plan from the nominal start ({sol.status})"
        )
    return sol
