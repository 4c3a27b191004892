"""Direct re-solves with Clarabel: the one module of ``cvxpy-mpc`` that reaches past cvxpy's public API.

A re-solve of a compiled problem at a new measured state changes only the rows of Clarabel's
right-hand side ``b`` that the state enters. cvxpy's ``Problem.solve`` recomputes every matrix
from the parameters and maps the whole solution back; this adapter updates those rows of ``b``
on the Clarabel object cvxpy's warm start keeps, solves, and reads the controls' slice of
Clarabel's primal solution. A problem re-solves directly only once :meth:`ClarabelDirect.check`
has given ``Problem.solve``'s answer to the bit (status, iterations, controls); any other
problem, solver, or Clarabel error goes through ``Problem.solve``.

Tested on cvxpy 1.9.4 and clarabel 0.11.1. It relies on

- ``Problem._solver_cache["CLARABEL"]`` (private): the ``clarabel.DefaultSolver`` that cvxpy
  keeps with ``warm_start=True`` and updates at later solves;
- ``var_offsets`` (private) of an inverse datum that ``Problem.get_problem_data`` returns: where
  cvxpy's matrix stuffing puts each variable in Clarabel's primal vector (column-major);
- ``CLARABEL.STATUS_MAP`` of ``cvxpy.reductions.solvers.conic_solvers.clarabel_conif``
  (internal): cvxpy's reading of Clarabel's statuses;
- that cvxpy hands Clarabel ``P`` (its upper triangle, CSC), ``q = c``, ``A`` and ``b`` of
  ``get_problem_data("CLARABEL")`` (public), and Clarabel's public ``DefaultSolver.update``,
  ``is_data_update_allowed`` and ``solve``.

Where any of these is missing or differs (another cvxpy version), :func:`available` is False or
the check keeps ``Problem.solve`` for that problem: the answers stay cvxpy's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ClarabelDirect", "DirectData", "available", "direct_data", "status_map"]

#: A solve's outcome as cvxpy states it: (cvxpy status, controls or None, iterations, seconds in the solve).
Outcome = tuple[str, "np.ndarray | None", int, float]


def status_map() -> dict[str, str]:
    """cvxpy's reading of Clarabel's statuses (its interface's ``STATUS_MAP``); empty where this cvxpy has none."""
    try:
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL
    except ImportError:  # pragma: no cover - another cvxpy layout: Problem.solve at every call
        return {}
    table = getattr(CLARABEL, "STATUS_MAP", None)
    return {str(key): str(value) for key, value in table.items()} if isinstance(table, dict) else {}


def available(solve_keywords: dict[str, Any]) -> bool:
    """Whether direct re-solves can be used with these ``Problem.solve`` keywords of Clarabel.

    ``accept_unknown`` changes cvxpy's reading of Clarabel's status, so it keeps ``Problem.solve``.
    """
    return bool(status_map()) and "accept_unknown" not in solve_keywords


@dataclass(frozen=True)
class DirectData:
    """One compiled problem's Clarabel data, and where the measured state enters it and the controls come out.

    Between calls only the equality rows ``x_0 = x0`` of Clarabel's right-hand side ``b`` move
    (the references change only with a new parameter table), so a re-solve needs those rows of
    ``b`` and the controls' slice of Clarabel's primal solution. ``P``, ``q`` and ``A`` are
    cvxpy's, as its Clarabel interface hands them over, for the one full update a Clarabel
    object needs after its set-up (see :meth:`ClarabelDirect.resolve`).
    """

    P: Any  # the upper triangle, as cvxpy gives it to Clarabel
    q: np.ndarray
    A: Any
    rhs: np.ndarray  # Clarabel's b with the measured state at zero
    rows: np.ndarray  # the rows of b that are an entry of the measured state ...
    entries: np.ndarray  # ... which entry ...
    signs: np.ndarray  # ... times +1 or -1, exactly (so b is the same to the bit as cvxpy's)
    controls: slice  # U in Clarabel's primal vector, where cvxpy stacks it (column-major)
    shape: tuple[int, ...]

    def rhs_at(self, x0: np.ndarray) -> np.ndarray:
        """Clarabel's ``b`` at the measured state ``x0``."""
        b = self.rhs.copy()
        b[self.rows] = self.signs * x0[self.entries]
        return b

    def controls_of(self, primal: Any) -> np.ndarray:
        """The controls, shaped as cvxpy's ``U``, from Clarabel's primal solution."""
        return np.asarray(primal[self.controls], dtype=float).reshape(self.shape, order="F")


def _probe_state(nx: int) -> np.ndarray:
    """A measured state whose entries (in (1, 1.125], all different) no other entry, sum or half of them equals.

    A row of ``b`` that is not exactly one entry times +-1 then cannot pass for one.
    """
    return 1.0 + (np.arange(nx) + 1.0) / (8.0 * nx)


def _same_matrix(a: Any, b: Any) -> bool:
    """Whether two of cvxpy's problem data (sparse matrices, arrays or None) are equal, entry for entry."""
    if a is None or b is None:
        return a is b
    if hasattr(a, "tocsc"):
        return a.shape == b.shape and (a != b).nnz == 0
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


def direct_data(problem: Any, x0: Any, U: Any) -> DirectData | None:
    """``problem``'s Clarabel data, and the rows of it that the measured state ``x0`` enters (cvxpy's own data).

    ``get_problem_data`` at the state zero and at a probe: everything but ``b`` must be the
    same, and each row of ``b`` that moves must be 0 at zero and exactly one entry of the probe
    times +-1. None where that does not hold or the controls ``U`` cannot be found in the primal
    vector. The parameter ``x0`` keeps its value.
    """
    import scipy.sparse as sp

    kept = x0.value
    try:
        x0.value = np.zeros(x0.shape)
        at_zero, _, inverse = problem.get_problem_data("CLARABEL")
        probe = _probe_state(x0.shape[0])
        x0.value = probe
        at_probe, _, _ = problem.get_problem_data("CLARABEL")
    finally:
        x0.value = kept
    fixed = ("P", "c", "A", "lower_bounds", "upper_bounds")
    if set(at_zero) != set(at_probe) or any(not _same_matrix(at_zero[k], at_probe[k]) for k in fixed if k in at_zero):
        return None
    rhs = np.asarray(at_zero["b"], dtype=float)
    moved = np.asarray(at_probe["b"], dtype=float) - rhs
    rows = np.flatnonzero(moved)
    entries = np.empty(rows.size, dtype=int)
    for n, row in enumerate(rows):
        match = np.flatnonzero(np.abs(moved[row]) == probe)
        if match.size != 1 or rhs[row] != 0.0:
            return None
        entries[n] = match[0]
    # The variables' offsets in Clarabel's x are those of cvxpy's matrix stuffing (its inverse data).
    offsets = [d.var_offsets for d in inverse if isinstance(getattr(d, "var_offsets", None), dict)]
    if "P" not in at_zero or not offsets or U.id not in offsets[-1]:
        return None
    start = int(offsets[-1][U.id])
    return DirectData(
        P=sp.triu(at_zero["P"]).tocsc(),
        q=np.asarray(at_zero["c"]),
        A=at_zero["A"],
        rhs=rhs,
        rows=rows,
        entries=entries,
        signs=np.sign(moved[rows]),
        controls=slice(start, start + int(np.prod(U.shape))),
        shape=tuple(U.shape),
    )


class ClarabelDirect:
    """Direct re-solves of one compiled cvxpy problem whose solver is Clarabel (see the module notes).

    Parameters
    ----------
    problem : cvxpy.Problem
    x0 : cvxpy.Parameter
        The measured state.
    U : cvxpy.Variable
        The controls.
    statuses : dict
        cvxpy's reading of Clarabel's statuses (:func:`status_map`).

    Attributes
    ----------
    data : DirectData or None
        The data a direct re-solve updates (``None``: ``Problem.solve``, until :meth:`check` finds them).
    checked : bool
        Whether :meth:`check` ran under the current parameter values.
    """

    def __init__(self, problem: Any, x0: Any, U: Any, statuses: dict[str, str]) -> None:
        self._problem, self._x0, self._U, self._statuses = problem, x0, U, statuses
        self.data: DirectData | None = None
        self.checked = False
        self._updated: Any = None  # the Clarabel object whose data a full update has set since its set-up

    def _clarabel(self) -> Any:
        """The Clarabel object cvxpy keeps for the problem (None before its first solve)."""
        cache = getattr(self._problem, "_solver_cache", None)
        return cache.get("CLARABEL") if isinstance(cache, dict) else None

    def forget(self) -> None:
        """The problem's data moved (a new parameter table): look for the direct data again at the next solve."""
        self.data, self.checked = None, False

    def through_cvxpy(self, solve: Callable[[], Outcome]) -> Outcome:
        """Run ``solve`` (``Problem.solve`` and the reading of its answer), noting a Clarabel object cvxpy updated.

        Where cvxpy updated the Clarabel object it already had (rather than setting a new one up),
        that object's data are fully set, and a direct re-solve needs to update ``b`` alone.
        """
        before = self._clarabel()
        outcome = solve()
        if before is not None and self._clarabel() is before:
            self._updated = before
        return outcome

    def resolve(self) -> Outcome | None:
        """A direct re-solve at the parameter ``x0``'s value: the outcome as cvxpy would state it.

        Only ``b`` is updated, except at the first re-solve of a Clarabel object since its set-up:
        then ``P``, ``q``, ``A`` and ``b`` are, as cvxpy's update does (an update scales the data in
        one pass, the set-up iteratively, so the two differ in the last bits). None where there are
        no direct data or no Clarabel object, or Clarabel reports an error (cvxpy raises then,
        and ``Problem.solve`` gives its message).
        """
        data, solver = self.data, self._clarabel()
        if data is None or solver is None:
            return None
        b = data.rhs_at(np.asarray(self._x0.value, dtype=float))
        if solver is self._updated:
            solver.update(b=b)
        else:
            solver.update(P=data.P, q=data.q, A=data.A, b=b)
            self._updated = solver
        t = time.perf_counter()
        answer = solver.solve()
        seconds = time.perf_counter() - t  # our clock: Clarabel's own solve_time was seen above the whole call's
        status = self._statuses.get(str(answer.status), "solver_error")
        if status == "solver_error":
            return None
        U = data.controls_of(answer.x) if status in ("optimal", "optimal_inaccurate") else None
        return status, U, int(answer.iterations), seconds

    def check(self, solve: Callable[[], Outcome]) -> str:
        """After an optimal ``Problem.solve``: find the direct data and keep them if they re-solve it exactly.

        ``solve`` runs ``Problem.solve`` at the same state once more (through :meth:`through_cvxpy`);
        the direct re-solve that follows must give the same status, iterations and controls to
        the bit. Returns ``""`` where the data are kept, else why ``Problem.solve`` stays.
        """
        import cvxpy as cp

        self.checked = True
        solver = self._clarabel()
        if solver is None or not solver.is_data_update_allowed():
            return "Clarabel's data cannot be updated"
        data = direct_data(self._problem, self._x0, self._U)
        if data is None:
            return "the measured state does not enter Clarabel's data as rows of b"
        try:
            status, U, iterations, _ = self.through_cvxpy(solve)
        except cp.error.SolverError:  # pragma: no cover - it has just solved this state: keep Problem.solve
            return "Problem.solve failed"
        self.data = data
        again = self.resolve()
        same = again is not None and again[0] == status and again[2] == iterations
        if not same or U is None or not np.array_equal(again[1], U):
            self.data = None
            return "a direct re-solve is not exact"
        return ""
