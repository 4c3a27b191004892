"""``osqp-mpc`` with mixed path rows, terminal rows and declared soft rows, against QPs written here from the equations.

Every reference is a cvxpy QP solved by Clarabel, written from the model's equations (the
double integrator ``p+ = p + dt v``, ``v+ = v + dt u``, a frame shift ``p -> p - shift`` at each
phase end) and from where each row is imposed, stated here once in :func:`reference`:

- a path row of the states alone on ``x_1..x_H`` with the parameter row of each state;
- a mixed path row (one that reads ``u``) on ``(x_j, u_j)``, ``j = 0..H-1``, with the row of the step;
- a terminal row wherever the terminal cost is charged: on the state reached at a phase end
  (before the shift) with row ``N``, and on ``x_H`` unless the last step ended a phase;
- a soft row may be violated by ``s >= 0`` at ``l1 s + l2 s^2`` per place, added to the cost.

Nothing here asks a backend or the core's tables for a number of the reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.solution import plan_violations

cp = pytest.importorskip("cvxpy")

# ---------------------------------------------------------------------- tolerances
PLAN_TOL = 1e-6  # a plan against the reference: OSQP (eps 1e-7, polished) and DAQP against Clarabel at 1e-10
UNPOLISHED_PLAN_TOL = 1e-5  # ProxQP, and OSQP through qpsolvers (eps 1e-7, no polishing): iterates stop short
COST_TOL = 1e-6  # Solution.cost against the reference's optimal objective (absolute; costs here are O(1))
SAME_COST = 1e-9  # Solution.cost against ocp.plan_cost of its controls: one number computed two ways (relative)
ROW_TOL = 1e-6  # a hard row met by a returned plan, and a binding row's value, to the QP solvers' tolerance
SAME_ANSWER = 1e-9  # set_parameter_values against a solver built on the new table: the same QP solved twice
FALLBACK_TOL = 1e-5  # the soft fallback's plan and violation against the relaxation written here (nearly an LP)
CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}  # the reference's own tolerances

QP_SOLVERS = ["osqp", "daqp"]
DT = 0.1
A = np.array([[1.0, DT], [0.0, 1.0]])  # Euler step of p' = v, v' = u
B = np.array([0.0, DT])

RowFun = Callable[..., Any]  # (x, u, p) -> h for a path row, (x, p) -> h for a terminal row; CasADi or cvxpy


@dataclass(frozen=True)
class Row:
    """One constraint row ``lb <= fun <= ub``; ``mixed``: it reads the control; ``soft``: its ``(l1, l2)``."""

    fun: RowFun
    lb: float = -np.inf
    ub: float = np.inf
    mixed: bool = False
    soft: tuple[float, float] | None = None


@dataclass(frozen=True)
class Spec:
    """A double integrator with rows: ``N`` samples a phase (``None``: time-invariant), horizon ``H`` samples.

    Running cost rate ``Q (p - target)^2 + Qv v^2 + R u^2``, terminal cost ``Qf ((p - target)^2 + v^2)``,
    box ``|u| <= box``, the shift ``p -> p - shift`` at phase ends. ``table``: the parameter table
    of the parameters ``p`` the rows read: ``(N + 1, np)`` by phase sample; time-invariant ``(1, np)``,
    or a trajectory ``(K, np)`` by global sample (its last row held past its end).
    """

    N: int | None = 10
    H: int = 15
    target: float = 1.0
    Q: float = 1.0
    Qv: float = 0.1
    R: float = 0.1
    Qf: float = 10.0
    box: float = 2.0
    shift: float = 1.0
    path: tuple[Row, ...] = ()
    terminal: tuple[Row, ...] = ()
    table: np.ndarray | None = None

    @property
    def n_params(self) -> int:
        """Number of parameters (the columns of ``table``)."""
        return 0 if self.table is None else np.atleast_2d(self.table).shape[1]


def build(spec: Spec, table: np.ndarray | None = None) -> ot.OCP:
    """The OCP of ``spec`` (with parameter table ``table``, default ``spec.table``)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    p = ca.SX.sym("p", spec.n_params)
    kw: dict[str, Any] = {}
    if spec.n_params:
        kw.update(parameters=p, parameter_values=spec.table if table is None else table)
    if spec.path:
        kw.update(
            path_constraints=ca.vertcat(*(r.fun(x, u, p) for r in spec.path)),
            path_bounds=([r.lb for r in spec.path], [r.ub for r in spec.path]),
            path_soft={i: r.soft for i, r in enumerate(spec.path) if r.soft},
        )
    if spec.terminal:
        kw.update(
            terminal_constraints=ca.vertcat(*(r.fun(x, p) for r in spec.terminal)),
            terminal_bounds=([r.lb for r in spec.terminal], [r.ub for r in spec.terminal]),
            terminal_soft={i: r.soft for i, r in enumerate(spec.terminal) if r.soft},
        )
    time = {"phase_duration": spec.N * DT} if spec.N else {"phase_duration": None, "horizon": spec.H * DT}
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u),
        discretization="euler",  # the reference writes Euler's step (A, B)
        dt=DT,
        **time,
        running_cost=spec.Q * (x[0] - spec.target) ** 2 + spec.Qv * x[1] ** 2 + spec.R * u**2,
        terminal_cost=spec.Qf * ((x[0] - spec.target) ** 2 + x[1] ** 2),
        control_bounds=([-spec.box], [spec.box]),
        reset=ca.vertcat(x[0] - spec.shift, x[1]) if spec.N else None,
        initial_state=[0.0, 0.0],
        **kw,
    )
    assert list(ocp.path_rows.mixed) == [r.mixed for r in spec.path]  # the spec says which rows read u
    return ocp


