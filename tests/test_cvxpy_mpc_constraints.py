"""``cvxpy-mpc`` with mixed path rows, terminal rows and declared soft rows, against QPs written from the equations.

The model is the double integrator ``p' = v``, ``v' = u`` under forward Euler (``dt = 0.1``), in
phases of ``N = 10`` samples with the reset ``p -> p - 1`` (velocity kept), or time-invariant.
Each reference is a plain cvxpy problem solved by Clarabel, written step by step from the
equations and the horizon rule as ``ocp_toolbox/model/layout.py`` states it (the path rows of
the states alone on ``x_{j+1}``, the rows that involve the control on ``(x_j, u_j)``, the terminal
rows wherever the terminal cost is charged, before the reset; soft rows priced
``l1 s + l2 s^2`` per place): it reads nothing of the backend or of the toolbox's tables.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.solution import plan_violations

cp = pytest.importorskip("cvxpy")

# ---------------------------------------------------------------------- tolerances
# At its default eps (1e-9) the backend's objective is within ~1e-9 of the optimum, which leaves up to ~1e-5 on the
# controls along the flattest directions here (control weight 0.1 dt); the plans are compared at a tighter eps.
BACKEND_EPS = 1e-11  # the backend's eps where plans are compared: the plan within ~1e-8 of the optimum
REF_EPS = 1e-12  # Clarabel's gap and feasibility tolerances in the references
PLAN_TOL = 1e-6  # two interior-point solves of one QP at those tolerances (~1e-8 apart), with a wide margin
COST_TOL = 1e-6  # the plan's cost against the reference's optimal objective (what the brief of soft rows asks)
FEAS_TOL = 1e-7  # a row met by an interior-point answer, re-simulated from its controls: ~1e-9
FALLBACK_EPS = 1e-9  # the default eps for the soft re-solve, whose relative gap is already eps / soft_penalty
LEAST_VIOLATION = 1e-6  # the fallback's exact L1 penalty reaches the least possible violation to the solver's gap

# ---------------------------------------------------------------------- the model, by hand
DT, N, BOX, STEP = 0.1, 10, 2.0, 1.0
A_STEP = np.array([[1.0, DT], [0.0, 1.0]])  # forward Euler of p' = v, v' = u
B_STEP = np.array([0.0, DT])
RESET_SHIFT = np.array([STEP, 0.0])  # at a phase end inside the horizon: p -> p - STEP, v kept
TARGET = 1.0  # the costs pull p to TARGET: running (p - 1)^2 + 0.1 v^2 + 0.1 u^2, terminal 5 ((p - 1)^2 + v^2)


@dataclass(frozen=True)
class Row:
    """One constraint row of a reference: ``lb <= f(x, u, q) <= ub`` (``u`` is ``None`` for terminal rows)."""

    kind: str  # "state" (on x_{j+1}), "mixed" (on (x_j, u_j)) or "terminal" (where the terminal cost falls)
    f: Callable[..., Any]
    lb: float = -np.inf
    ub: float = np.inf
    prices: tuple[float, float] | None = None  # (l1, l2) of a soft row; None: hard


def make_ocp(
    *,
    time_invariant: bool = False,
    box: float = BOX,
    path: list[tuple[Callable[..., Any], float, float]] | None = None,
    path_soft: dict[int, tuple[float, float]] | None = None,
    terminal: list[tuple[Callable[..., Any], float, float]] | None = None,
    terminal_soft: dict[int, tuple[float, float]] | None = None,
    table: np.ndarray | None = None,
) -> ot.OCP:
    """The double integrator with rows ``(f(x, u, q), lb, ub)`` (terminal rows ``f(x, None, q)``), parameters ``q``."""
    x, u, q = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("q", 2)
    kw: dict[str, Any] = {}
    if path:
        kw["path_constraints"] = ca.vertcat(*(f(x, u, q) for f, _, _ in path))
        kw["path_bounds"] = ([lo for _, lo, _ in path], [hi for _, _, hi in path])
        kw["path_soft"] = path_soft
    if terminal:
        kw["terminal_constraints"] = ca.vertcat(*(f(x, None, q) for f, _, _ in terminal))
        kw["terminal_bounds"] = ([lo for _, lo, _ in terminal], [hi for _, _, hi in terminal])
        kw["terminal_soft"] = terminal_soft
    if table is None:
        table = np.zeros(2) if time_invariant else np.zeros((N + 1, 2))
    time = {"phase_duration": None, "horizon": N * DT} if time_invariant else {"phase_duration": N * DT}
    if not time_invariant:
        kw["reset"] = ca.vertcat(x[0] - STEP, x[1])
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u),
        discretization="euler",  # the reference writes Euler's step (A_STEP, B_STEP)
        dt=DT,
        **time,
        running_cost=(x[0] - TARGET) ** 2 + 0.1 * x[1] ** 2 + 0.1 * u**2,
        terminal_cost=5 * ((x[0] - TARGET) ** 2 + x[1] ** 2),
        parameters=q,
        parameter_values=table,
        control_bounds=([-box], [box]),
        initial_state=[0.0, 0.0],
        **kw,
    )


def ocp_rows(rows: list[Row], **kw: Any) -> ot.OCP:
    """The OCP of the reference rows ``rows`` (the same expressions, bounds and prices)."""
    path = [r for r in rows if r.kind != "terminal"]
    term = [r for r in rows if r.kind == "terminal"]
    return make_ocp(
        path=[(r.f, r.lb, r.ub) for r in path] or None,
        path_soft={i: r.prices for i, r in enumerate(path) if r.prices} or None,
        terminal=[(r.f, r.lb, r.ub) for r in term] or None,
        terminal_soft={i: r.prices for i, r in enumerate(term) if r.prices} or None,
        **kw,
    )


@dataclass
class Reference:
    u: np.ndarray
    x: np.ndarray
    cost: float
    largest_slack: float


def reference(
    x0: Any,
    start: int,
    H: int,
    rows: list[Row],
    *,
    time_invariant: bool = False,
    table: np.ndarray | None = None,
    box: float = BOX,
) -> Reference:
    """The plan of ``H`` steps from ``x0`` at phase sample ``start``, as a cvxpy QP written from the equations.

    Step ``j`` has the phase sample ``k = (start + j) % N`` (its parameter row; always row 0 without
    phases). It charges ``dt`` times the running cost at ``(x_j, u_j)`` and imposes the mixed rows
    there; it ends a phase where ``k = N - 1``: the terminal cost and terminal rows on the state it
    reaches (row ``N``), then the reset unless it is the last step. The state rows hold on
    ``x_{j+1}`` with its own row (``0`` after a reset, ``N`` at a phase end without one, else
    ``k + 1``). Unless the last step ended a phase, the terminal cost and rows fall on ``x_H`` too.
    """
    table = (np.zeros((1, 2)) if time_invariant else np.zeros((N + 1, 2))) if table is None else np.atleast_2d(table)
    X, U = cp.Variable((H + 1, 2)), cp.Variable(H)
    constraints = [X[0] == np.asarray(x0, dtype=float), cp.abs(U) <= box]
    cost: Any = 0.0
    slacks = []

    def impose(row: Row, value: Any) -> None:
        nonlocal cost
        s = 0.0
        if row.prices is not None:
            s = cp.Variable(nonneg=True)
            slacks.append(s)
            cost = cost + row.prices[0] * s + row.prices[1] * cp.square(s)
        if np.isfinite(row.lb):
            constraints.append(value >= row.lb - s)
        if np.isfinite(row.ub):
            constraints.append(value <= row.ub + s)

    def charge_terminal(x: Any, q: np.ndarray) -> None:
        nonlocal cost
        cost = cost + 5 * (cp.square(x[0] - TARGET) + cp.square(x[1]))
        for row in rows:
            if row.kind == "terminal":
                impose(row, row.f(x, None, q))

    ends_last = False
    for j in range(H):
        k = 0 if time_invariant else (start + j) % N
        q = table[k]
        cost = cost + DT * (cp.square(X[j, 0] - TARGET) + 0.1 * cp.square(X[j, 1]) + 0.1 * cp.square(U[j]))
        for row in rows:
            if row.kind == "mixed":
                impose(row, row.f(X[j], U[j], q))
        y = A_STEP @ X[j] + B_STEP * U[j]
        ends = not time_invariant and k == N - 1
        if ends:
            charge_terminal(y, table[N])
        if ends and j < H - 1:
            constraints.append(X[j + 1] == y - RESET_SHIFT)
            next_row = 0
        else:
            constraints.append(X[j + 1] == y)
            next_row = 0 if time_invariant else k + 1
        for row in rows:
            if row.kind == "state":
                impose(row, row.f(X[j + 1], None, table[next_row]))
        ends_last = ends
    if not ends_last:
        charge_terminal(X[H], table[0 if time_invariant else (start + H - 1) % N + 1])
    problem = cp.Problem(cp.Minimize(cost), constraints)
    problem.solve(solver="CLARABEL", tol_gap_abs=REF_EPS, tol_gap_rel=REF_EPS, tol_feas=REF_EPS)
    assert problem.status == "optimal", problem.status
    largest = max((float(s.value) for s in slacks), default=0.0)
    return Reference(np.asarray(U.value).reshape(H, 1), np.asarray(X.value), float(problem.value), largest)


def solver_for(ocp: ot.OCP, **options: Any) -> ot.Solver:
    """The backend on ``ocp`` at ``BACKEND_EPS`` unless ``options`` say otherwise; a cvxpy warning fails the test."""
    options = {"eps": BACKEND_EPS, **options}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a cvxpy warning ("Solution may be inaccurate", ...) fails the test
        return ot.make_solver("cvxpy-mpc", ocp, **options)


def solve(solver: ot.Solver, x0: Any, start: int) -> ot.Solution:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return solver.solve(np.asarray(x0, dtype=float), start)


def phase_end_state(ocp: ot.OCP, sol: ot.Solution, j: int) -> np.ndarray:
    """The state step ``j`` of a plan reaches, before any reset (the model's own step)."""
    return np.array(ocp.step(sol.x[j], sol.u[j], ocp.parameter_values[0])).ravel()


# Rows as the tests use them (cvxpy and CasADi expressions alike).
def velocity_cap(x: Any, u: Any, q: Any) -> Any:
    return x[1] + 0.5 * u


def position(x: Any, u: Any, q: Any) -> Any:
    return x[0]


def velocity(x: Any, u: Any, q: Any) -> Any:
    return x[1]


# (time-invariant, start sample, horizon): a horizon without phases, and one crossing a phase end and its reset.
HORIZONS = {"time-invariant": (True, 0, N), "across a reset": (False, 6, N)}


# ---------------------------------------------------------------------- (a) a mixed row that binds
@pytest.mark.parametrize("case", list(HORIZONS))
def test_a_mixed_row_binds_on_every_pair(case: str) -> None:
    time_invariant, start, H = HORIZONS[case]
    rows = [Row("mixed", velocity_cap, ub=0.4)]
    ocp = ocp_rows(rows, time_invariant=time_invariant)
    assert ocp.path_rows.mixed.all()
    x0 = [0.0, 0.3]
    sol = solve(solver_for(ocp, horizon=H), x0, start)
    ref = reference(x0, start, H, rows, time_invariant=time_invariant)
    assert sol.status is ot.Status.SOLVED, sol.stats
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    np.testing.assert_allclose(sol.x, ref.x, atol=PLAN_TOL)
    h = sol.x[:-1, 1] + 0.5 * sol.u[:, 0]  # on (x_j, u_j), j = 0..H-1
    assert h.max() <= 0.4 + FEAS_TOL and h.max() >= 0.4 - FEAS_TOL  # met everywhere, and binding
    assert sol.stats["violation"] <= FEAS_TOL and "soft_violation" not in sol.stats
    assert sol.cost == pytest.approx(ref.cost, abs=COST_TOL)


def test_mixed_and_state_rows_together() -> None:
    """A row of the states alone (on x_{j+1}) beside a mixed one (on (x_j, u_j)), across a reset."""
    rows = [Row("state", position, ub=0.3), Row("mixed", velocity_cap, ub=0.5)]
    ocp = ocp_rows(rows)
    sol = solve(solver_for(ocp), [0.2, 0.3], 4)
    ref = reference([0.2, 0.3], 4, N, rows)
    assert sol.status is ot.Status.SOLVED, sol.stats
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    assert sol.x[1:, 0].max() == pytest.approx(0.3, abs=FEAS_TOL)  # the state row binds on x_1..x_H
    assert (sol.x[:-1, 1] + 0.5 * sol.u[:, 0]).max() <= 0.5 + FEAS_TOL


# ---------------------------------------------------------------------- (b) a terminal set reached exactly
@pytest.mark.parametrize("start, H", [(5, N), (3, 25)])  # one phase end inside the horizon, and two
def test_arrive_at_rest_at_every_phase_end_and_at_the_horizons_end(start: int, H: int) -> None:
    rows = [Row("terminal", velocity, lb=0.0, ub=0.0)]
    ocp = ocp_rows(rows)
    x0 = [0.5, 0.5]
    sol = solve(solver_for(ocp, horizon=H), x0, start)
    ref = reference(x0, start, H, rows)
    assert sol.status is ot.Status.SOLVED, sol.stats
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    ends = [j for j in range(H) if (start + j) % N == N - 1]  # the steps that end a phase
    assert len(ends) == (1 if H == N else 2) and ends[-1] < H - 1
    for j in ends:
        y = phase_end_state(ocp, sol, j)
        assert abs(y[1]) <= FEAS_TOL  # at rest at the phase end, before the reset ...
        assert sol.x[j + 1, 0] == pytest.approx(y[0] - STEP, abs=1e-12)  # ... which then moves the frame
    assert abs(sol.x[H, 1]) <= FEAS_TOL  # and at rest at the horizon's end
    assert sol.stats["violation"] <= FEAS_TOL
    free = reference(x0, start, H, [])  # without the rows the plan would not stop there
    assert max(abs(free.x[H, 1]), *(abs(free.x[j + 1, 1]) for j in ends)) > 0.05


def test_a_terminal_box_reached_at_the_horizons_end_without_phases() -> None:
    rows = [Row("terminal", position, lb=0.0, ub=0.4), Row("terminal", velocity, lb=0.0, ub=0.0)]
    ocp = ocp_rows(rows, time_invariant=True)
    sol = solve(solver_for(ocp), [0.0, 0.0], 0)
    ref = reference([0.0, 0.0], 0, N, rows, time_invariant=True)
    assert sol.status is ot.Status.SOLVED, sol.stats
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    assert sol.x[N, 0] == pytest.approx(0.4, abs=FEAS_TOL) and abs(sol.x[N, 1]) <= FEAS_TOL


def test_a_terminal_row_when_the_horizon_ends_on_the_phase_end() -> None:
    """From sample 0 the last step ends the phase: the rows fall once there (no reset follows)."""
    rows = [Row("terminal", velocity, lb=0.0, ub=0.0), Row("terminal", position, ub=0.3)]
    ocp = ocp_rows(rows)
    sol = solve(solver_for(ocp), [0.0, 0.0], 0)
    ref = reference([0.0, 0.0], 0, N, rows)
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    assert sol.x[N, 0] == pytest.approx(0.3, abs=FEAS_TOL) and abs(sol.x[N, 1]) <= FEAS_TOL


# ---------------------------------------------------------------------- (c) declared soft rows, violated
SOFT_CASES = {
    "state row": [Row("state", position, ub=0.1, prices=(2.0, 50.0)), Row("state", velocity, ub=0.9)],
    "mixed row": [Row("mixed", velocity_cap, ub=0.2, prices=(1.0, 20.0)), Row("state", position, ub=2.0)],
    "terminal row (L1 only)": [Row("terminal", position, ub=0.1, prices=(0.5, 0.0))],
}


@pytest.mark.parametrize("case", list(SOFT_CASES))
def test_a_declared_soft_row_is_priced_as_declared(case: str) -> None:
    rows = SOFT_CASES[case]
    ocp = ocp_rows(rows)
    start, x0 = 6, [0.1, 0.2]
    sol = solve(solver_for(ocp), x0, start)
    ref = reference(x0, start, N, rows)
    assert sol.status is ot.Status.SOLVED, sol.stats  # the prices are part of the problem: no fallback
    np.testing.assert_allclose(sol.u, ref.u, atol=PLAN_TOL)
    assert sol.cost == pytest.approx(ref.cost, abs=COST_TOL)
    assert sol.cost == ocp.plan_cost(x0, sol.u, start)[1]
    assert ref.largest_slack > 1e-2  # the optimum violates the row ...
    assert sol.stats["soft_violation"] == pytest.approx(ref.largest_slack, abs=PLAN_TOL)  # ... by the slack's size
    assert sol.stats["violation"] <= FEAS_TOL  # the hard rows hold


def test_soft_rows_in_the_controller_plan() -> None:
    rows = SOFT_CASES["mixed row"]
    solver = solver_for(ocp_rows(rows))
    plan = solver.control_plan(np.array([0.1, 0.2]), 6)
    ref = reference([0.1, 0.2], 6, N, rows)
    np.testing.assert_allclose(plan.u, ref.u, atol=PLAN_TOL)
    assert plan.stats["soft_violation"] == pytest.approx(ref.largest_slack, abs=PLAN_TOL)


# ---------------------------------------------------------------------- (d) the fallback with hard new rows
def test_an_infeasible_hard_mixed_row_falls_back_to_the_soft_problem() -> None:
    # From v = 1 with |u| <= 1, v + 0.5 u >= 0.5 at (x_0, u_0): the row v + 0.5 u <= 0.4 cannot hold there.
    rows = [Row("mixed", velocity_cap, ub=0.4), Row("state", position, ub=0.05, prices=(1.0, 1.0))]
    ocp = ocp_rows(rows, box=1.0)
    sol = solve(solver_for(ocp, eps=FALLBACK_EPS), [0.0, 1.0], 0)
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert sol.stats["hard_status"] == ot.Status.INFEASIBLE.value
    # The exact penalty reaches the least violation, 0.1 at the first pair (u_0 = -1 lets the rest hold).
    assert sol.stats["violation"] == pytest.approx(0.1, abs=LEAST_VIOLATION)
    assert sol.u[0, 0] == pytest.approx(-1.0, abs=LEAST_VIOLATION)
    hard, soft = plan_violations(ocp, sol.x, sol.u, 0)
    assert sol.stats["violation"] == hard and sol.stats["soft_violation"] == soft > 0


def test_an_unreachable_hard_terminal_row_falls_back_to_the_soft_problem() -> None:
    # From rest, ten steps of |u| <= 2 reach at most p = 0.9: p_H = 2 misses by 1.1 at best.
    rows = [Row("terminal", position, lb=2.0, ub=2.0)]
    ocp = ocp_rows(rows, time_invariant=True)
    solver = solver_for(ocp, eps=FALLBACK_EPS)
    sol = solve(solver, [0.0, 0.0], 0)
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert sol.stats["violation"] == pytest.approx(1.1, abs=LEAST_VIOLATION)
    np.testing.assert_allclose(sol.u[:-1], BOX, atol=LEAST_VIOLATION)  # u_{H-1} moves v_H only, not p_H
    ctrl = solver.controller()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl(np.zeros(2), 0)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    assert ctrl.last_plans[0].stats["violation"] == pytest.approx(1.1, abs=LEAST_VIOLATION)


# ---------------------------------------------------------------------- (e) the closed loop
def test_closed_loop_meets_the_mixed_row_and_applies_the_optimum() -> None:
    rows = [Row("mixed", velocity_cap, ub=0.4), Row("terminal", velocity, lb=0.0, ub=0.0)]
    ocp = ocp_rows(rows)
    ctrl = solver_for(ocp).controller()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traj = ot.simulate(ocp, ctrl, [0.0, 0.0], n_phases=2)
    assert traj.success[0] and all(ot.Status.from_code(c) is ot.Status.SOLVED for c in traj.status[0])
    h = traj.x[0, :-1, 1] + 0.5 * traj.u[0, :, 0]
    assert h.max() <= 0.4 + FEAS_TOL and h.max() >= 0.4 - FEAS_TOL
    for k in (0, 3, 9, 10, 14):  # the applied control is the first of the reference plan from the state reached
        ref = reference(traj.x[0, k], k % N, N, rows)
        assert traj.u[0, k, 0] == pytest.approx(ref.u[0, 0], abs=PLAN_TOL), k


# ---------------------------------------------------------------------- (f) rows that depend on the parameters
def capped(x: Any, u: Any, q: Any) -> Any:
    return x[1] + 0.5 * u - q[0]  # v + 0.5 u <= cap (q[0]), the cap per sample


def arrive_at(x: Any, u: Any, q: Any) -> Any:
    return x[1] - q[1]  # v = q[1] where the terminal rows fall


def scaled(x: Any, u: Any, q: Any) -> Any:
    return (1.0 + q[0]) * x[1] + 0.5 * u  # a Jacobian that moves with the parameters


def test_set_parameter_values_moves_the_offsets_without_recompiling() -> None:
    rows = [Row("mixed", capped, ub=0.0), Row("terminal", arrive_at, lb=0.0, ub=0.0)]
    first = np.column_stack([np.full(N + 1, 0.4), np.zeros(N + 1)])
    second = np.column_stack([np.linspace(0.3, 0.7, N + 1), np.linspace(-0.1, 0.1, N + 1)])
    ocp = ocp_rows(rows, table=first)
    solver = solver_for(ocp)
    ctrl = solver.controller()
    x0, start = np.array([0.1, 0.2]), 6
    before = solve(solver, x0, start)
    np.testing.assert_allclose(before.u, reference(x0, start, N, rows, table=first).u, atol=PLAN_TOL)
    built = solver.build_count
    solver.set_parameter_values(second)
    after = solve(solver, x0, start)
    assert solver.build_count == built  # new values of the compiled problems' parameters only
    ref = reference(x0, start, N, rows, table=second)
    np.testing.assert_allclose(after.u, ref.u, atol=PLAN_TOL)
    fresh = solve(solver_for(ocp_rows(rows, table=second)), x0, start)
    np.testing.assert_allclose(after.u, fresh.u, atol=PLAN_TOL)
    assert after.cost == pytest.approx(fresh.cost, abs=COST_TOL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u = ctrl(x0, start)  # a controller made before follows the new table
    assert u[0] == pytest.approx(ref.u[0, 0], abs=PLAN_TOL)


def below(x: Any, u: Any, q: Any) -> Any:
    return (1.0 + q[1]) * x[0]  # a terminal row whose Jacobian moves with the parameters


def test_set_parameter_values_with_a_moving_jacobian_rebuilds() -> None:
    rows = [Row("mixed", scaled, ub=0.4), Row("terminal", below, ub=0.3)]
    first = np.zeros((N + 1, 2))
    second = np.column_stack([np.linspace(0.0, 1.0, N + 1), np.linspace(0.5, 1.5, N + 1)])
    solver = solver_for(ocp_rows(rows, table=first))
    x0 = np.array([0.0, 0.2])
    solve(solver, x0, 3)
    built = solver.build_count
    solver.set_parameter_values(second)
    after = solve(solver, x0, 3)
    assert solver.build_count > built  # the constraint matrix changed: the problems were built again
    np.testing.assert_allclose(after.u, reference(x0, 3, N, rows, table=second).u, atol=PLAN_TOL)


def test_the_backend_takes_the_new_rows() -> None:
    at_rest = [Row("terminal", velocity, lb=0.0, ub=0.0)]
    for rows in ([Row("mixed", velocity_cap, ub=0.4)], at_rest, SOFT_CASES["state row"]):
        assert "cvxpy-mpc" in ot.available_solvers(ocp_rows(rows))
