"""QP solver adapters for the condensed MPC: one set-up instance per QP structure, vector updates per call.

Every adapter solves the same formulation::

    min_z 1/2 z^T P z + q^T z   s.t.  lb <= z <= ub,  l <= C z <= u

``setup`` takes the matrices once (factorizations, workspaces); ``solve`` takes the
vectors that change between calls (``q``, ``l``, ``u``) and an optional primal guess, and
returns a :class:`QPResult`. Direct adapters (OSQP, DAQP, ProxQP) keep their workspace
and warm start between calls; any other solver name goes through :mod:`qpsolvers`, which
sets the problem up at every call (its interface offers nothing else).
"""

from __future__ import annotations

import abc
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError

__all__ = [
    "QPResult",
    "QPBackend",
    "backend_class",
    "make_backend",
    "DIRECT_BACKENDS",
    "OSQP_DEFAULTS",
    "qp_solver_names",
    "takes_guess",
]


@dataclass
class QPResult:
    """What a QP solve returned: primal solution (``None`` if there is none), status, iterations."""

    z: np.ndarray | None
    status: Status
    iterations: int
    raw_status: str


class QPBackend(abc.ABC):
    """A set-up QP of fixed matrices; per call only ``q``, ``l``, ``u`` and a warm start change.

    Parameters
    ----------
    P : ndarray, shape (n, n)
        Positive-definite Hessian.
    q : ndarray, shape (n,), or None
        Initial linear term; ``None`` (adapters with :attr:`bounds_form` only) for a QP without one,
        posed about its unconstrained minimiser: only :meth:`solve_bounds` may be called then.
    lb, ub : ndarray, shape (n,)
        Variable bounds (``-inf``/``inf`` for none).
    C : ndarray, shape (m, n)
        Constraint rows.
    l, u : ndarray, shape (m,)
        Initial row bounds.
    eps : float
        Tolerance of iterative solvers.
    max_iter : int
        Iteration limit.
    options : dict
        Extra solver settings, passed through.
    dense_pattern : bool
        See :attr:`dense_pattern`.
    """

    name: str = ""
    takes_guess: bool = False
    """Whether :meth:`solve` uses a primal guess (others warm start from their own last solve)."""
    bounds_form: bool = False
    """Whether :meth:`solve_bounds` (new bounds only, the linear term left at its set-up value) is cheaper
    than :meth:`solve`; the condensed MPC then poses its QPs about the unconstrained minimiser."""

    def __init__(
        self,
        P: np.ndarray,
        q: np.ndarray | None,
        lb: np.ndarray,
        ub: np.ndarray,
        C: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        eps: float,
        max_iter: int,
        options: dict[str, Any],
        dense_pattern: bool = False,
    ) -> None:
        if q is None and not self.bounds_form:
            raise SolverOptionError(f"{self.name}: a QP without a linear term needs an adapter with bounds_form.")
        self.dense_pattern = bool(dense_pattern)
        self.n, self.m = P.shape[0], C.shape[0]
        self.eps, self.max_iter, self.options = float(eps), int(max_iter), dict(options)
        self.setup(P, q, lb, ub, C, l, u)

    @abc.abstractmethod
    def setup(
        self, P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray
    ) -> None:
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

    def setup(self, P, q, lb, ub, C, l, u):  # noqa: D102 - documented in the base class
        import osqp
        import scipy.sparse as sp

        self._osqp = osqp
        if self.dense_pattern:
            P, A = self._dense_csc(P, C)
        else:
            A = sp.vstack([sp.eye(self.n, format="csc"), sp.csc_matrix(C)], format="csc")
        settings = dict(OSQP_DEFAULTS, eps_abs=self.eps, eps_rel=self.eps, max_iter=self.max_iter)
        settings.update(self.options)
        self._prob = osqp.OSQP()
        self._l = np.concatenate([lb, l])
        self._u = np.concatenate([ub, u])
        self._prob.setup(
            P if self.dense_pattern else sp.triu(sp.csc_matrix(P), format="csc"), q, A, self._l, self._u, **settings
        )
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
        return np.concatenate([np.ones((self.n, 1)), C.T], axis=1).reshape(-1)

    def _update_matrices(self, P, C):
        if not self.dense_pattern:
            raise SolverOptionError("osqp: update_matrices needs an adapter set up with dense_pattern = True.")
        self._prob.update(Px=P[self._p_rows, self._p_cols], Ax=self._a_values(C))

    def solve(self, q, l, u, guess=None):  # noqa: D102
        if self.m:
            self._l[self.n :] = l
            self._u[self.n :] = u
            self._prob.update(q=q, l=self._l, u=self._u)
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
        z = res.x if status.success else None
        return QPResult(z, status, int(res.info.iter), str(res.info.status))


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

    def setup(self, P, q, lb, ub, C, l, u):  # noqa: D102
        import daqp

        self._model = daqp.Model()
        self._bu = np.ascontiguousarray(np.concatenate([ub, u]))
        self._bl = np.ascontiguousarray(np.concatenate([lb, l]))
        # No linear term (f = NULL in DAQP): DAQP then skips the product R^-T f in every bounds update.
        self._linear = q is not None
        q = np.ascontiguousarray(q) if self._linear else None
        flag, _ = self._model.setup(np.ascontiguousarray(P), q, np.ascontiguousarray(C), self._bu, self._bl)
        if flag == -1 and self.m:
            # Infeasible at the set-up vectors (DAQP's presolve checks a row that no decision moves, e.g. a
            # terminal row on a state the controls do not reach yet): set up with the rows free instead; every
            # solve passes its own bounds, and a solve that misses a row is caught by the caller's row check.
            free_u, free_l = self._bu.copy(), self._bl.copy()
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

    def _update_matrices(self, P, C):
        flag = self._model.update(H=P, A=C) if self.m else self._model.update(H=P)
        if flag is not None and flag < 0:
            raise SolverOptionError(f"daqp could not take the new QP matrices (exit flag {flag}).")

    def solve(self, q, l, u, guess=None):  # noqa: D102
        if not self._linear:
            # DAQP would ignore the new linear term (it keeps none), so this would answer the wrong QP.
            raise SolverOptionError("daqp: this QP was set up without a linear term; use solve_bounds().")
        if self.m:
            self._bu[self.n :] = u
            self._bl[self.n :] = l
            self._model.update(f=q, bupper=self._bu, blower=self._bl)
        else:
            self._model.update(f=q)
        return self._solve()

    def solve_bounds(self, lower, upper):  # noqa: D102
        self._model.update(bupper=upper, blower=lower)
        return self._solve()

    def _solve(self) -> QPResult:
        z, _, flag, info = self._model.solve()
        status = _DAQP_STATUS.get(flag, Status.NUMERICAL_ERROR)
        return QPResult(z if status.success else None, status, int(info["iterations"]), f"exitflag {flag}")