@dataclass
class Reference:
    """The reference optimum: plan, objective, and the largest slack of the soft rows (declared or relaxed)."""

    x: np.ndarray
    u: np.ndarray
    cost: float
    soft_slack: float
    relaxed_slack: float


def reference(
    spec: Spec,
    x0: np.ndarray,
    start: int = 0,
    table: np.ndarray | None = None,
    relax: tuple[float, float] | None = None,
) -> Reference:
    """The QP of ``spec`` from ``x0`` at phase sample ``start``, written from the equations and solved by Clarabel.

    ``relax = (penalty, quadratic)``: every hard row may be violated by ``t >= 0`` (one per row and
    place) at ``penalty t + quadratic / 2 t^2`` (the exact-penalty relaxation of the soft fallback).
    """
    N, H = spec.N, spec.H
    table = np.atleast_2d(spec.table if table is None else table) if spec.n_params else np.zeros((N + 1 if N else 1, 0))
    K = table.shape[0]

    def held(i: int) -> int:
        """A time-invariant problem's row of the state or step ``i`` of the horizon: its global sample, held."""
        return min(start + i, K - 1)

    X, U = cp.Variable((H + 1, 2)), cp.Variable(H)
    cons: list[Any] = [X[0] == x0, cp.abs(U) <= spec.box]
    cost: Any = 0.0
    soft_slacks: list[Any] = []
    relaxed: list[Any] = []

    def impose(row: Row, h: Any) -> None:
        nonlocal cost
        prices = row.soft if row.soft else relax
        if prices is None:
            if np.isfinite(row.lb):
                cons.append(h >= row.lb)
            if np.isfinite(row.ub):
                cons.append(h <= row.ub)
            return
        s = cp.Variable(nonneg=True)
        if np.isfinite(row.lb):
            cons.append(h >= row.lb - s)
        if np.isfinite(row.ub):
            cons.append(h <= row.ub + s)
        if row.soft:
            cost += row.soft[0] * s + row.soft[1] * cp.square(s)
            soft_slacks.append(s)
        else:
            cost += prices[0] * s + prices[1] / 2 * cp.square(s)
            relaxed.append(s)

    def terminal(y: Any, row: int) -> None:
        nonlocal cost
        cost += spec.Qf * (cp.square(y[0] - spec.target) + cp.square(y[1]))
        for r in spec.terminal:
            impose(r, r.fun(y, table[row]))

    for j in range(H):
        sample = (start + j) % N if N else held(j)  # the row of step j
        ends = bool(N) and sample == N - 1
        cost += DT * (
            spec.Q * cp.square(X[j, 0] - spec.target) + spec.Qv * cp.square(X[j, 1]) + spec.R * cp.square(U[j])
        )
        for r in spec.path:
            if r.mixed:  # on (x_j, u_j) with the step's row
                impose(r, r.fun(X[j], U[j], table[sample]))
        y = A @ X[j] + B * U[j]
        if ends:
            terminal(y, N)  # before the shift, with row N
        cons.append(X[j + 1] == (y - np.array([spec.shift, 0.0]) if ends and j < H - 1 else y))
        # x_{j+1}'s row: its phase sample (0 after a shift), N where the horizon ends on a phase end.
        state_row = held(j + 1) if not N else ((start + j + 1) % N if j < H - 1 else sample + 1)
        for r in spec.path:
            if not r.mixed:
                impose(r, r.fun(X[j + 1], None, table[state_row]))
    last = (start + H - 1) % N if N else 0
    if not (N and last == N - 1):
        terminal(X[H], last + 1 if N else held(H))
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, **CLARABEL)
    assert problem.status == cp.OPTIMAL, problem.status
    top = lambda slacks: max((float(s.value) for s in slacks), default=0.0)  # noqa: E731
    return Reference(X.value, U.value, float(problem.value), top(soft_slacks), top(relaxed))


