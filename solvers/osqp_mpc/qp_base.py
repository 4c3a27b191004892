"""What every QP adapter of ``osqp-mpc`` takes and gives: the QP's data, the settings, the result, the base class.

Every adapter solves the same formulation::

    min_z 1/2 z^T P z + q^T z   s.t.  lb <= z <= ub,  l <= C z <= u

``setup`` takes the matrices once (factorizations, workspaces); ``solve`` takes the vectors that
change between calls (``q``, ``l``, ``u``) and an optional primal guess, and returns a
:class:`QPResult`. The adapters of each solver family live in their own modules
(:mod:`~solvers.osqp_mpc.qp_osqp`, :mod:`~solvers.osqp_mpc.qp_daqp`,
:mod:`~solvers.osqp_mpc.qp_proxqp`, :mod:`~solvers.osqp_mpc.qp_qpsolvers`);
:mod:`~solvers.osqp_mpc.backends` finds them by name.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

__all__ = ["QPData", "QPSettings", "QPResult", "QPBackend"]


@dataclass(frozen=True)
class QPData:
    """The QP an adapter is set up with: ``min 1/2 z^T P z + q^T z`` s.t. ``lb <= z <= ub``, ``l <= C z <= u``.

    Attributes
    ----------
    P : ndarray, shape (n, n)
        Positive-definite Hessian.
    q : ndarray, shape (n,), or None
        Initial linear term; ``None`` (adapters with :attr:`QPBackend.bounds_form` only) for a QP
        without one, posed about its unconstrained minimiser: only :meth:`QPBackend.solve_bounds`
        may be called then.
    lb, ub : ndarray, shape (n,)
        Variable bounds (``-inf``/``inf`` for none).
    C : ndarray, shape (m, n)
        Constraint rows.
    l, u : ndarray, shape (m,)
        Initial row bounds.
    """

    P: np.ndarray
    q: np.ndarray | None
    lb: np.ndarray
    ub: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray


@dataclass(frozen=True)
class QPSettings:
    """How an adapter solves: the tolerance, the iteration limit and the QP solver's own settings.

    Attributes
    ----------
    eps : float
        Tolerance of iterative solvers.
    max_iter : int
        Iteration limit.
    options : dict
        Extra solver settings, passed through.
    dense_pattern : bool
        Set up so that :meth:`QPBackend.update_matrices` may change any entry (see
        :attr:`QPBackend.dense_pattern`).
    duals : bool
        Return the rows' multipliers (:attr:`QPResult.duals`; the SQP's costates read them). Off,
        the controller's path does not pay for them.
    """

    eps: float
    max_iter: int
    options: dict[str, Any]
    dense_pattern: bool = False
    duals: bool = False


@dataclass
class QPResult:
    """What a QP solve returned: primal solution (``None`` if there is none), status, iterations.

    ``duals`` are the multipliers of the rows of ``C`` (``P z + q + C^T y + (box terms) = 0``: ``y > 0``
    where a row is at its upper bound, ``< 0`` at its lower one), or ``None`` where the adapter
    does not return them (or was not asked to, :attr:`QPSettings.duals`).
    """

    z: np.ndarray | None
    status: Status
    iterations: int
    raw_status: str
    duals: np.ndarray | None = None


def polish(
    P: np.ndarray, q: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray, z: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """An iterative solver's answer of ``min 1/2 z'Pz + q'z, l <= Cz <= u`` made exact on its active set.

    The rows it holds at a bound (as OSQP's polish guesses them: within the multiplier's size of the
    bound) are solved as equalities with the stationarity condition, one dense KKT system. Returns
    ``(z, y)``, or ``None`` where the guess is not confirmed (a row violated, a multiplier of the
    wrong sign, a singular system): the caller keeps the solver's answer. Why: a tolerance on the
    KKT residual leaves an error of that over the smallest curvature, which on the near-singular
    QPs of an exact-Hessian SQP is far above the SQP's own tolerance.
    """
    n = P.shape[0]
    Cz = C @ z
    lower = (Cz - l) < -y
    upper = (u - Cz) < y
    active = lower | upper
    A = C[active]
    b = np.where(upper[active], u[active], l[active])
    k = A.shape[0]
    K = np.zeros((n + k, n + k))
    K[:n, :n], K[:n, n:], K[n:, :n] = P, A.T, A
    try:
        sol = np.linalg.solve(K, np.concatenate([-q, b]))
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(sol).all():
        return None
    z_new, y_active = sol[:n], sol[n:]
    y_new = np.zeros_like(y)
    y_new[active] = y_active
    scale = 1.0 + np.abs(Cz)
    tol = 1e-9 * scale
    Cz_new = C @ z_new
    feasible = bool(np.all(Cz_new >= l - tol) and np.all(Cz_new <= u + tol))
    signs = bool(np.all(y_new[upper] >= -1e-12) and np.all(y_new[lower] <= 1e-12))
    return (z_new, y_new) if feasible and signs else None


class QPBackend(abc.ABC):
    """A set-up QP of fixed matrices; per call only ``q``, ``l``, ``u`` and a warm start change.

    Parameters
    ----------
    data : QPData
        The QP it is set up with.
    settings : QPSettings
        Tolerance, iteration limit, the solver's own settings, whether the pattern is dense.
    """

    name: str = ""
    takes_guess: bool = False
    """Whether :meth:`solve` uses a primal guess (others warm start from their own last solve)."""
    bounds_form: bool = False
    """Whether :meth:`solve_bounds` (new bounds only, the linear term left at its set-up value) is cheaper
    than :meth:`solve`; the condensed MPC then poses its QPs about the unconstrained minimiser."""

    def __init__(self, data: QPData, settings: QPSettings) -> None:
        if data.q is None and not self.bounds_form:
            raise SolverOptionError(f"{self.name}: a QP without a linear term needs an adapter with bounds_form.")
        self.dense_pattern = bool(settings.dense_pattern)
        self.returns_duals = bool(settings.duals)
        self.n, self.m = data.P.shape[0], data.C.shape[0]
        self.eps, self.max_iter, self.options = float(settings.eps), int(settings.max_iter), dict(settings.options)
        self.setup(data)

    @abc.abstractmethod
    def setup(self, data: QPData) -> None:
        """Build the solver's workspace (called once)."""

    @abc.abstractmethod
    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, guess: np.ndarray | None = None) -> QPResult:
        """Solve with new vectors; ``guess`` is a primal warm start (adapters may ignore it)."""

    def solve_bounds(self, lower: np.ndarray, upper: np.ndarray) -> QPResult:
        """Solve with new bounds ``[lb; l]`` and ``[ub; u]`` (variables, then rows), the rest as set up."""
        raise NotImplementedError(f"{self.name}: no bounds-only solve; use solve().")

    #: Set up with every entry of ``P``'s upper triangle and of ``C`` structural, so that
    #: :meth:`update_matrices` can change any of them (the SQP's QPs change from one iteration to the next).
    dense_pattern: bool = False

    def update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        """Replace ``P`` and ``C`` (same shapes; the next :meth:`solve` passes the vectors).

        The direct adapters update their workspace in place (OSQP refactorizes, DAQP refreshes its
        LDP form); the qpsolvers adapter sets the problem up at every solve anyway.
        """
        self._update_matrices(np.ascontiguousarray(P), np.ascontiguousarray(C))

    @abc.abstractmethod
    def _update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        """Adapter-specific part of :meth:`update_matrices`."""

    def _keep_stacked_bounds(self, data: QPData) -> None:
        """Keep the bounds of the rows ``[I; C]`` (the variables' box, then ``C``'s) for :meth:`_stacked_bounds`."""
        self._lower = np.concatenate([data.lb, data.l])
        self._upper = np.concatenate([data.ub, data.u])

    def _stacked_bounds(self, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The kept bounds of ``[I; C]`` with ``C``'s part set to ``l`` and ``u`` (in place), the box as set up.

        Parameters
        ----------
        l, u : ndarray, shape (m,)
            New bounds of ``C``'s rows.

        Returns
        -------
        lower, upper : ndarray, shape (n + m,)
            The kept arrays themselves (the adapter's solver may hold them).
        """
        self._lower[self.n :] = l
        self._upper[self.n :] = u
        return self._lower, self._upper
