"""The qpsolvers adapter of ``osqp-mpc``: any solver of :mod:`qpsolvers` by name, set up again at every call.

qpsolvers' interface offers no reusable workspace, so this adapter exists for breadth (every QP
solver on the machine, one formulation), not for speed; the direct adapters
(:mod:`~solvers.osqp_mpc.qp_osqp`, :mod:`~solvers.osqp_mpc.qp_daqp`,
:mod:`~solvers.osqp_mpc.qp_proxqp`) keep theirs.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from typing import Any

import numpy as np

from ocp_toolbox.contract.status import Status

from .qp_base import QPBackend, QPData, QPResult, QPSettings

__all__ = ["QPSolversBackend"]

# Settings per qpsolvers backend that the toolbox fixes (the caller's solver_options still win).
# OSQP >= 1.0 warns (PendingDeprecationWarning) when solve() is called without raise_error; False keeps
# failures a status, as the direct adapter does, and qpsolvers passes it on to solve().
_DEFAULTS: dict[str, dict[str, Any]] = {"osqp": {"raise_error": False}}

# qpsolvers backends that use initvals (as of qpsolvers 4.13; the others ignore it, some with a warning).
_WARM_START = frozenset({"osqp", "proxqp", "scs", "qpalm", "cvxopt", "kvxopt"})

# Start of qpsolvers' warnings on a solve that found no solution (solution.found is False), per solver.
_OUTCOME_WARNINGS = (
    r"(OSQP exited|Clarabel\.rs terminated|SCS returned|ECOS returned|HPIPM exited|NPPro exited|qpOASES reached"
    r"|quadprog raised) "
)

# Tolerance keyword per qpsolvers backend (so ``eps`` means the same thing everywhere).
_TOLERANCE = {
    "osqp": ("eps_abs", "eps_rel"),
    "proxqp": ("eps_abs",),
    "piqp": ("eps_abs", "eps_rel"),
    "clarabel": ("tol_gap_abs", "tol_gap_rel", "tol_feas"),
    "scs": ("eps_abs", "eps_rel"),
}


class QPSolversBackend(QPBackend):
    """Any solver of :mod:`qpsolvers` by name; rows with a finite side become ``G z <= h``.

    qpsolvers sets the problem up at each call, so this adapter refactorizes every time;
    it exists for breadth (every solver on the machine, one formulation), not for speed.

    Parameters
    ----------
    solver : str
        The qpsolvers name of the solver.
    data : QPData
    settings : QPSettings
        ``eps`` goes to the solver's own tolerance keywords; its ``options`` win over those and
        over the settings fixed here per solver.
    """

    def __init__(self, solver: str, data: QPData, settings: QPSettings) -> None:
        self.name = solver
        # A guess only goes to solvers that use qpsolvers' initvals; the others drop it (HiGHS with a warning).
        self.takes_guess = self.uses_guess(solver)
        options = {key: settings.eps for key in _TOLERANCE.get(solver, ())}
        options.update(_DEFAULTS.get(solver, {}))
        options.update(settings.options)
        super().__init__(data, replace(settings, options=options))

    @staticmethod
    def uses_guess(solver: str) -> bool:
        """Whether qpsolvers passes a primal guess (``initvals``) on to ``solver``."""
        return solver in _WARM_START

    def setup(self, data: QPData) -> None:  # noqa: D102
        import qpsolvers

        C, lb, ub = data.C, data.lb, data.ub
        self._P = np.ascontiguousarray(data.P)
        self._lo = np.isfinite(data.l)
        self._hi = np.isfinite(data.u)
        self._G = np.vstack([C[self._hi], -C[self._lo]]) if self.m else None
        if self._G is not None and self._G.shape[0] == 0:
            self._G = None
        if self.name in qpsolvers.sparse_solvers and self.name not in qpsolvers.dense_solvers:
            # Sparse-only solvers (OSQP, SCS, HiGHS, Clarabel) take CSC matrices; handing them ndarrays makes
            # qpsolvers convert at every call and warn (SparseConversionWarning). Convert once here instead.
            import scipy.sparse as sp

            self._P = sp.csc_matrix(self._P)
            if self._G is not None:
                self._G = sp.csc_matrix(self._G)
        box = np.isfinite(lb).any() or np.isfinite(ub).any()
        self._lb = lb.copy() if box else None
        self._ub = ub.copy() if box else None
        self._kwargs = dict(self.options)
        self._bounds = (lb, ub)

    def _row_duals(self, z: np.ndarray | None) -> np.ndarray | None:
        """The rows' multipliers from qpsolvers' ``z`` of ``G = [C[hi]; -C[lo]]`` (``None`` where it gives none)."""
        if self._G is None:
            return np.zeros(self.m)
        if z is None or len(z) != self._G.shape[0]:
            return None
        y = np.zeros(self.m)
        n_hi = int(np.count_nonzero(self._hi))
        y[self._hi] += z[:n_hi]
        y[self._lo] -= z[n_hi:]
        return y

    def _update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        lb, ub = self._bounds
        l, u = np.where(self._lo, 0.0, -np.inf), np.where(self._hi, 0.0, np.inf)
        self.setup(QPData(P, np.zeros(self.n), lb, ub, C, l, u))

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, guess: np.ndarray | None = None) -> QPResult:
        import qpsolvers

        h = np.concatenate([u[self._hi], -l[self._lo]]) if self._G is not None else None
        problem = qpsolvers.Problem(self._P, q, self._G, h, lb=self._lb, ub=self._ub)
        with warnings.catch_warnings():
            # qpsolvers also reports a solve that found no solution as a UserWarning; here that outcome is the
            # returned status, so only those messages are dropped (every other warning passes through).
            warnings.filterwarnings("ignore", _OUTCOME_WARNINGS, UserWarning, r"qpsolvers\.")
            try:
                sol = qpsolvers.solve_problem(
                    problem, solver=self.name, initvals=guess if self.takes_guess else None, **self._kwargs
                )
            except Exception as exc:  # solver-specific failures are reported as a status, never raised mid-loop
                return QPResult(None, Status.NUMERICAL_ERROR, 0, f"{type(exc).__name__}: {exc}")
        if sol.found and sol.x is not None and np.isfinite(sol.x).all():
            duals = self._row_duals(sol.z) if self.returns_duals else None
            return QPResult(np.asarray(sol.x, dtype=float), Status.SOLVED, 0, "found", duals)
        return QPResult(None, Status.INFEASIBLE, 0, "not found")