# ---------------------------------------------------------------------- the rows of the tests
def wall(ub: float, soft: tuple[float, float] | None = None) -> Row:
    """``p <= ub``: a row of the states alone."""
    return Row(lambda x, u, p: x[0], ub=ub, soft=soft)


def speed_limit(ub: float, gain: float = 0.5, soft: tuple[float, float] | None = None) -> Row:
    """``v + gain u <= ub``: a mixed row (the velocity the control is heading for)."""
    return Row(lambda x, u, p: x[1] + gain * u, ub=ub, mixed=True, soft=soft)


AT_REST = Row(lambda x, p: x[1], lb=0.0, ub=0.0)  # terminal: v = 0
MIXED = Spec(path=(wall(1.2), speed_limit(0.4)))
TERMINAL = Spec(target=0.2, shift=0.5, box=5.0, terminal=(AT_REST, Row(lambda x, p: x[0], lb=0.5)))


def make(spec: Spec, qp_solver: str, **options: Any) -> tuple[ot.OCP, ot.Solver]:
    """The OCP of ``spec`` and an ``osqp-mpc`` solver of its horizon on ``qp_solver``."""
    ocp = build(spec)
    return ocp, ot.make_solver("osqp-mpc", ocp, horizon=spec.H, qp_solver=qp_solver, **options)


def check_against(
    sol: ot.Solution, ref: Reference, ocp: ot.OCP, start: int, table: Any = None, tol: float = PLAN_TOL
) -> None:
    """The plan (to ``tol``) and cost equal the reference's, the cost is the OCP's own of the plan, hard rows met."""
    np.testing.assert_allclose(sol.u[:, 0], ref.u, atol=tol)
    np.testing.assert_allclose(sol.x, ref.x, atol=tol)
    assert sol.cost == pytest.approx(ref.cost, abs=COST_TOL)
    X, cost = ocp.plan_cost(sol.x[0], sol.u, start, table)
    assert sol.cost == pytest.approx(cost, rel=SAME_COST)
    hard, soft = plan_violations(ocp, X, sol.u, start, table)
    assert hard <= ROW_TOL and sol.stats["violation"] == pytest.approx(hard, abs=ROW_TOL)
    if ocp.path_rows.any_soft or ocp.terminal_rows.any_soft:
        assert sol.stats["soft_violation"] == pytest.approx(soft, abs=ROW_TOL)


# ---------------------------------------------------------------------- (a) a mixed row that binds
@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
@pytest.mark.parametrize("time_invariant", [False, True], ids=["phased", "time-invariant"])
def test_mixed_row_binds_and_matches_the_reference(qp_solver: str, time_invariant: bool) -> None:
    spec = replace(MIXED, N=None, H=20) if time_invariant else MIXED
    ocp, mpc = make(spec, qp_solver)
    starts = [0] if time_invariant else [0, 3, 7]  # phased: horizons of 15 crossing a phase end at different steps
    for start in starts:
        x0 = np.array([0.0, 0.1])
        sol = mpc.solve(x0, start)
        assert sol.status is ot.Status.SOLVED, sol.stats
        check_against(sol, reference(spec, x0, start), ocp, start)
        h = sol.x[:-1, 1] + 0.5 * sol.u[:, 0]  # on every (x_j, u_j), x_0 included
        assert h.max() <= 0.4 + ROW_TOL
        assert h.max() >= 0.4 - ROW_TOL  # it binds
        assert sol.x[1:, 0].max() <= 1.2 + ROW_TOL


