"""What a solve returns: :class:`Solution`, its shared statistics, and the answers of a failed solve.

Every backend's :meth:`~ocp_toolbox.contract.solver.Solver.solve` returns a :class:`Solution`
whose ``stats`` hold the keys of :data:`STATS_KEYS`. Two rules hold for all of them, and live
here once: a success status comes with a finite plan and cost (:func:`check_finite` downgrades
any other), and a failed solve answers with the safe plan (:func:`safe_solution`: the
:func:`safe_control` held over the horizon, priced like any plan).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..errors import SolverOptionError
from ..model.pricing import row_violations
from ..model.problem import OCP
from .status import Status

__all__ = [
    "Solution",
    "STATS_KEYS",
    "solver_stats",
    "safe_control",
    "guessed_plan",
    "safe_solution",
    "plan_violation",
    "plan_violations",
    "check_finite",
    "Planner",
]


class Planner(Protocol):
    """What the safe plan is built from: the solver's problem, horizon and parameter table."""

    ocp: OCP
    horizon: int
    parameter_values: np.ndarray


#: The keys every backend's :attr:`Solution.stats` holds for a single start state, with their meaning.
#: Backend-specific keys (a soft re-solve's own figures, a retry's status, ...) sit beside them.
STATS_KEYS: dict[str, str] = {
    "iterations": "iterations of the underlying solver, over every solve this answer took (hard, soft, retry); "
    "0 where there is no iterative solver",
    "solver_status": "the underlying solver's own status of the solve whose answer is returned (the last one run), "
    "as a string; '' where there is no underlying solver",
    "solver_time": "seconds spent inside the underlying solver, over every solve this answer took",
    "violation": "largest violation of a hard constraint row (path or terminal) by the returned plan (0.0 without "
    "such rows)",
}


def solver_stats(
    iterations: int = 0, solver_status: str = "", solver_time: float = 0.0, violation: float = 0.0, **extra: Any
) -> dict[str, Any]:
    """A ``stats`` dict with the shared keys of :data:`STATS_KEYS` first, then ``extra``."""
    return {
        "iterations": int(iterations),
        "solver_status": str(solver_status),
        "solver_time": float(solver_time),
        "violation": float(violation),
        **extra,
    }


@dataclass
class Solution:
    """An open-loop plan.

    Attributes
    ----------
    x : ndarray, shape (H + 1, nx)
        Planned states (after the reset where a phase starts inside the horizon; the last
        one before any reset).
    u : ndarray, shape (H, nu)
        Planned controls.
    cost : float
        The OCP's cost of the plan (see :meth:`OCP.plan_cost`).
    status : Status
    solve_time : float
        Wall time of the solve in seconds.
    stats : dict
        The shared keys of :data:`STATS_KEYS` (``iterations``, ``solver_status``,
        ``solver_time``, ``violation``), then backend-specific figures; ``note`` says why a
        failed solve's plan is the safe plan.
    warm_start : object
        Opaque data a later solve can start from.
    start_sample : int
        Phase sample of ``x[0]``.
    parameter_values : ndarray or None
        The parameter table the plan was made and priced with (the solver's
        :attr:`~ocp_toolbox.Solver.parameter_values` at the solve, which
        :meth:`~ocp_toolbox.Solver.set_parameter_values` changes): re-price the plan with
        ``ocp.plan_cost(sol.x[0], sol.u, sol.start_sample, sol.parameter_values)``.

    For a batch of start states, ``x``, ``u`` and ``cost`` carry a leading batch axis,
    ``status`` is a tuple, ``success`` a boolean array and ``stats["per_start"]`` the list of
    each start's stats.
    """

    x: np.ndarray
    u: np.ndarray
    cost: Any
    status: Any
    solve_time: float
    stats: dict[str, Any] = field(default_factory=dict)
    warm_start: Any = None
    start_sample: int = 0
    parameter_values: np.ndarray | None = None

    @property
    def success(self) -> Any:
        """Whether the plan can be used (see :attr:`Status.success`)."""
        if isinstance(self.status, tuple):
            return np.array([s.success for s in self.status])
        return self.status.success


def check_finite(sol: Solution, solver: Planner | None = None, x0: np.ndarray | None = None) -> Solution:
    """Downgrade a single-start :class:`Solution` reporting success with a non-finite plan or cost.

    A usable status (see :attr:`Status.success`) promises a plan that can be applied and
    priced, so a NaN or inf in ``x``, ``u`` or ``cost`` turns it into
    ``Status.NUMERICAL_ERROR``, with ``stats["note"]`` saying why and
    ``stats["reported_status"]`` keeping the backend's own status. Given the ``solver`` and
    the start state ``x0``, a failed solution whose plan or cost is not finite gets the safe
    plan instead (see :func:`safe_solution`). Every solution that :meth:`Solver.solve` and
    :meth:`Solver.plan` return passes through here, so no backend has to repeat the check.

    Parameters
    ----------
    sol : Solution
        One start state's solution (modified in place).
    solver : Solver, optional
        The solver that made it (for the safe plan).
    x0 : ndarray, shape (nx,), optional
        The start state of the solve (for the safe plan).

    Returns
    -------
    Solution
        ``sol`` itself.
    """
    bad = [
        name
        for name, value in (("plan states", sol.x), ("plan controls", sol.u), ("cost", sol.cost))
        if not np.isfinite(np.asarray(value, dtype=float)).all()
    ]
    if not bad:
        return sol
    if sol.status.success:
        sol.stats["reported_status"] = sol.status.value
        sol.stats["note"] = f"the backend reported '{sol.status}' but its {' and '.join(bad)} are not finite"
        sol.status = Status.NUMERICAL_ERROR
    if solver is not None and x0 is not None:
        note = sol.stats.get("note", f"the backend's {' and '.join(bad)} are not finite")
        safe = safe_solution(solver, x0, sol.start_sample, sol.status, note, sol.stats)
        sol.x, sol.u, sol.cost, sol.stats, sol.warm_start = safe.x, safe.u, safe.cost, safe.stats, None
    return sol


