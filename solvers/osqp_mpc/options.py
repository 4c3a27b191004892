"""The options of ``osqp-mpc``: :class:`OSQPMPCOptions`, checked against the QP solvers installed here."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ocp_toolbox.contract.options import SolverOptions, doc
from ocp_toolbox.errors import SolverOptionError

from .backends import qp_solver_names

__all__ = ["OSQPMPCOptions"]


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
        None, "Settings of the QP solver (qp_solver), passed to it as they are (e.g. {'rho': 0.1} for OSQP)."
    )
    qp_solver: str = doc(
        "osqp",
        "QP solver: 'osqp', 'daqp', 'proxqp' (through their own APIs, set up once per phase offset and warm "
        "started), or any other solver qpsolvers offers here (set up at each call); see qp_solver_names().",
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

    def validate(self, who: str) -> None:
        """Solver names installed here; positive finite tolerances and penalties; a positive iteration limit."""
        names = qp_solver_names()
        if self.qp_solver not in names:
            raise SolverOptionError(
                f"{who}: qp_solver {self.qp_solver!r} is not available here; choose one of {', '.join(names)} "
                "(install more with pip install 'ocp-toolbox[qp]')."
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