# ---------------------------------------------------------------------- (b) a terminal set reached exactly
@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
def test_terminal_rows_at_the_phase_end_before_the_reset_and_at_the_horizons_end(qp_solver: str) -> None:
    ocp, mpc = make(TERMINAL, qp_solver)
    start, x0 = 3, np.array([0.0, 0.0])
    sol = mpc.solve(x0, start)
    assert sol.status is ot.Status.SOLVED, sol.stats
    check_against(sol, reference(TERMINAL, x0, start), ocp, start)
    end = TERMINAL.N - 1 - start  # the step that ends the phase
    reached = A @ sol.x[end] + B * sol.u[end, 0]  # before the reset
    assert abs(reached[1]) <= ROW_TOL and reached[0] >= 0.5 - ROW_TOL
    assert reached[0] <= 0.5 + ROW_TOL  # binding: the running cost pulls towards 0.2
    np.testing.assert_allclose(sol.x[end + 1], reached - [0.5, 0.0], atol=ROW_TOL)  # the reset came after
    assert abs(sol.x[-1, 1]) <= ROW_TOL and sol.x[-1, 0] >= 0.5 - ROW_TOL  # at the horizon's end
    # A horizon that ends on the phase end imposes the rows there once.
    short = ot.make_solver("osqp-mpc", ocp, horizon=7, qp_solver=qp_solver).solve(x0, start)
    ref = reference(replace(TERMINAL, H=7), x0, start)
    check_against(short, ref, ocp, start)
    assert abs(short.x[-1, 1]) <= ROW_TOL and short.x[-1, 0] >= 0.5 - ROW_TOL


@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
def test_arrive_at_rest_time_invariant(qp_solver: str) -> None:
    spec = Spec(N=None, H=12, Qf=0.0, terminal=(AT_REST, Row(lambda x, p: x[0], lb=0.8, ub=0.9)))
    ocp, mpc = make(spec, qp_solver)
    x0 = np.array([0.0, 0.5])
    sol = mpc.solve(x0)
    assert sol.status is ot.Status.SOLVED
    check_against(sol, reference(spec, x0), ocp, 0)
    assert abs(sol.x[-1, 1]) <= ROW_TOL and 0.8 - ROW_TOL <= sol.x[-1, 0] <= 0.9 + ROW_TOL


# ---------------------------------------------------------------------- (c) declared soft rows the optimum violates
SOFT = {
    "state wall, l1 and l2": Spec(N=None, H=20, path=(wall(0.5, soft=(1.0, 10.0)),)),
    "mixed row, l1 only": Spec(path=(speed_limit(0.3, soft=(0.5, 0.0)), wall(1.2))),
    "terminal row, l2 only": Spec(target=0.0, terminal=(Row(lambda x, p: x[0], lb=0.6, ub=0.6, soft=(0.0, 20.0)),)),
    "soft and hard terminal": Spec(
        target=0.3, shift=0.3, terminal=(AT_REST, Row(lambda x, p: x[0], ub=0.15, soft=(1.0, 5.0)))
    ),
}


@pytest.mark.parametrize(
    ("qp_solver", "interface"), [("osqp", "direct"), ("daqp", "direct"), ("proxqp", "direct"), ("osqp", "qpsolvers")]
)
@pytest.mark.parametrize("case", list(SOFT))
def test_soft_row_priced_as_declared(case: str, qp_solver: str, interface: str) -> None:
    spec = SOFT[case]
    tol = PLAN_TOL if interface == "direct" and qp_solver != "proxqp" else UNPOLISHED_PLAN_TOL
    ocp, mpc = make(spec, qp_solver, interface=interface)
    for start in [0] if spec.N is None else [0, 4]:
        x0 = np.array([0.0, 0.1])
        ref = reference(spec, x0, start)
        assert ref.soft_slack > 1e-2  # the optimum violates the soft row
        sol = mpc.solve(x0, start)
        assert sol.status is ot.Status.SOLVED, sol.stats
        check_against(sol, ref, ocp, start, tol=tol)
        assert sol.stats["soft_violation"] == pytest.approx(ref.soft_slack, abs=tol)
        # The controller's plan is the same QP's.
        U, status, stats, _ = mpc.control_plan(x0, start)
        assert status is ot.Status.SOLVED and stats["soft_violation"] == pytest.approx(ref.soft_slack, abs=tol)
        np.testing.assert_allclose(U[:, 0], ref.u, atol=tol)


def test_soft_rows_alone_set_up_no_fallback_qp() -> None:
    spec = SOFT["state wall, l1 and l2"]
    _, mpc = make(spec, "daqp")
    mpc.prepare()
    assert mpc.build_count == 1  # one offset, its hard QP (slacks included); no hard row to relax


