"""QP solver adapters for the condensed MPC by name: one set-up instance per QP structure, vector updates per call.

Every adapter solves the same formulation (:mod:`~solvers.osqp_mpc.qp_base`, which holds the
base class :class:`~solvers.osqp_mpc.qp_base.QPBackend`, the QP's data and the settings)::

    min_z 1/2 z^T P z + q^T z   s.t.  lb <= z <= ub,  l <= C z <= u

Direct adapters (OSQP, DAQP, ProxQP: :data:`DIRECT_BACKENDS`) keep their workspace and warm
start between calls; any other solver name goes through :mod:`qpsolvers`
(:class:`~solvers.osqp_mpc.qp_qpsolvers.QPSolversBackend`), which sets the problem up at every
call (its interface offers nothing else). This module is the registry: it names the adapters,
finds the one a solver name and interface mean, and sets it up (:func:`make_backend`); the base
class, the result and the adapters are importable from here too.
"""

from __future__ import annotations

from .qp_base import QPBackend as QPBackend
from .qp_base import QPData as QPData
from .qp_base import QPResult as QPResult
from .qp_base import QPSettings as QPSettings
from .qp_daqp import DAQPBackend as DAQPBackend
from .qp_osqp import OSQP_DEFAULTS as OSQP_DEFAULTS
from .qp_osqp import OSQPBackend as OSQPBackend
from .qp_proxqp import ProxQPBackend as ProxQPBackend
from .qp_qpsolvers import QPSolversBackend as QPSolversBackend

__all__ = ["backend_class", "make_backend", "DIRECT_BACKENDS", "qp_solver_names", "takes_guess"]

#: The adapters that use their solver's own API, by solver name (``interface="direct"``).
DIRECT_BACKENDS: dict[str, type[QPBackend]] = {
    "osqp": OSQPBackend,
    "daqp": DAQPBackend,
    "proxqp": ProxQPBackend,
}


def qp_solver_names() -> list[str]:
    """QP solver names usable here: the direct adapters and every solver qpsolvers finds installed."""
    try:
        import qpsolvers

        names = set(qpsolvers.available_solvers)
    except ImportError:  # pragma: no cover - qpsolvers is a core dependency
        names = set()
    try:
        import osqp  # noqa: F401

        names.add("osqp")
    except ImportError:  # pragma: no cover
        pass
    return sorted(names)


def takes_guess(solver: str, interface: str) -> bool:
    """Whether the adapter that :func:`make_backend` sets up for ``solver`` uses a primal guess."""
    if interface != "qpsolvers" and solver in DIRECT_BACKENDS:
        return DIRECT_BACKENDS[solver].takes_guess
    return QPSolversBackend.uses_guess(solver)


def backend_class(solver: str, interface: str) -> type[QPBackend]:
    """The adapter class that :func:`make_backend` sets up for ``solver``."""
    if interface != "qpsolvers" and solver in DIRECT_BACKENDS:
        return DIRECT_BACKENDS[solver]
    return QPSolversBackend


def make_backend(solver: str, interface: str, data: QPData, settings: QPSettings) -> QPBackend:
    """Set up the adapter for ``solver`` (``interface`` ``"direct"`` where there is one, else ``"qpsolvers"``).

    Parameters
    ----------
    solver : str
        The QP solver's name (:func:`qp_solver_names`).
    interface : {"direct", "qpsolvers"}
        ``"direct"`` takes the solver's own adapter where :data:`DIRECT_BACKENDS` has one.
    data : QPData
        The QP it is set up with.
    settings : QPSettings
        Tolerance, iteration limit, the solver's own settings and whether
        :meth:`~solvers.osqp_mpc.qp_base.QPBackend.update_matrices` may change any entry.

    Returns
    -------
    QPBackend
    """
    if interface != "qpsolvers" and solver in DIRECT_BACKENDS:
        return DIRECT_BACKENDS[solver](data, settings)
    return QPSolversBackend(solver, data, settings)
