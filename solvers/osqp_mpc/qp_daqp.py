"""The DAQP adapter of ``osqp-mpc``: DAQP's reusable ``Model``, hot started from its last working set."""

from __future__ import annotations

import numpy as np

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

from .qp_base import QPBackend, QPData, QPResult

__all__ = ["DAQPBackend"]

#: DAQP's exit flags (``daqp/csrc/include/constants.h``); any other is a numerical error.
_DAQP_STATUS = {1: Status.SOLVED, 2: Status.SOLVED, -1: Status.INFEASIBLE, -4: Status.ITERATION_LIMIT}


class DAQPBackend(QPBackend):
    """DAQP's reusable ``Model``: dual active set, hot started from the working set of its last solve.

    A new linear term costs DAQP two triangular products (its least-distance form), new bounds
    one: :meth:`solve_bounds` serves QPs posed with a constant linear term. Set up without a linear
    term (``q=None``), DAQP keeps none, and new bounds are a copy (no product at all).
    """

    name = "daqp"
    bounds_form = True

    def setup(self, data: QPData) -> None:  # noqa: D102
        import daqp

        P, C = data.P, data.C
        self._model = daqp.Model()
        self._keep_stacked_bounds(data)
        # No linear term (f = NULL in DAQP): DAQP then skips the product R^-T f in every bounds update.
        self._linear = data.q is not None
        q = np.ascontiguousarray(data.q) if self._linear else None
        flag, _ = self._model.setup(np.ascontiguousarray(P), q, np.ascontiguousarray(C), self._upper, self._lower)
        if flag == -1 and self.m:
            # Infeasible at the set-up vectors (DAQP's presolve checks a row that no decision moves, e.g. a
            # terminal row on a state the controls do not reach yet): set up with the rows free instead; every
            # solve passes its own bounds, and a solve that misses a row is caught by the caller's row check.
            free_u, free_l = self._upper.copy(), self._lower.copy()
            free_u[self.n :], free_l[self.n :] = np.inf, -np.inf
            self._model = daqp.Model()
            flag, _ = self._model.setup(np.ascontiguousarray(P), q, np.ascontiguousarray(C), free_u, free_l)
        if flag < 0:
            raise SolverOptionError(
                f"daqp could not set up the QP (exit flag {flag}); its Hessian must be positive definite."
            )
        settings = {"iter_limit": self.max_iter}
        settings.update(self.options)
        self._model.settings = settings

    def _update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        flag = self._model.update(H=P, A=C) if self.m else self._model.update(H=P)
        if flag == -1 and self.m:
            # Infeasible at the bounds it holds (the check of setup above, now against the last solve's bounds
            # with the new matrices): free the rows and take the matrices again; every solve passes its bounds.
            free_u, free_l = self._upper.copy(), self._lower.copy()
            free_u[self.n :], free_l[self.n :] = np.inf, -np.inf
            self._model.update(bupper=free_u, blower=free_l)
            flag = self._model.update(H=P, A=C)
        if flag is not None and flag < 0:
            raise SolverOptionError(f"daqp could not take the new QP matrices (exit flag {flag}).")

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, guess: np.ndarray | None = None) -> QPResult:
        if not self._linear:
            # DAQP would ignore the new linear term (it keeps none), so this would answer the wrong QP.
            raise SolverOptionError("daqp: this QP was set up without a linear term; use solve_bounds().")
        if self.m:
            lower, upper = self._stacked_bounds(l, u)
            self._model.update(f=q, bupper=upper, blower=lower)
        else:
            self._model.update(f=q)
        return self._solve()

    def solve_bounds(self, lower: np.ndarray, upper: np.ndarray) -> QPResult:  # noqa: D102
        self._model.update(bupper=upper, blower=lower)
        return self._solve()

    def _solve(self) -> QPResult:
        z, _, flag, info = self._model.solve()
        status = _DAQP_STATUS.get(flag, Status.NUMERICAL_ERROR)
        if not status.success:
            return QPResult(None, status, int(info["iterations"]), f"exitflag {flag}")
        lam = info.get("lam") if self.returns_duals else None  # the multipliers of [I; C]: the box's, the rows'
        duals = np.asarray(lam[self.n :], dtype=float) if lam is not None and len(lam) == self.n + self.m else None
        return QPResult(z, status, int(info["iterations"]), f"exitflag {flag}", duals)