# ---------------------------------------------------------------------- (d) the hard-infeasible fallback
FALLBACK = {
    # v0 = 1 with |u| <= 0.5: v + 0.5 u >= 0.75 at j = 0, so the hard mixed row cannot be met there.
    "hard mixed row": (Spec(box=0.5, path=(speed_limit(0.4),)), np.array([0.0, 1.0])),
    # From v0 = 2 with |u| <= 1, five steps cannot bring v to rest; a declared soft wall beside it stays priced.
    "hard terminal row and a soft wall": (
        Spec(N=None, H=5, box=1.0, path=(wall(0.6, soft=(3.0, 1.0)),), terminal=(AT_REST,)),
        np.array([0.0, 2.0]),
    ),
}


@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
@pytest.mark.parametrize("case", list(FALLBACK))
def test_hard_infeasible_rows_give_the_soft_fallback(case: str, qp_solver: str) -> None:
    spec, x0 = FALLBACK[case]
    ocp, mpc = make(spec, qp_solver)
    sol = mpc.solve(x0)
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success, sol.stats
    assert (np.abs(sol.u) <= spec.box).all()
    hard, soft = plan_violations(ocp, sol.x, sol.u, 0)
    assert sol.stats["violation"] == pytest.approx(hard, abs=ROW_TOL) and hard > 0.1
    X, cost = ocp.plan_cost(x0, sol.u)
    assert sol.cost == pytest.approx(cost, rel=SAME_COST)
    opts = mpc.options
    ref = reference(spec, x0, relax=(opts.soft_penalty, opts.soft_quadratic))
    np.testing.assert_allclose(sol.u[:, 0], ref.u, atol=FALLBACK_TOL)
    assert hard == pytest.approx(ref.relaxed_slack, abs=FALLBACK_TOL)
    if ocp.path_rows.any_soft:
        assert sol.stats["soft_violation"] == pytest.approx(soft, abs=ROW_TOL)
        assert soft == pytest.approx(ref.soft_slack, abs=FALLBACK_TOL) and soft > 0.1
    ctrl = mpc.controller()
    u = ctrl(x0, 0)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    np.testing.assert_allclose(u, sol.u[0], atol=FALLBACK_TOL)


# ---------------------------------------------------------------------- (e) the closed loop
@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
def test_closed_loop_meets_the_mixed_and_terminal_rows(qp_solver: str) -> None:
    spec = replace(MIXED, terminal=(AT_REST,))
    ocp, mpc = make(spec, qp_solver)
    mpc.prepare()
    assert mpc.build_count == 2 * spec.N  # per phase offset the hard QP and its fallback QP
    x0 = np.array([0.0, 0.1])
    traj = ot.simulate(ocp, mpc.controller(), x0, n_phases=3)
    assert traj.success[0] and mpc.build_count == 2 * spec.N  # the loop sets nothing up
    assert traj.statuses() == {str(ot.Status.SOLVED): traj.n_samples}
    x, u = traj.x[0], traj.u[0, :, 0]
    h = x[:-1, 1] + 0.5 * u
    assert h.max() <= 0.4 + ROW_TOL and h.max() >= 0.4 - ROW_TOL
    assert x[1:, 0].max() <= 1.2 + ROW_TOL
    np.testing.assert_allclose(traj.phase_end[0, :, 1], 0.0, atol=ROW_TOL)  # at rest at every phase end
    for k in (0, 4, 9, 13, 22):  # the applied control is the first of the reference plan from the visited state
        np.testing.assert_allclose(u[k], reference(spec, x[k], k % spec.N).u[0], atol=PLAN_TOL, err_msg=f"k={k}")


# ---------------------------------------------------------------------- (f) rows that read the parameters
def vmax_row(x: Any, u: Any, p: Any) -> Any:
    """``v + 0.5 u - p[0] <= 0``: a mixed row whose bound is the parameter of the step."""
    return x[1] + 0.5 * u - p[0]


def goal_row(x: Any, p: Any) -> Any:
    """``p - p[1] <= 0`` where the terminal cost is charged: a limit that moves with the table."""
    return x[0] - p[1]


def gain_row(x: Any, u: Any, p: Any) -> Any:
    """``v + p[0] u <= 0.4``: a mixed row whose Jacobian is a parameter (the QP matrices change with it)."""
    return x[1] + p[0] * u


