"""The OSQP adapter of ``osqp-mpc``: OSQP through its own API, its workspace kept and warm started.

OSQP solves the QP of :mod:`~solvers.osqp_mpc.qp_base` with the box rows ``I`` stacked on ``C``;
a call updates the vectors only (no refactorization), or, set up with a dense pattern, the
matrices' values in place (the SQP's QPs).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

from .qp_base import QPBackend, QPData, QPResult

__all__ = ["OSQP_DEFAULTS", "OSQPBackend"]


class _Discard:
    """A ``sys.stdout`` that drops what it is given."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_DISCARD = _Discard()


def _quietly(solve: Any) -> Any:
    """``solve(raise_error=False)`` with ``sys.stdout`` dropped: OSQP prints a polishing note even when not verbose.

    OSQP's Python builds (>= 1.0) print through ``PySys_WriteStdout``, that is through
    ``sys.stdout``, so swapping the object silences them; redirecting file descriptor 1, as
    this did before, cost about 12 us of system calls per solve.
    """
    saved = sys.stdout
    sys.stdout = _DISCARD
    try:
        return solve(raise_error=False)
    finally:
        sys.stdout = saved


#: OSQP's settings here unless ``solver_options`` say otherwise: OSQP's own defaults (``rho`` 0.1, termination
#: checked every 25 iterations), polishing on. ``benchmarks/bench_osqp_settings.py`` sweeps rho,
#: check_termination and eps on the LIPM's condensed QP at H = 60: rho 1e-3 with a check every 5 iterations
#: is 10-20 % faster from the nominal start and closer to DAQP's optimum per call there, but over the bench's
#: spread starts its closed-loop costs moved further from DAQP's (noise 0.2: 3.7e-5 relative against 2.0e-5),
#: and without polishing further still (7.1e-5); so these stay as they were.
OSQP_DEFAULTS: dict[str, Any] = {
    "polishing": True,
    "verbose": False,
    "warm_starting": True,
}


class OSQPBackend(QPBackend):
    """OSQP through its own API: box rows ``I`` stacked on ``C``; ``update(q, l, u)``, warm start, no refactorization.

    Each offset's instance warm starts from its own last solution (the same phase offset a
    phase earlier), which on a periodic gait is closer than the shifted previous plan.
    """

    name = "osqp"

    def setup(self, data: QPData) -> None:  # noqa: D102 - documented in the base class
        import osqp
        import scipy.sparse as sp

        P, C = data.P, data.C
        self._osqp = osqp
        if self.dense_pattern:
            P, A = self._dense_csc(P, C)
        else:
            P = sp.triu(sp.csc_matrix(P), format="csc")
            A = sp.vstack([sp.eye(self.n, format="csc"), sp.csc_matrix(C)], format="csc")
        settings = dict(OSQP_DEFAULTS, eps_abs=self.eps, eps_rel=self.eps, max_iter=self.max_iter)
        settings.update(self.options)
        self._prob = osqp.OSQP()
        self._keep_stacked_bounds(data)
        self._prob.setup(P, data.q, A, self._lower, self._upper, **settings)
        self._ok = {osqp.SolverStatus.OSQP_SOLVED: Status.SOLVED}
        self._inaccurate = {osqp.SolverStatus.OSQP_SOLVED_INACCURATE}
        self._infeasible = {
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
        }
        self._iter_limit = {osqp.SolverStatus.OSQP_MAX_ITER_REACHED}
        self._polish = bool(settings.get("polishing", settings.get("polish", False)))

    def _dense_csc(self, P: np.ndarray, C: np.ndarray) -> tuple[Any, Any]:
        """``triu(P)`` and ``[I; C]`` as CSC matrices whose every entry is structural (zeros kept)."""
        import scipy.sparse as sp

        n, m = self.n, self.m
        rows, cols = np.triu_indices(n)
        order = np.lexsort((rows, cols))  # column-major, as CSC stores them
        self._p_rows, self._p_cols = rows[order], cols[order]
        Pm = sp.csc_matrix((P[self._p_rows, self._p_cols], (self._p_rows, self._p_cols)), shape=(n, n))
        a_rows = np.concatenate([np.arange(n)[:, None], n + np.tile(np.arange(m), (n, 1))], axis=1).reshape(-1)
        a_cols = np.repeat(np.arange(n), m + 1)
        A = sp.csc_matrix((self._a_values(C), (a_rows, a_cols)), shape=(n + m, n))
        # scipy keeps explicit zeros given as data, so the pattern is full whatever the values.
        assert Pm.nnz == rows.size and A.nnz == n * (m + 1)
        return Pm, A

    def _a_values(self, C: np.ndarray) -> np.ndarray:
        """The values of ``[I; C]`` in the column-major order of :meth:`_dense_csc`'s pattern."""
        return np.concatenate([np.ones((self.n, 1)), C.T], axis=1).reshape(-1)

    def _update_matrices(self, P: np.ndarray, C: np.ndarray) -> None:
        if not self.dense_pattern:
            raise SolverOptionError("osqp: update_matrices needs an adapter set up with dense_pattern = True.")
        self._prob.update(Px=P[self._p_rows, self._p_cols], Ax=self._a_values(C))

    def solve(self, q: np.ndarray, l: np.ndarray, u: np.ndarray, guess: np.ndarray | None = None) -> QPResult:
        if self.m:
            lower, upper = self._stacked_bounds(l, u)
            self._prob.update(q=q, l=lower, u=upper)
        else:
            self._prob.update(q=q)
        if guess is not None:
            self._prob.warm_start(x=guess)
        res = _quietly(self._prob.solve) if self._polish else self._prob.solve(raise_error=False)
        code = self._osqp.SolverStatus(res.info.status_val)
        if code in self._ok:
            status = Status.SOLVED
        elif code in self._inaccurate:
            status = Status.SOLVED_INACCURATE
        elif code in self._infeasible:
            status = Status.INFEASIBLE
        elif code in self._iter_limit:
            status = Status.ITERATION_LIMIT
        else:
            status = Status.NUMERICAL_ERROR
        if not status.success:
            return QPResult(None, status, int(res.info.iter), str(res.info.status))
        duals = res.y[self.n :] if self.returns_duals else None  # y of [I; C]: the rows'
        return QPResult(res.x, status, int(res.info.iter), str(res.info.status), duals)