class ProxQPBackend(QPBackend):
    """ProxSuite's dense ProxQP with its box-constraint mode.

    Box-only QPs warm start from the last result (two or three iterations in a closed
    loop). With inequality rows, warm starting from a far-away previous result was seen
    to take thousands of iterations (tens of seconds) here, so those start cold; the
    iteration limit is capped at 1000 (200 with rows) and a failure goes to the soft re-solve.
    """

    name = "proxqp"

    def setup(self, P, q, lb, ub, C, l, u):  # noqa: D102
        from proxsuite import proxqp

        self._proxqp = proxqp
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

    def _update_matrices(self, P, C):
        if self.m:
            self._qp.update(H=P, C=C)
        else:
            self._qp.update(H=P)

    def solve(self, q, l, u, guess=None):  # noqa: D102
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
        z = self._qp.results.x.copy() if status.success else None
        return QPResult(z, status, int(info.iter), str(info.status))


class QPSolversBackend(QPBackend):
    """Any solver of :mod:`qpsolvers` by name; rows with a finite side become ``G z <= h``.

    qpsolvers sets the problem up at each call, so this adapter refactorizes every time;
    it exists for breadth (every solver on the machine, one formulation), not for speed.
    """

    def __init__(self, solver: str, *args: Any, **kwargs: Any) -> None:
        self.name = solver
        # A guess only goes to solvers that use qpsolvers' initvals; the others drop it (HiGHS with a warning).
        self.takes_guess = solver in _QPSOLVERS_WARM_START
        super().__init__(*args, **kwargs)

    def setup(self, P, q, lb, ub, C, l, u):  # noqa: D102
        import qpsolvers

        self._P = np.ascontiguousarray(P)
        self._lo = np.isfinite(l)
        self._hi = np.isfinite(u)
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

    def _update_matrices(self, P, C):
        lb, ub = self._bounds
        self.setup(P, np.zeros(self.n), lb, ub, C, np.where(self._lo, 0.0, -np.inf), np.where(self._hi, 0.0, np.inf))

    def solve(self, q, l, u, guess=None):  # noqa: D102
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
            return QPResult(np.asarray(sol.x, dtype=float), Status.SOLVED, 0, "found")
        return QPResult(None, Status.INFEASIBLE, 0, "not found")