def safe_control(ocp: OCP) -> np.ndarray:
    """The documented fallback control when a solver fails: zero projected onto the control box."""
    return np.clip(np.zeros(ocp.nu), ocp.u_lb, ocp.u_ub)


def guessed_plan(
    who: str, guess: Any, ocp: OCP, x0: np.ndarray, start_sample: int, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """A user's cold-start plan: ``guess(x0, start_sample) -> (X, U)``, checked and its controls clipped to the box.

    Returns ``X`` ``(H, nx)``, the states ``x_1..x_H``, and ``U`` ``(H, nu)``. A callable that
    returns anything else raises :class:`~ocp_toolbox.errors.SolverOptionError` naming ``who``
    and the shapes expected (the backends that take an ``initial_guess`` callable share it).
    """
    H = int(horizon)
    try:
        X, U = guess(x0, start_sample)
        X = np.asarray(X, dtype=float).reshape(H, ocp.nx)
        U = np.asarray(U, dtype=float).reshape(H, ocp.nu)
    except (TypeError, ValueError) as exc:
        raise SolverOptionError(
            f"{who}: initial_guess must return (X, U) of shapes ({H}, {ocp.nx}) and ({H}, {ocp.nu}): {exc}"
        ) from exc
    return X, np.clip(U, ocp.u_lb, ocp.u_ub)


def plan_violations(
    ocp: OCP, x: np.ndarray, u: np.ndarray, start_sample: int, parameter_values: Any = None
) -> tuple[float, float]:
    """Largest violation of a hard and of a soft constraint row by a plan (``x`` ``(H + 1, nx)``, ``u`` ``(H, nu)``).

    Path-constraint rows and terminal constraints wherever the horizon rule imposes them
    (:func:`~ocp_toolbox.model.pricing.row_violations`), each with its own parameter row; ``0.0``
    where there are no such rows; ``inf`` when the plan is not finite.
    """
    if not (ocp.path_rows.n or ocp.terminal_rows.n):
        return 0.0, 0.0
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float).reshape(-1, ocp.nu)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        return float("inf"), float("inf")
    table = ocp.check_parameter_values(parameter_values)
    if x.shape[0] < 2:
        return 0.0, 0.0
    layout = ocp.horizon_layout(start_sample, x.shape[0] - 1)
    path, terminal = row_violations(ocp, layout, x[None], u[None], table)
    worst = []
    for soft in (False, True):
        p_rows, t_rows = ocp.path_rows.soft == soft, ocp.terminal_rows.soft == soft
        worst.append(float(max(path[..., p_rows].max(initial=0.0), terminal[..., t_rows].max(initial=0.0))))
    return worst[0], worst[1]


def plan_violation(ocp: OCP, x: np.ndarray, u: np.ndarray, start_sample: int, parameter_values: Any = None) -> float:
    """Largest violation of a hard constraint row by a plan (see :func:`plan_violations`)."""
    return plan_violations(ocp, x, u, start_sample, parameter_values)[0]


def safe_solution(
    solver: Planner,
    x0: np.ndarray,
    start_sample: int,
    status: Status,
    why: str,
    stats: Mapping[str, Any] | None = None,
    t0: float | None = None,
) -> Solution:
    """The answer of a failed solve: the safe plan, the same kind in every backend.

    The plan holds :func:`safe_control` over the horizon; its states and cost are those of
    :meth:`OCP.plan_cost` (with the solver's parameter table), so they are finite wherever the
    model is; ``stats`` gets the shared keys of :data:`STATS_KEYS` (``violation`` that of the
    safe plan) and ``note`` saying why.

    Parameters
    ----------
    solver : Solver
    x0 : ndarray, shape (nx,)
    start_sample : int
    status : Status
        A non-success status (what went wrong).
    why : str
        The reason, for ``stats["note"]``.
    stats : mapping, optional
        The backend's figures of the failed attempt (kept, the shared keys filled in where missing).
    t0 : float, optional
        ``time.perf_counter()`` at the start of the solve, for ``solve_time``.
    """
    ocp = solver.ocp
    U = np.tile(safe_control(ocp), (solver.horizon, 1))
    X, cost = ocp.plan_cost(x0, U, start_sample, solver.parameter_values)
    out = solver_stats(**(stats or {}))
    out["violation"] = plan_violation(ocp, X, U, start_sample, solver.parameter_values)
    out["note"] = f"{why}; the plan holds the safe control (zero projected onto the box)"
    elapsed = 0.0 if t0 is None else time.perf_counter() - t0
    return Solution(X, U, cost, status, elapsed, out, None, int(start_sample))
