"""The ProxQP adapter of ``osqp-mpc``: ProxSuite's dense ProxQP with its box-constraint mode."""

from __future__ import annotations

import numpy as np

from ocp_toolbox.contract.status import Status

from .qp_base import QPBackend, QPData, QPResult, polish

__all__ = ["ProxQPBackend"]


class ProxQPBackend(QPBackend):
    """ProxSuite's dense ProxQP with its box-constraint mode.

    Box-only QPs warm start from the last result (two or three iterations in a closed
    loop). With inequality rows, warm starting from a far-away previous result was seen
    to take thousands of iterations (tens of seconds) here, so those start cold; the
    iteration limit is capped at 1000 (200 with rows) and a failure goes to the soft re-solve.
    """

    name = "proxqp"

    def setup(self, data: QPData) -> None:  # noqa: D102
        from proxsuite import proxqp

        P, q, lb, ub, C, l, u = data.P, data.q, data.lb, data.ub, data.C, data.l, data.u
        self._proxqp = proxqp
        # Decisions without a box (the SQP's): the answer is polished on its active rows (see polish), which needs
        # the matrices; only then are they kept.
        self._polishes = bool(self.m) and not (np.isfinite(lb).any() or np.isfinite(ub).any())
        self._keep_matrices(P, C)
        self._qp = proxqp.dense.QP(self.n, 0, self.m, True)
        self._qp.settings.eps_abs = self.eps
        self._qp.settings.eps_rel = 0.0
        self._qp.settings.max_iter = min(self.max_iter, 1000 if not self.m else 200)
        self._qp.settings.verbose = False
        self._qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
        for key, value in self.options.items():
            setattr(self._qp.settings, key, value)
        Cm = C if self.m else None
        self._qp.init(P, q, None, None, Cm, l if self.m else None, u if self.m else None, lb, ub)
        # ProxQP crashes when asked to warm start from a previous result it does not have yet:
        # solve once here, then warm start every later solve from the last result.
        self._qp.solve()
        if not self.m:
            self._qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT

    def _keep_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        if self._polishes:
            self._P, self._C = np.array(P, dtype=float), np.array(C, dtype=float)

    def _update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        self._keep_matrices(P, C)
        if self.m:
            self._qp.update(H=P, C=C)
        else:
            self._qp.update(H=P)

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, guess: np.ndarray | None = None) -> QPResult:
        if self.m:
            self._qp.update(g=q, l=l, u=u)
        else:
            self._qp.update(g=q)
        self._qp.solve()
        info = self._qp.results.info
        out = self._proxqp.QPSolverOutput
        if info.status == out.PROXQP_SOLVED:
            status = Status.SOLVED
        elif info.status == out.PROXQP_PRIMAL_INFEASIBLE or info.status == out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE:
            status = Status.INFEASIBLE
        elif info.status == out.PROXQP_MAX_ITER_REACHED:
            status = Status.ITERATION_LIMIT
        else:
            status = Status.NUMERICAL_ERROR
        if not status.success:
            return QPResult(None, status, int(info.iter), str(info.status))
        z = self._qp.results.x.copy()
        if not (self._polishes or self.returns_duals):
            return QPResult(z, status, int(info.iter), str(info.status))
        duals = self._qp.results.z[: self.m].copy()  # ProxQP's z: C's rows, then the box's
        if self._polishes:
            exact = polish(self._P, q, self._C, l, u, z, duals)
            if exact is not None:
                z, duals = exact
        return QPResult(z, status, int(info.iter), str(info.status), duals if self.returns_duals else None)