DIRECT_BACKENDS: dict[str, type[QPBackend]] = {
    "osqp": OSQPBackend,
    "daqp": DAQPBackend,
    "proxqp": ProxQPBackend,
}

# Settings per qpsolvers backend that the toolbox fixes (the caller's solver_options still win).
# OSQP >= 1.0 warns (PendingDeprecationWarning) when solve() is called without raise_error; False keeps
# failures a status, as the direct adapter does, and qpsolvers passes it on to solve().
_QPSOLVERS_DEFAULTS: dict[str, dict[str, Any]] = {"osqp": {"raise_error": False}}

# qpsolvers backends that use initvals (as of qpsolvers 4.13; the others ignore it, some with a warning).
_QPSOLVERS_WARM_START = frozenset({"osqp", "proxqp", "scs", "qpalm", "cvxopt", "kvxopt"})

# Start of qpsolvers' warnings on a solve that found no solution (solution.found is False), per solver.
_OUTCOME_WARNINGS = (
    r"(OSQP exited|Clarabel\.rs terminated|SCS returned|ECOS returned|HPIPM exited|NPPro exited|qpOASES reached"
    r"|quadprog raised) "
)

# Tolerance keyword per qpsolvers backend (so ``eps`` means the same thing everywhere).
_QPSOLVERS_TOLERANCE = {
    "osqp": ("eps_abs", "eps_rel"),
    "proxqp": ("eps_abs",),
    "piqp": ("eps_abs", "eps_rel"),
    "clarabel": ("tol_gap_abs", "tol_gap_rel", "tol_feas"),
    "scs": ("eps_abs", "eps_rel"),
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
    return solver in _QPSOLVERS_WARM_START


def backend_class(solver: str, interface: str) -> type[QPBackend]:
    """The adapter class that :func:`make_backend` sets up for ``solver``."""
    if interface != "qpsolvers" and solver in DIRECT_BACKENDS:
        return DIRECT_BACKENDS[solver]
    return QPSolversBackend


def make_backend(
    solver: str,
    interface: str,
    P: np.ndarray,
    q: np.ndarray | None,
    lb: np.ndarray,
    ub: np.ndarray,
    C: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    eps: float,
    max_iter: int,
    options: dict[str, Any],
    dense_pattern: bool = False,
) -> QPBackend:
    """Set up the adapter for ``solver`` (``interface`` ``"direct"`` where there is one, else ``"qpsolvers"``).

    ``dense_pattern``: set up so that :meth:`QPBackend.update_matrices` may change any entry.
    """
    if interface != "qpsolvers" and solver in DIRECT_BACKENDS:
        return DIRECT_BACKENDS[solver](P, q, lb, ub, C, l, u, eps, max_iter, options, dense_pattern=dense_pattern)
    opts = {key: eps for key in _QPSOLVERS_TOLERANCE.get(solver, ())}
    opts.update(_QPSOLVERS_DEFAULTS.get(solver, {}))
    opts.update(options)
    return QPSolversBackend(solver, P, q, lb, ub, C, l, u, eps, max_iter, opts, dense_pattern=dense_pattern)