def _table(N: int, vmax: float, goal: float) -> np.ndarray:
    """A phased table ``(N + 1, 2)``: speed limit ``vmax + 0.02 i``, position limit ``goal + 0.01 i`` in row ``i``."""
    rows = np.arange(N + 1)
    return np.column_stack([vmax + 0.02 * rows, goal + 0.01 * rows])


PARAMETRIC = {
    "phased offsets": (
        Spec(
            shift=0.3,
            path=(Row(vmax_row, ub=0.0, mixed=True),),
            terminal=(Row(goal_row, ub=0.0),),
            table=_table(10, 0.3, 0.0),
        ),
        _table(10, 0.2, 0.02),
    ),
    "time-invariant offsets": (
        Spec(
            N=None,
            H=20,
            path=(Row(vmax_row, ub=0.0, mixed=True),),
            terminal=(Row(goal_row, ub=0.0),),
            table=np.array([[0.3, 0.7]]),
        ),
        np.array([[0.4, 0.5]]),
    ),
    "phased jacobian": (
        Spec(path=(Row(gain_row, ub=0.4, mixed=True),), table=np.full((11, 1), 0.5)),
        np.linspace(0.3, 1.0, 11)[:, None],
    ),
}


@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
@pytest.mark.parametrize("case", list(PARAMETRIC))
def test_set_parameter_values_moves_the_rows(case: str, qp_solver: str) -> None:
    spec, new = PARAMETRIC[case]
    ocp, mpc = make(spec, qp_solver)
    mpc.prepare()
    rebuilt = ot.make_solver("osqp-mpc", build(spec, new), horizon=spec.H, qp_solver=qp_solver)
    mpc.set_parameter_values(new)
    x0 = np.array([0.0, 0.1])
    for start in [0] if spec.N is None else [0, 3, 8]:
        sol, other = mpc.solve(x0, start), rebuilt.solve(x0, start)
        assert sol.status is other.status is ot.Status.SOLVED, (sol.stats, other.stats)
        ref = reference(spec, x0, start, table=new)
        check_against(sol, ref, ocp, start, new)
        np.testing.assert_allclose(sol.u, other.u, atol=SAME_ANSWER)
        assert sol.cost == pytest.approx(other.cost, rel=SAME_ANSWER)
        old = reference(spec, x0, start)
        assert np.abs(old.u - ref.u).max() > 1e-3  # the table matters


@pytest.mark.parametrize("qp_solver", QP_SOLVERS)
def test_a_parameter_trajectory_moves_the_mixed_rows_with_the_start(qp_solver: str) -> None:
    """A time-invariant problem whose speed limit is given per global sample (25 rows, the last one held)."""
    K = 25
    spec = Spec(
        N=None,
        H=10,
        path=(Row(vmax_row, ub=0.0, mixed=True),),
        terminal=(Row(goal_row, ub=0.0),),
        table=np.column_stack([0.5 - 0.015 * np.arange(K), np.full(K, 0.25)]),
    )
    ocp, mpc = make(spec, qp_solver)
    x0 = np.array([0.0, 0.1])
    for start in (0, 7, 20, 40):
        sol = mpc.solve(x0, start)
        assert sol.status is ot.Status.SOLVED, sol.stats
        ref = reference(spec, x0, start)
        check_against(sol, ref, ocp, start)
        U, status, _, _ = mpc.control_plan(x0, start)
        assert status is ot.Status.SOLVED
        np.testing.assert_allclose(U[:, 0], ref.u, atol=PLAN_TOL)


# ---------------------------------------------------------------------- what it still refuses
def test_nonlinear_rows_go_through_sqp_and_are_met() -> None:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    base = dict(
        states=x, controls=u, dynamics=ca.vertcat(x[1], u), dt=DT, phase_duration=1.0, running_cost=ca.sumsqr(x) + u**2
    )
    x0 = np.array([1.0, 0.5])
    mixed = ot.OCP(**base, path_constraints=x[1] * u, path_bounds=([-0.2], [0.2]), initial_state=x0)
    terminal = ot.OCP(**base, terminal_constraints=x[0] ** 2, terminal_bounds=([0.0], [0.25]), initial_state=x0)
    for ocp in (mixed, terminal):
        solver = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
        assert solver.nonlinear
        sol = solver.solve(x0)
        assert sol.status is ot.Status.SOLVED and sol.stats["violation"] <= 1e-6
    assert (np.abs(sol.x[-1, 0]) <= 0.5 + 1e-6).all()
