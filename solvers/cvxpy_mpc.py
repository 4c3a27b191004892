"""Backend ``cvxpy-mpc``: the same linear MPC as ``osqp-mpc``, written as a careful cvxpy user would.

This is the seed paper's "CVX" comparator, made a fair one: the same horizon, costs,
constraints and phase resets as ``osqp-mpc``, but in cvxpy's modelling layer, with

- vectorised expressions (no Python loop over the horizon in the model);
- ``cp.Parameter`` objects for the measured state and for the reference (as it enters the costs'
  tracking targets), so each problem is canonicalised once and re-solved with new parameter
  values (DPP compliant);
- costs in tracking form, ``1/2 |L^T z - t(p)|^2`` with ``L L^T`` the Hessian, so that the
  objective's value is the plan's cost. Written as ``1/2 z^T H z + h(p)^T z`` without its
  constant, the LIPM's objective is about -751 for a cost of 0.015, and every solver's
  relative tolerance then refers to the wrong scale;
- one problem per phase offset (the reset rows move with the offset), built lazily, or all at
  once by :meth:`CvxpyMPC.prepare` (each compilation is logged at INFO on the
  ``ocp_toolbox.solvers.cvxpy_mpc`` logger with its time);
- warm starts (``warm_start=True``: cvxpy re-uses the solver's set-up and updates its data);
- direct re-solves (``direct_resolve=True``): after a problem's first solve, a call updates only
  the rows of Clarabel's right-hand side that the measured state enters and reads the controls
  from Clarabel's solution, where ``Problem.solve`` recomputes every matrix from the parameters
  and maps the whole solution back (about 60 % of a call on the LIPM). The rows are found from
  cvxpy's own data (:func:`_direct_data`), and a problem re-solves directly only once a check
  has given ``Problem.solve``'s answer to the bit (:meth:`CvxpyMPC._check_direct`); any other
  problem, solver, or Clarabel error goes through ``Problem.solve``;
- an interior-point solver, CLARABEL (it ships with cvxpy), by default. OSQP's ADMM on this
  sparse formulation stops at its iteration limit (10^4) at ``eps = 1e-7`` once a state
  constraint is active (the point mass against the wall), whatever its rho, scaling or sigma.

The formulation is the sparse one (states and controls as variables, dynamics as equality
constraints), which is what a cvxpy user writes; the condensed formulation lives in
``osqp-mpc``. The constraint rows (affine in the states and controls) are imposed where the
horizon rule of :class:`~ocp_toolbox.model.layout.HorizonLayout` puts them, each with its
parameter row: the path rows of the states alone on ``x_1..x_H`` (``state_row[1:]``), the path
rows that involve the controls on ``(x_j, u_j)`` (``stage_row``), the terminal rows on the
states the terminal cost is charged on (the phase ends inside the horizon, before the reset,
and ``x_H`` where ``final_row >= 0``). A declared soft row is ``lb - s <= h <= ub + s`` with a
slack ``s >= 0`` per place, priced ``l1 s + l2 s^2`` as declared, in every problem. A problem
without mixed, terminal or soft rows gets none of these pieces (its model is the one of the
state rows alone).

Only an ``optimal`` answer counts as solved: an inaccurate one
(``optimal_inaccurate``, ``user_limit``, ...) is re-solved with ``retry_qp_solver``, and is
reported as a failure if that fails too. On infeasible hard rows a soft problem (every finite
side of every hard path and terminal row relaxed by a slack under the same exact L1 penalty as
``osqp-mpc``; declared soft rows keep their prices) is solved and the answer flagged
``Status.SOFT_FALLBACK``. When nothing gives a usable answer, the solution is the safe plan
(see :func:`ocp_toolbox.contract.solution.safe_solution`).

The numbers come from the core's :func:`ocp_toolbox.lq.tables.linear_quadratic_data` and the
horizon's structure from :meth:`ocp_toolbox.OCP.horizon_layout`. Every way the reference
enters a compiled problem is a ``cp.Parameter`` (the tracking targets, any remainder of the
linear terms, the offsets of path and terminal rows that depend on the parameters), so
:meth:`CvxpyMPC.set_parameter_values` only assigns new values to them: nothing is
canonicalised again (unless the new table needs another structure, e.g. a path or terminal
row's Jacobian that moves with the parameters, when the problems are built again).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.contract.capabilities import LINEAR_QUADRATIC
from ocp_toolbox.contract.controllers import ControlPlan
from ocp_toolbox.contract.options import SolverOptions, doc
from ocp_toolbox.contract.solution import Solution, plan_violation, plan_violations, safe_solution, solver_stats
from ocp_toolbox.contract.solver import Solver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.lq.tables import LinearQuadraticData, linear_quadratic_data
from ocp_toolbox.model.constraints import ConstraintRows
from ocp_toolbox.model.layout import HorizonLayout
from ocp_toolbox.model.problem import OCP

__all__ = ["CvxpyMPC", "CvxpyMPCOptions"]

# Earlier names of two options (osqp-mpc spells them the same way now); either is refused with the current name.
_RENAMED = {"cvx_solver": "qp_solver", "retry_solver": "retry_qp_solver"}


@dataclass(frozen=True)
class CvxpyMPCOptions(SolverOptions):
    """Options of ``cvxpy-mpc`` (see :class:`CvxpyMPC`)."""

    warm_start: bool = doc(True, "cvxpy's warm_start: re-use the solver's set-up and its last solution.")
    direct_resolve: bool = doc(
        True,
        "With CLARABEL and warm_start: re-solve a compiled problem by updating only the rows of Clarabel's data "
        "that the measured state enters, and read the controls from its solution, instead of cvxpy's "
        "Problem.solve (which recomputes all the problem data from the parameters and maps the whole solution "
        "back at every call). The same answers bit for bit: checked on each problem at its first solve, which "
        "keeps Problem.solve where they are not; False: Problem.solve at every call.",
    )
    solver_options: Mapping[str, Any] | None = doc(
        None, "Extra keywords of cvxpy's Problem.solve with qp_solver (not passed to retry_qp_solver)."
    )
    qp_solver: str = doc(
        "CLARABEL",
        "cvxpy solver name: 'CLARABEL' (interior point, ships with cvxpy), 'OSQP', 'PIQP', 'PROXQP', ... where "
        "installed (any case).",
    )
    retry_qp_solver: str | None = doc(
        "CLARABEL",
        "Solver that re-solves a problem qp_solver did not solve to 'optimal' (inaccurate, iteration limit, "
        "solver error; not a certified infeasibility) before the answer is given up or the soft problem is "
        "tried; None, or the same name as qp_solver, means no retry.",
    )
    eps: float = doc(
        1e-9,
        "Solver tolerance, mapped onto each solver's own keywords (1e-7 leaves up to 1e-3 of acceleration in a "
        "nearly active position constraint of the point mass; the soft problem's relative gap is "
        "eps / soft_penalty for CLARABEL).",
    )
    max_iter: int = doc(10000, "Iteration limit of each solver.")
    soft_penalty: float = doc(1e3, "Exact L1 penalty on the slacks of the soft re-solve, per unit of h.")
    soft_quadratic: float = doc(1.0, "Small quadratic weight on the slacks of the soft re-solve.")
    box_tolerance: float = doc(
        1e-6, "Answers further outside the control box than this are refused; closer ones are clipped into it."
    )

    def validate(self, who: str) -> None:
        """Solvers installed for cvxpy; positive finite tolerances and penalties; a positive iteration limit."""
        import cvxpy as cp

        installed = cp.installed_solvers()
        for key in ("qp_solver", "retry_qp_solver"):
            value = getattr(self, key)
            if value is None and key == "retry_qp_solver":
                continue
            if value is None or value.upper() not in installed:
                none = " (or None for no retry)" if key == "retry_qp_solver" else ""
                raise SolverOptionError(
                    f"{who}: {key} {value!r} is not installed for cvxpy; choose one of {', '.join(installed)}{none}."
                )
        for key in ("eps", "soft_penalty", "soft_quadratic", "box_tolerance"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise SolverOptionError(f"{who}: {key} must be a positive finite number; got {value!r}.")
        if self.max_iter < 1:
            raise SolverOptionError(f"{who}: max_iter must be a positive integer; got {self.max_iter!r}.")


# Tolerance keywords of cvxpy's solver interfaces, so ``eps`` means the same for each.
_TOLERANCES = {
    "OSQP": {"eps_abs": None, "eps_rel": None},  # cvxpy turns polishing on itself
    "PROXQP": {"eps_abs": None},
    "PIQP": {"eps_abs": None, "eps_rel": None},
    "CLARABEL": {"tol_gap_abs": None, "tol_gap_rel": None, "tol_feas": None},
    "SCS": {"eps_abs": None, "eps_rel": None},
}
_ITERATIONS = {"OSQP": "max_iter", "PROXQP": "max_iter", "PIQP": "max_iter", "CLARABEL": "max_iter", "SCS": "max_iters"}

# Relative duality-gap keyword, tightened for the soft problem (see CvxpyMPC._kwargs).
_GAP_RELATIVE = {"CLARABEL": "tol_gap_rel"}

# cvxpy's problem status -> the toolbox's. Inaccurate outcomes are unverified answers: never a success.
_CVX_STATUS: dict[str, Status] = {
    "optimal": Status.SOLVED,
    "optimal_inaccurate": Status.NUMERICAL_ERROR,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "unbounded": Status.NUMERICAL_ERROR,  # the QP is strictly convex in the controls: numerics, not the model
    "unbounded_inaccurate": Status.NUMERICAL_ERROR,
    "user_limit": Status.ITERATION_LIMIT,
    "solver_error": Status.NUMERICAL_ERROR,
}


def _clarabel_status_map() -> dict[str, str]:
    """cvxpy's reading of Clarabel's statuses (its interface's ``STATUS_MAP``); empty where this cvxpy has none."""
    try:
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL
    except ImportError:  # pragma: no cover - another cvxpy layout: Problem.solve at every call
        return {}
    table = getattr(CLARABEL, "STATUS_MAP", None)
    return {str(key): str(value) for key, value in table.items()} if isinstance(table, dict) else {}


def _factor(H: np.ndarray) -> np.ndarray:
    """``L`` with ``L L^T = H`` for a symmetric positive semi-definite ``H`` (columns of zero weight dropped)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = w > 1e-12 * max(1.0, float(np.abs(w).max(initial=0.0)))
    return V[:, keep] * np.sqrt(w[keep])


def _tracking(L: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Write ``1/2 |L^T z|^2 + h_i^T z`` as ``1/2 |L^T z - t_i|^2 + r_i^T z + const`` for each row ``h_i``.

    Returns the targets ``t`` (rows ``t_i = -L^+ h_i``) and the remainders ``r = h + t L^T`` (the part of
    ``h`` outside the range of ``L``), or ``None`` for the remainders when they all vanish (tracking costs).
    """
    t = -np.linalg.lstsq(L, h.T, rcond=None)[0].T if L.shape[1] else np.zeros((h.shape[0], 0))
    rest = h + t @ L.T
    scale = max(1.0, float(np.abs(h).max(initial=0.0)))
    return t, (rest if np.abs(rest).max(initial=0.0) > 1e-12 * scale else None)


@dataclass(frozen=True)
class _DirectData:
    """One compiled problem's Clarabel data, and where the measured state enters it and the controls come out.

    Between calls only the equality rows ``x_0 = x0`` of Clarabel's right-hand side ``b`` move
    (the references change only through ``set_parameter_values``), so a re-solve needs those rows
    of ``b`` and the controls' slice of Clarabel's primal solution, not cvxpy's recomputation of
    every matrix from the parameters and its mapping of the whole solution back. ``P``, ``q`` and
    ``A`` are cvxpy's, as its Clarabel interface hands them over, for the one full update a
    Clarabel object needs after its set-up (see :meth:`CvxpyMPC._clarabel_solve`).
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


def _direct_data(problem: Any, x0: Any, U: Any, solver: str) -> _DirectData | None:
    """``problem``'s data for ``solver``, and the rows of it that the measured state ``x0`` enters (cvxpy's own data).

    ``get_problem_data`` at the state zero and at a probe: everything but ``b`` must be the
    same, and each row of ``b`` that moves must be 0 at zero and exactly one entry of the probe
    times +-1. None where that does not hold or the controls cannot be found in the primal vector.
    """
    import scipy.sparse as sp

    kept = x0.value
    try:
        x0.value = np.zeros(x0.shape)
        at_zero, _, inverse = problem.get_problem_data(solver)
        probe = _probe_state(x0.shape[0])
        x0.value = probe
        at_probe, _, _ = problem.get_problem_data(solver)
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
    return _DirectData(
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


@dataclass
class _Problem:
    """One compiled cvxpy problem (one phase offset, hard or soft) and the parameters the reference enters."""

    problem: Any
    x0: Any
    U: Any
    soft: bool
    layout: HorizonLayout
    references: dict[str, Any]
    compiled: bool = False  # whether cvxpy has canonicalised it (at its first solve)
    # Direct re-solves (the option direct_resolve): the data (None: Problem.solve at every call), whether they
    # were looked for under the current parameter values, and the Clarabel object whose data a full update
    # has set since its set-up (cvxpy's, or the first direct re-solve's).
    direct: _DirectData | None = None
    direct_checked: bool = False
    direct_updated: Any = None


class CvxpyMPC(Solver):
    """Linear MPC across phase resets in cvxpy: parameterised, vectorised, warm started, one problem per offset.

    Parameters
    ----------
    ocp : OCP
        Affine dynamics and reset, convex quadratic costs, path and terminal rows affine in the
        states and controls (hard or declared soft).
    horizon : int, optional
        Horizon in samples (default one phase).
    **options
        The fields of :class:`CvxpyMPCOptions` (``CvxpyMPCOptions.describe()`` lists them):
        ``qp_solver``, ``retry_qp_solver``, ``eps``, ``max_iter``, ``warm_start``,
        ``soft_penalty``, ``soft_quadratic``, ``box_tolerance`` and ``solver_options`` (extra
        keywords of ``Problem.solve``).

    Notes
    -----
    ``eps`` defaults to ``1e-9``: an interior-point gap of ``1e-7`` leaves slack in a nearly
    active state constraint, and a position constraint reached through ``dt^2 / 2`` turns that
    slack into up to ``1e-3`` of acceleration (the point mass at rest against the wall); at
    ``1e-9`` CLARABEL's first control agrees with the exact optimum to ``3e-5`` there, in the
    same time. The soft problem's relative duality gap is ``eps / soft_penalty`` (CLARABEL),
    because the penalty dominates its objective.

    ``stats``: the shared keys (``iterations`` and ``solver_time`` summed over every solve the
    answer took, ``solver_status`` cvxpy's status of the last one, ``violation`` the plan's
    worst hard-row violation), ``soft_violation`` (its worst declared soft-row violation, on a
    problem with soft rows), ``qp_solver``, and cvxpy's status of each attempt: ``cvx_status``
    (the hard problem), ``retry_cvx_status`` with ``retry_qp_solver`` when a retry ran, and the same with a
    ``soft_`` prefix for the soft problem (after ``hard_status``, the hard attempt's status).
    """

    name = "cvxpy-mpc"
    description = "the same linear MPC in cvxpy (parameterised, vectorised, warm started): the paper's CVX comparator"
    requires = ("cvxpy",)
    Options = CvxpyMPCOptions
    options: CvxpyMPCOptions
    capabilities = LINEAR_QUADRATIC  # the problems the linear-quadratic tables describe
    logger = logging.getLogger("ocp_toolbox.solvers.cvxpy_mpc")

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        import cvxpy as cp

        self._cp = cp
        opts = self.options
        solver = opts.qp_solver.upper()
        retry = None if opts.retry_qp_solver is None else opts.retry_qp_solver.upper()
        self.qp_solver: str = solver
        # A retry with the solver itself would only repeat the answer.
        self.retry_qp_solver: str | None = retry if retry != solver else None
        extra = dict(opts.solver_options or {})
        self._solve_kwargs = {
            (name, soft): {**self._kwargs(name, soft), **(extra if name == solver else {})}
            for name in (solver, self.retry_qp_solver)
            if name is not None
            for soft in (False, True)
        }
        self._warm_start = bool(opts.warm_start)
        # Direct re-solves update the Clarabel object cvxpy's warm start keeps (without one cvxpy sets a new one
        # up at every call); accept_unknown changes cvxpy's reading of Clarabel's status, so it keeps Problem.solve.
        self._clarabel_status: dict[str, str] = _clarabel_status_map() if opts.direct_resolve else {}
        self._direct = bool(
            self._clarabel_status
            and self._warm_start
            and "accept_unknown" not in self._solve_kwargs.get(("CLARABEL", False), {})
        )
        self.data: LinearQuadraticData = linear_quadratic_data(ocp, self.name)
        # The costs in tracking form (see the class notes): factors, targets per parameter row, remainders.
        self._Lr = _factor(ocp.dt * self.data.running.hessian)
        self._Ln = _factor(self.data.terminal.hessian)
        self._targets()
        rows, terminal = ocp.path_rows, ocp.terminal_rows
        # Path rows of the states alone (on x_1..x_H) and rows that involve the controls (on (x_j, u_j)).
        self._state_rows: np.ndarray = np.flatnonzero(~rows.mixed)
        self._mixed_rows: np.ndarray = np.flatnonzero(rows.mixed)
        # Hard rows have a soft re-solve (the fallback); declared soft rows are priced in every problem.
        self._has_hard_rows = bool((~rows.soft).any() or (~terminal.soft).any())
        self._has_soft_rows = bool(rows.any_soft or terminal.any_soft)
        self._problems: dict[tuple[int, bool, str], _Problem] = {}

    def _parse_options(self, given: dict[str, Any]) -> SolverOptions:
        for old, new in _RENAMED.items():
            if old in given:
                raise SolverOptionError(
                    f"{self.name}: option {old!r} is now called {new!r} (the same name as in osqp-mpc); "
                    f"give {new}={given[old]!r}."
                )
        return super()._parse_options(given)

    def _targets(self) -> None:
        """Tracking targets and remainders of the costs for every parameter row of ``self.data``."""
        self._run_target, self._run_rest = _tracking(self._Lr, self.ocp.dt * self.data.running_linear)
        self._term_target, self._term_rest = _tracking(self._Ln, self.data.terminal_linear)

    @staticmethod
    def _terminal_places(layout: HorizonLayout) -> list[int]:
        """Parameter rows of the terminal states, in the rule's order: the phase ends inside, then ``x_H``."""
        term = [*layout.terminal_row[layout.terminal_row >= 0]]
        if layout.final_row >= 0:
            term.append(layout.final_row)
        return term

    def _reference_values(self, layout: HorizonLayout) -> dict[str, np.ndarray | None]:
        """The values of a problem's reference parameters under the current table (``None``: not a parameter).

        ``path_offset``: the offsets of the path rows of the states alone on ``x_1..x_H``;
        ``mixed_offset``: those of the rows that involve the controls on ``(x_j, u_j)``;
        ``terminal_offset``: those of the terminal rows on the terminal states; each a parameter
        only where the offsets depend on the parameters.
        """
        term = self._terminal_places(layout)
        data = self.data
        values: dict[str, np.ndarray | None] = {
            "reference_running": self._run_target[layout.stage_row],
            "reference_terminal": self._term_target[term],
            "linear_running": None if self._run_rest is None else self._run_rest[layout.stage_row],
            "linear_terminal": None if self._term_rest is None else self._term_rest[term],
            "path_offset": None,
            "mixed_offset": None,
            "terminal_offset": None,
        }
        if self.ocp.nh and data.path_offset_varies:
            if not len(self._mixed_rows):
                values["path_offset"] = data.path_offset[layout.state_row[1:]]
            else:
                if len(self._state_rows):
                    values["path_offset"] = data.path_offset[layout.state_row[1:]][:, self._state_rows]
                values["mixed_offset"] = data.path_offset[layout.stage_row][:, self._mixed_rows]
        if self.ocp.terminal_rows.n and data.terminal_constraints.offset_varies:
            values["terminal_offset"] = data.terminal_constraints.offset[term]
        return values

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Assign the new reference to every compiled problem's parameters (rebuilt only if the structure moves)."""
        self.data = linear_quadratic_data(self.ocp, self.name, table)
        had = (self._run_rest is None, self._term_rest is None)
        self._targets()
        if self.data.constraint_matrices_vary or had != (self._run_rest is None, self._term_rest is None):
            self._problems = {}  # the new table changes the model's structure, not only its numbers
            return
        for prob in self._problems.values():
            prob.direct, prob.direct_checked = None, False  # b and q move: found again at the next solve
            for name, value in self._reference_values(prob.layout).items():
                if value is not None:
                    prob.references[name].value = value

    def _kwargs(self, solver: str, soft: bool) -> dict[str, Any]:
        """``Problem.solve`` keywords of ``solver``: ``eps`` and ``max_iter`` under the solver's own names."""
        eps = float(self.options.eps)
        kwargs: dict[str, Any] = {key: eps for key in _TOLERANCES.get(solver, {})}
        if soft and solver in _GAP_RELATIVE:
            # The penalty dominates the soft objective (1e3 x violation against a cost of ~1 on the LIPM), so a
            # relative gap of eps would be eps * soft_penalty in the cost's units; eps / soft_penalty keeps it ~eps.
            kwargs[_GAP_RELATIVE[solver]] = eps / float(self.options.soft_penalty)
        if solver in _ITERATIONS:
            kwargs[_ITERATIONS[solver]] = int(self.options.max_iter)
        return kwargs

    # ------------------------------------------------------------------ model
    def _build(self, i: int, soft: bool, solver: str) -> _Problem:
        """The cvxpy problem of phase offset ``i``: the hard one, or with ``soft`` the fallback's soft re-solve."""
        cp, ocp, data, H = self._cp, self.ocp, self.data, self.horizon
        nx, nu = ocp.nx, ocp.nu
        layout = ocp.horizon_layout(i, H)
        A, B, c = data.dynamics.A, data.dynamics.B, data.dynamics.c
        S, s = data.reset.A, data.reset.c
        values = self._reference_values(layout)
        refs: dict[str, Any] = {}

        def parameter(name: str, shape: tuple[int, ...]) -> Any:
            refs[name] = cp.Parameter(shape, name=name, value=values[name])
            return refs[name]

        X = cp.Variable((H + 1, nx), name="x")
        U = cp.Variable((H, nu), name="u")
        x0 = cp.Parameter(nx, name="x0")
        # The reference, as it enters the cost: the tracking targets of the running cost per step and of
        # the terminal cost per terminal state (each a function of the reference row), in the horizon rule's
        # order: the terminal costs at phase ends (on the states reached, before any reset), then the final one.
        ref_run = parameter("reference_running", (H, self._Lr.shape[1]))
        term_rows = np.flatnonzero(layout.terminal_row >= 0)
        Y = X[:-1] @ A.T + U @ B.T + np.broadcast_to(c, (H, nx))  # next states before any reset
        terminal_states = [Y[term_rows]] if len(term_rows) else []
        if layout.final_row >= 0:
            terminal_states.append(X[H : H + 1])
        T = cp.vstack(terminal_states) if len(terminal_states) > 1 else terminal_states[0]
        ref_term = parameter("reference_terminal", (T.shape[0], self._Ln.shape[1]))

        reset_rows = np.flatnonzero(layout.reset)
        plain_rows = np.setdiff1d(np.arange(H), reset_rows)
        constraints = [X[0] == x0, X[1:][plain_rows] == Y[plain_rows]]
        if len(reset_rows):
            constraints.append(X[1:][reset_rows] == Y[reset_rows] @ S.T + np.broadcast_to(s, (len(reset_rows), nx)))
        for lo, hi, cols in ((ocp.u_lb, None, np.isfinite(ocp.u_lb)), (None, ocp.u_ub, np.isfinite(ocp.u_ub))):
            if cols.any():
                idx = np.flatnonzero(cols)
                if lo is not None:
                    constraints.append(U[:, idx] >= np.broadcast_to(lo[idx], (H, len(idx))))
                else:
                    constraints.append(U[:, idx] <= np.broadcast_to(hi[idx], (H, len(idx))))

        Z = cp.hstack([X[:-1], U])
        # Tracking form: the objective's value is the plan's cost (less a constant that vanishes for
        # tracking costs), so the solvers' relative tolerances are relative to the cost itself.
        objective = 0.5 * cp.sum_squares(Z @ self._Lr - ref_run) + 0.5 * cp.sum_squares(T @ self._Ln - ref_term)
        if values["linear_running"] is not None:
            objective += cp.sum(cp.multiply(parameter("linear_running", (H, nx + nu)), Z))
        if values["linear_terminal"] is not None:
            objective += cp.sum(cp.multiply(parameter("linear_terminal", (T.shape[0], nx)), T))

        # Constraint rows by the horizon rule: (rows imposed, the rows' values at every place, slack name).
        path_rows, terminal_rows = ocp.path_rows, ocp.terminal_rows
        groups: list[tuple[ConstraintRows, np.ndarray, Any, str]] = []
        if len(self._state_rows):  # rows of the states alone on x_1..x_H, with state_row[1:]
            idx = self._state_rows
            samples = layout.state_row[1:]
            J = data.path_jacobian[samples][:, idx]
            if values["path_offset"] is None:
                h0 = data.path_offset[samples][:, idx]
            else:
                h0 = parameter("path_offset", (H, len(idx)))
            if np.allclose(J, J[:1]):
                Hx = X[1:] @ J[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per sample
                Hx = cp.vstack([X[j + 1] @ J[j].T for j in range(H)]) + h0
            groups.append((path_rows, idx, Hx, "slack"))
        if len(self._mixed_rows):  # rows that involve the controls on (x_j, u_j), with stage_row
            idx = self._mixed_rows
            G = np.concatenate([data.path.jacobian, data.path.control_jacobian], axis=2)[layout.stage_row][:, idx]
            if values["mixed_offset"] is not None:
                h0 = parameter("mixed_offset", (H, len(idx)))
            else:
                h0 = data.path_offset[layout.stage_row][:, idx]
            if (G == G[:1]).all():
                Hm = Z @ G[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per step
                Hm = cp.vstack([Z[j] @ G[j].T for j in range(H)]) + h0
            groups.append((path_rows, idx, Hm, "mixed_slack"))
        if terminal_rows.n:  # terminal rows on the terminal states T, with their terminal cost's rows
            places = self._terminal_places(layout)
            JT = data.terminal_constraints.jacobian[places]
            if values["terminal_offset"] is not None:
                h0 = parameter("terminal_offset", (T.shape[0], terminal_rows.n))
            else:
                h0 = data.terminal_constraints.offset[places]
            if (JT == JT[:1]).all():
                HT = T @ JT[0].T + h0
            else:  # a Jacobian that moves with the parameters: one row per terminal state
                HT = cp.vstack([T[e] @ JT[e].T for e in range(T.shape[0])]) + h0
            groups.append((terminal_rows, np.arange(terminal_rows.n), HT, "terminal_slack"))
        slacks, prices = [], []
        for rows_of, idx, value, name in groups:
            imposed, slack, price = self._impose(value, rows_of, idx, soft, name)
            constraints += imposed
            slacks += [] if slack is None else [slack]
            prices += [] if price is None else [price]
        for slack in slacks:  # the fallback's exact L1 penalty on the hard rows' slacks
            objective += self.options.soft_penalty * cp.sum(slack)
            objective += 0.5 * self.options.soft_quadratic * cp.sum_squares(slack)
        for price in prices:  # the declared prices of the soft rows
            objective += price
        problem = cp.Problem(cp.Minimize(objective), constraints)
        if not problem.is_dcp(dpp=True):  # pragma: no cover - guards the model against edits
            raise SolverOptionError(f"{self.name}: the model is not DPP; it would be recompiled at every call.")
        self.build_count += 1
        return _Problem(problem, x0, U, soft, layout, refs)

    def _impose(
        self, value: Any, rows: ConstraintRows, idx: np.ndarray, fallback: bool, name: str
    ) -> tuple[list[Any], Any, Any]:
        """The constraints of rows ``idx`` of ``rows`` on their values ``value`` ``(m, len(idx))``, one row per place.

        A hard row is ``lb <= h <= ub`` (its finite sides), or in the soft re-solve (``fallback``)
        ``lb - s <= h <= ub + s`` with a slack ``s >= 0`` per row and place. A declared soft row is
        ``lb - s <= h <= ub + s``, ``s >= 0``, in every problem, priced ``l1 * s + l2 * s**2`` as
        declared (one slack serves both sides: at the optimum it is the row's violation).

        Returns
        -------
        constraints : list
        slack : cvxpy.Variable or None
            The hard rows' slacks ``(m, hard rows)`` of the soft re-solve (priced by the caller).
        price : cvxpy.Expression or None
            The declared price of the soft rows' slacks.
        """
        cp = self._cp
        m = value.shape[0]
        lb, ub, soft = rows.lb[idx], rows.ub[idx], rows.soft[idx]
        hard_cols, soft_cols = np.flatnonzero(~soft), np.flatnonzero(soft)
        slack = cp.Variable((m, len(hard_cols)), nonneg=True, name=name) if fallback and len(hard_cols) else None
        declared = cp.Variable((m, len(soft_cols)), nonneg=True, name=f"soft_{name}") if len(soft_cols) else None
        column = np.zeros(len(idx), dtype=int)  # each row's column in its slack
        column[hard_cols], column[soft_cols] = np.arange(len(hard_cols)), np.arange(len(soft_cols))
        constraints = []
        for bound, sign in ((lb, 1.0), (ub, -1.0)):
            finite = np.isfinite(bound)
            for kind, s in ((~soft, slack), (soft, declared)):
                cols = np.flatnonzero(finite & kind)
                if not len(cols):
                    continue
                lhs = sign * (value[:, cols] - np.broadcast_to(bound[cols], (m, len(cols))))
                constraints.append(lhs >= (-s[:, column[cols]] if s is not None else 0))
        price = None
        if declared is not None:
            l1, l2 = rows.l1[idx][soft_cols], rows.l2[idx][soft_cols]
            price = cp.sum(declared @ l1)
            quadratic = np.flatnonzero(l2 > 0)
            if len(quadratic):
                price += cp.sum_squares(declared[:, quadratic] @ np.diag(np.sqrt(l2[quadratic])))
        return constraints, slack, price

    def _get(self, i: int, soft: bool = False, solver: str | None = None) -> _Problem:
        # One compiled copy per solver: cvxpy would recompile a problem whose solver changes between calls.
        key = (i, soft, solver or self.qp_solver)
        prob = self._problems.get(key)
        if prob is None:
            prob = self._problems[key] = self._build(i, soft, key[2])
        return prob

    def forget_history(self) -> bool:
        """Drop every problem's cached solver object: the next solve of each sets a new one up, as a new solver's would.

        cvxpy's warm start keeps the QP solver object of a problem's first solve and updates its
        data at later ones (Clarabel keeps the scaling of that first set-up), so answers depend
        on where each problem was first solved; the canonicalisations (the expensive part) and
        the direct re-solves' data depend on nothing solved and are kept (the next solve of each
        problem goes through ``Problem.solve``, as a new solver's does). False where this cvxpy
        keeps no ``_solver_cache``.
        """
        problems = [prob.problem for prob in self._problems.values()]
        if not all(isinstance(getattr(problem, "_solver_cache", None), dict) for problem in problems):
            return False
        for problem in problems:
            problem._solver_cache.clear()
        return True

    @property
    def starts_from_last_solve(self) -> bool:
        """False with Clarabel: an interior-point method starts every solve from its own initial point.

        cvxpy's warm start keeps Clarabel's set-up and updates its data (see :meth:`forget_history`),
        but no iterate: the iterations, and so the time, of a call do not depend on the calls before.
        True for any other ``qp_solver`` with ``warm_start`` (cvxpy starts OSQP from its last solution;
        the others were not checked).
        """
        return self._warm_start and self.qp_solver != "CLARABEL"

    def _prepare(self, offsets: list[int]) -> str:
        """Build and canonicalise every problem a later call from ``offsets`` may need.

        The hard problem, the soft re-solve where there are hard constraint rows (path or
        terminal), and both again for ``retry_qp_solver`` where a retry is set; otherwise each is
        compiled at its first use, inside that call.
        """
        solvers = [self.qp_solver] + ([self.retry_qp_solver] if self.retry_qp_solver else [])
        for i in offsets:
            for soft in (False, True) if self._has_hard_rows else (False,):
                for solver in solvers:
                    prob = self._get(i, soft, solver)
                    if not prob.compiled:
                        prob.x0.value = self.ocp.initial_state
                        self._run(prob, solver, solver_stats())
        return f"{len(self._problems)} problems"

    # ------------------------------------------------------------------ solving
    def _run(self, prob: _Problem, solver: str, stats: dict[str, Any]) -> tuple[np.ndarray | None, Status, str]:
        """Solve one compiled problem with ``solver``; the controls (clipped into the box) or ``None``.

        Adds the solve's iterations and solver time to ``stats`` and sets its ``solver_status``.
        """
        cp = self._cp
        t = time.perf_counter()
        direct = self._clarabel_solve(prob) if solver == "CLARABEL" else None
        if direct is not None:
            status, U, iterations, inside = direct
        else:
            try:
                status, U, iterations, inside = self._solve_through_cvxpy(prob, solver)
            except cp.error.SolverError as exc:
                stats["solver_time"] += time.perf_counter() - t
                stats["solver_status"] = f"SolverError: {exc}"
                return None, Status.NUMERICAL_ERROR, stats["solver_status"]
            wall = time.perf_counter() - t
            if not prob.compiled:
                prob.compiled = True
                self.logger.info(
                    "%s: compiled the %s problem of phase offset %d for %s (first solve) in %.3f s",
                    self.name,
                    "soft" if prob.soft else "hard",
                    prob.layout.start_sample,
                    solver,
                    wall,
                )
            inside = wall if inside is None else inside
            if self._direct and solver == "CLARABEL" and not prob.direct_checked and status == "optimal":
                self._check_direct(prob)
        stats["iterations"] += iterations
        stats["solver_time"] += inside
        stats["solver_status"] = str(status)
        # Only a converged answer is used: cvxpy's inaccurate statuses (optimal_inaccurate, user_limit, ...)
        # are unverified, so they are failures here (and a reason to retry), never a success.
        result = _CVX_STATUS.get(status, Status.NUMERICAL_ERROR)
        if not result.success or U is None:
            return None, result if not result.success else Status.NUMERICAL_ERROR, str(status)
        U = np.asarray(U, dtype=float)
        V = np.clip(U, self.ocp.u_lb, self.ocp.u_ub)
        if not np.abs(U - V).max() <= self.options.box_tolerance:
            return None, Status.NUMERICAL_ERROR, f"{status} (answer outside the control box)"
        return V, result, str(status)

    def _solve_through_cvxpy(self, prob: _Problem, solver: str) -> tuple[str, Any, int, float | None]:
        """``Problem.solve`` with ``solver``: cvxpy's (status, U, iterations, solve time or None); raises SolverError.

        Where cvxpy updated the Clarabel object it already had (rather than setting a new one
        up), that object's data are fully set: ``prob.direct_updated`` records it.
        """
        before = self._clarabel(prob) if solver == "CLARABEL" else None
        prob.problem.solve(solver=solver, warm_start=self._warm_start, **self._solve_kwargs[solver, prob.soft])
        if before is not None and self._clarabel(prob) is before:
            prob.direct_updated = before
        info = prob.problem.solver_stats
        iterations = int(info.num_iters or 0) if info is not None else 0
        inside = None if info is None or info.solve_time is None else float(info.solve_time)
        return prob.problem.status, prob.U.value, iterations, inside

    def _clarabel(self, prob: _Problem) -> Any:
        """The Clarabel object cvxpy keeps for ``prob`` (None before its first solve or after forget_history)."""
        cache = getattr(prob.problem, "_solver_cache", None)
        return cache.get("CLARABEL") if isinstance(cache, dict) else None

    def _clarabel_solve(self, prob: _Problem) -> tuple[str, np.ndarray | None, int, float] | None:
        """A direct re-solve at ``prob.x0``'s value: cvxpy's (status, U, iterations, solve time) from Clarabel itself.

        Only ``b`` is updated, except at the first re-solve of a Clarabel object since its set-up:
        then ``P``, ``q``, ``A`` and ``b`` are, as cvxpy's update does (an update scales the data in
        one pass, the set-up iteratively, so the two differ in the last bits). None where
        ``prob`` has no direct data or no Clarabel object (before its first solve, after
        ``forget_history``), or Clarabel reports an error (cvxpy raises then, and ``Problem.solve``
        gives its message).
        """
        data, solver = prob.direct, self._clarabel(prob)
        if data is None or solver is None:
            return None
        b = data.rhs_at(np.asarray(prob.x0.value, dtype=float))
        if solver is prob.direct_updated:
            solver.update(b=b)
        else:
            solver.update(P=data.P, q=data.q, A=data.A, b=b)
            prob.direct_updated = solver
        answer = solver.solve()
        status = self._clarabel_status.get(str(answer.status), "solver_error")
        if status == "solver_error":
            return None
        U = data.controls_of(answer.x) if status in ("optimal", "optimal_inaccurate") else None
        return status, U, int(answer.iterations), float(answer.solve_time)

    def _check_direct(self, prob: _Problem) -> None:
        """Look for ``prob``'s direct data after an optimal ``Problem.solve``; keep them if they re-solve it exactly.

        Called only with direct re-solves on (``self._direct``).

        The check solves the same state once more with ``Problem.solve`` (a full update) and then
        directly (``b`` alone): the same status, iterations and controls to the bit, or ``prob``
        stays on ``Problem.solve``.
        """
        prob.direct_checked = True
        solver = self._clarabel(prob)
        if solver is None or not solver.is_data_update_allowed():
            return
        data = _direct_data(prob.problem, prob.x0, prob.U, "CLARABEL")
        if data is None:
            self.logger.debug(
                "%s: no direct re-solve for the problem of offset %d", self.name, prob.layout.start_sample
            )
            return
        try:
            status, U, iterations, _ = self._solve_through_cvxpy(prob, "CLARABEL")
        except self._cp.error.SolverError:  # pragma: no cover - it has just solved this state: keep Problem.solve
            return
        prob.direct = data
        again = self._clarabel_solve(prob)
        if (
            again is None
            or again[0] != status
            or again[2] != iterations
            or U is None
            or not np.array_equal(again[1], U)
        ):
            prob.direct = None
            self.logger.debug(
                "%s: the %s problem of offset %d re-solves through Problem.solve (a direct re-solve is not exact)",
                self.name,
                "soft" if prob.soft else "hard",
                prob.layout.start_sample,
            )

    def _attempt(self, x0: np.ndarray, i: int, soft: bool, stats: dict[str, Any]) -> tuple[np.ndarray | None, Status]:
        """The hard (or soft) problem with ``qp_solver``, then with ``retry_qp_solver`` unless certified infeasible."""
        prefix = "soft_" if soft else ""
        prob = self._get(i, soft)
        prob.x0.value = x0
        U, status, raw = self._run(prob, self.qp_solver, stats)
        stats[prefix + "cvx_status"] = raw
        # A certified infeasibility is not retried; an inaccurate one ("infeasible_inaccurate") is.
        if U is not None or raw == "infeasible" or self.retry_qp_solver is None:
            return U, status
        retry = self._get(i, soft, self.retry_qp_solver)
        retry.x0.value = x0
        U, status, raw = self._run(retry, self.retry_qp_solver, stats)
        stats[prefix + "retry_cvx_status"] = raw
        stats[prefix + "retry_qp_solver"] = self.retry_qp_solver
        return U, status

    def _controls(self, x0: np.ndarray, i: int) -> tuple[np.ndarray | None, Status, dict[str, Any]]:
        """The hard problem, else (with hard constraint rows) the soft re-solve; ``violation`` left at 0.0."""
        stats = solver_stats()
        U, status = self._attempt(x0, i, False, stats)
        if U is not None:
            return U, status, stats
        if not self._has_hard_rows:
            return None, status, stats
        stats["hard_status"] = status.value
        U, sstatus = self._attempt(x0, i, True, stats)
        if U is None:
            return None, sstatus, stats
        return U, Status.SOFT_FALLBACK, stats

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        i = self.ocp.phase_sample(start_sample)
        U, status, stats = self._controls(x0, i)
        stats["qp_solver"] = self.qp_solver
        if U is None:
            sol = safe_solution(self, x0, i, status, "the solve failed", stats, t0)
            if self._has_soft_rows:
                sol.stats["soft_violation"] = plan_violations(self.ocp, sol.x, sol.u, i, self.parameter_values)[1]
            return sol
        X, cost = self.ocp.plan_cost(x0, U, i, self.parameter_values)  # priced once, its violation from it
        self._violations(stats, X, U, i)
        return Solution(X, U, cost, status, time.perf_counter() - t0, stats=stats, start_sample=i)

    def _violations(self, stats: dict[str, Any], X: np.ndarray, U: np.ndarray, i: int) -> None:
        """``stats["violation"]``: the plan's worst hard-row violation; ``soft_violation``: its worst soft one.

        ``soft_violation`` only for a problem with declared soft rows.
        """
        if not self._has_soft_rows:
            stats["violation"] = plan_violation(self.ocp, X, U, i, self.parameter_values)
            return
        stats["violation"], stats["soft_violation"] = plan_violations(self.ocp, X, U, i, self.parameter_values)

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ControlPlan:
        """The controller's hot path: set the state parameter and re-solve, without pricing the plan.

        The hard problem, else (with hard constraint rows) the soft re-solve, each retried with
        ``retry_qp_solver`` where set. ``stats["violation"]`` is the plan's for a soft answer and,
        on a problem with declared soft rows, for every usable answer (with ``soft_violation``);
        0.0 otherwise. cvxpy warm starts its solver from the last solve of the same problem
        itself, so ``warm_start`` is not used. The controls are in the box and finite, or ``None``.
        """
        i = self.ocp.phase_sample(k)
        U, status, stats = self._controls(x, i)
        if U is not None and (status is Status.SOFT_FALLBACK or self._has_soft_rows):
            X, _ = self.ocp.plan_cost(x, U, i, self.parameter_values)  # what the caller must know of the rows
            self._violations(stats, X, U, i)
        return ControlPlan(U, status, stats)
