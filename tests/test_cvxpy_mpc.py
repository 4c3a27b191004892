"""``cvxpy-mpc`` against ``osqp-mpc`` (and ``ipopt-ms``) on every problem ``osqp-mpc`` takes, without cvxpy warnings."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import COMPARATOR_COST, COMPARATOR_U0, QP_TOL

import ocp_toolbox as ot
from problems import lipm, point_mass

pytest.importorskip("cvxpy")

CVXPY_EPS = 1e-9  # cvxpy-mpc's default eps: its solvers meet the control box to that
WALL_REACHED = 1e-5  # the plan runs into the wall: its largest position is the wall's to the solver's tolerance


def with_velocity(ocp: ot.OCP, sample: int, v: float | None = None, dv: float = 0.0) -> np.ndarray:
    """The reference state at phase sample ``sample``, its velocities set to ``v`` or shifted by ``dv``."""
    x = ocp.parameter(sample).copy()
    x[2:] = x[2:] + dv if v is None else v
    return x


def lipm_starts(ocp: ot.OCP) -> list[tuple[np.ndarray, int]]:
    on_orbit = [(with_velocity(ocp, st, dv=dv), st) for st, dv in ((0, 0.05), (12, 0.1), (30, -0.05), (20, -0.2))]
    return on_orbit + [(x, 0) for x in ocp.sample_initial_states(3, rng=7)]


def vmin_starts(ocp: ot.OCP) -> list[tuple[np.ndarray, int]]:
    # Starts from which v >= 1 can be met (checked below by osqp-mpc's hard solve).
    return [(with_velocity(ocp, 0, v=v), 0) for v in (1.468, 1.568, 1.668)] + [
        (with_velocity(ocp, st, dv=dv), st) for st, dv in ((12, 0.1), (25, 0.05))
    ]


def wall_starts(ocp: ot.OCP) -> list[tuple[np.ndarray, int]]:
    return [(ocp.initial_state, 0), *((x, 0) for x in ocp.sample_initial_states(4, rng=3)), (ocp.initial_state, 25)]


PROBLEMS = {
    "lipm": (lambda: lipm.walking_ocp(), 60, lipm_starts),
    "lipm-v_min": (lambda: lipm.walking_ocp(v_min=1.0), 60, vmin_starts),
    "lipm-cop_0.15": (lambda: lipm.walking_ocp(cop_limit=0.15), 60, lipm_starts),
    "point-mass-wall": (lambda: point_mass.wall_ocp(), None, wall_starts),
}


@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_cvxpy_agrees_with_osqp_mpc_without_warnings(problem: str) -> None:
    factory, horizon, starts = PROBLEMS[problem]
    ocp = factory()
    reference = ot.make_solver("osqp-mpc", ocp, horizon=horizon)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a cvxpy warning ("Solution may be inaccurate", ...) fails the test
        cvx = ot.make_solver("cvxpy-mpc", ocp, horizon=horizon)
        for x0, st in starts(ocp):
            ref = reference.solve(x0, st)
            sol = cvx.solve(x0, st)
            assert ref.status is ot.Status.SOLVED, (problem, st, ref.stats)  # a feasible start, solved hard
            assert sol.status is ot.Status.SOLVED, (problem, st, sol.stats)  # converged, not merely "inaccurate"
            np.testing.assert_allclose(sol.u[0], ref.u[0], atol=COMPARATOR_U0, err_msg=f"{problem} sample {st}")
            assert sol.cost == pytest.approx(ref.cost, rel=COMPARATOR_COST)
            assert (sol.u >= ocp.u_lb - CVXPY_EPS).all() and (sol.u <= ocp.u_ub + CVXPY_EPS).all()
            if problem == "point-mass-wall":
                assert sol.x[1:, 0].max() <= 1.0 + QP_TOL  # the wall holds ...
                assert sol.x[1:, 0].max() >= 1.0 - WALL_REACHED  # ... and the plan runs into it
            if problem == "lipm-v_min":
                assert (sol.x[1:, 2:] >= 1.0 - QP_TOL).all()


def test_wall_closed_loop_never_needs_the_safe_fallback() -> None:
    ocp = point_mass.wall_ocp()
    ctrl = ot.make_solver("cvxpy-mpc", ocp).controller()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traj = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=1, noise_scale=0.1, seed=1)
    statuses = traj.statuses()
    assert traj.success[0] and str(ot.Status.SAFE_FALLBACK) not in statuses, statuses
    assert all(ot.Status.from_code(c).success for c in traj.status[0])
    px = traj.x[0, :, 0]
    assert px.max() > 1.0 - 1e-3  # the loop reaches the wall (noise may push it a little past)
    # The applied controls are the optimum: check every 6th state against ipopt-ms, an independent backend.
    ipopt = ot.make_solver("ipopt-ms", ocp, solver_options={"tol": 1e-12, "bound_relax_factor": 0.0})
    compared = 0
    for k in range(0, ocp.N, 6):
        ref = ipopt.solve(traj.x[0, k], k)
        if ref.status is ot.Status.SOLVED:  # noise may have pushed the state through the wall: soft on both sides
            np.testing.assert_allclose(traj.u[0, k], ref.u[0], atol=COMPARATOR_U0, err_msg=f"sample {k}")
            compared += 1
    assert compared >= 8


def test_inaccurate_answers_are_never_a_success() -> None:
    """OSQP starved of iterations: without a retry a failure, with the default retry (CLARABEL) the optimum."""
    ocp = point_mass.wall_ocp()
    ref = ot.make_solver("osqp-mpc", ocp).solve(ocp.initial_state)
    with warnings.catch_warnings(record=True):  # OSQP's unconverged answers make cvxpy warn: expected here
        warnings.simplefilter("always")
        starved = ot.make_solver("cvxpy-mpc", ocp, qp_solver="OSQP", max_iter=50, retry_qp_solver=None)
        sol = starved.solve(ocp.initial_state)
        assert sol.stats["cvx_status"] != "optimal"
        assert not sol.success and sol.status is not ot.Status.SOLVED_INACCURATE
        ctrl = starved.controller()
        ctrl(ocp.initial_state, 0)
        assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
        retried = ot.make_solver("cvxpy-mpc", ocp, qp_solver="OSQP", max_iter=50).solve(ocp.initial_state)
    assert retried.stats["cvx_status"] != "optimal" and retried.stats["retry_cvx_status"] == "optimal"
    assert retried.status is ot.Status.SOLVED and retried.stats["retry_qp_solver"] == "CLARABEL"
    assert retried.stats["solver_status"] == "optimal"  # the shared key: the status of the answer's solve
    # Both solves' iterations count: OSQP's 50 (its limit) and CLARABEL's.
    assert retried.stats["iterations"] > 50 and retried.stats["solver_time"] > 0
    np.testing.assert_allclose(retried.u[0], ref.u[0], atol=COMPARATOR_U0)
    assert retried.cost == pytest.approx(ref.cost, rel=COMPARATOR_COST)


def test_status_table_has_no_inaccurate_success() -> None:
    from solvers.cvxpy_mpc.status import CVX_STATUS

    assert [name for name, status in CVX_STATUS.items() if status.success] == ["optimal"]


def test_objective_value_is_the_plan_cost() -> None:
    """The tracking form makes the solver's objective the cost (so relative tolerances mean what they say)."""
    ocp = lipm.walking_ocp()
    cvx = ot.make_solver("cvxpy-mpc", ocp, horizon=60)
    x0 = with_velocity(ocp, 0, dv=0.1)
    sol = cvx.solve(x0)
    _, cost = ocp.plan_cost(x0, sol.u)
    assert cvx.problem(0).value == pytest.approx(cost, rel=QP_TOL)


@pytest.mark.parametrize(
    "options, fragment",
    [
        ({"retry_qp_solver": "NO_SUCH_SOLVER"}, "retry_qp_solver 'NO_SUCH_SOLVER' is not installed"),
        ({"qp_solver": "NO_SUCH_SOLVER"}, "qp_solver 'NO_SUCH_SOLVER' is not installed"),
        ({"max_iter": 0}, "max_iter"),
        ({"retry_qp_sovler": "OSQP"}, "Did you mean 'retry_qp_solver'"),
        ({"cvx_solver": "OSQP"}, "has no option 'cvx_solver'"),  # an old name is an unknown option, as any other
        ({"retry_solver": None}, "has no option 'retry_solver'.* Did you mean 'retry_qp_solver'"),
        ({"solver_options": 3}, "solver_options"),
    ],
)
def test_bad_options(options: dict, fragment: str) -> None:
    with pytest.raises(ot.SolverOptionError, match=fragment):
        ot.make_solver("cvxpy-mpc", lipm.walking_ocp(), **options)


def test_no_retry_with_the_same_solver() -> None:
    assert ot.make_solver("cvxpy-mpc", lipm.walking_ocp()).retry_qp_solver is None  # CLARABEL, then CLARABEL: no
    assert ot.make_solver("cvxpy-mpc", lipm.walking_ocp(), qp_solver="osqp").retry_qp_solver == "CLARABEL"


@pytest.mark.parametrize("problem", ["point-mass-wall", "lipm"])
def test_clarabel_iterations_do_not_depend_on_the_solves_before(problem: str) -> None:
    """With Clarabel a solve takes the iterations it takes on a new solver, whatever was solved before.

    cvxpy's warm start keeps Clarabel's set-up but no iterate: an interior-point method starts every
    solve from its own initial point.
    """
    make, horizon, _ = PROBLEMS[problem]
    ocp = make()
    starts = [(x * f, k) for x in ocp.sample_initial_states(3, rng=3) for f in (1.0, 3.0) for k in (0, 7)]
    fresh = [ot.make_solver("cvxpy-mpc", ocp, horizon=horizon).solve(x, k) for x, k in starts]
    solver = ot.make_solver("cvxpy-mpc", ocp, horizon=horizon)
    after_others = [solver.solve(x, k) for x, k in starts[::-1]][::-1]
    assert all(s.status.success for s in fresh + after_others)
    counts = [s.stats["iterations"] for s in fresh]
    assert len(set(counts)) > 1  # the starts discriminate: their iteration counts differ
    assert [s.stats["iterations"] for s in after_others] == counts


def _direct_count(solver: ot.Solver) -> int:
    """How many of the solver's compiled problems re-solve directly (see ``direct_resolve``)."""
    return sum(direct is True for direct in solver.direct_resolves.values())


@pytest.mark.parametrize("problem", ["lipm", "lipm-v_min", "point-mass-wall"])
def test_direct_resolves_answer_as_problem_solve_does_to_the_bit(problem: str) -> None:
    """``direct_resolve`` (the default) against cvxpy's ``Problem.solve`` at every call: the same numbers, bit for bit.

    A closed loop with noise (on ``lipm-v_min`` the hard problem is infeasible at some calls and the
    soft one answers), then open-loop solves from spread starts on the same solvers.
    """
    make, horizon, _ = PROBLEMS[problem]
    ocp = make()
    starts = ocp.sample_initial_states(2, rng=5)
    runs = {}
    for direct in (True, False):
        solver = ot.make_solver("cvxpy-mpc", ocp, horizon=horizon, direct_resolve=direct)
        traj = ot.simulate(ocp, solver.controller(), starts, n_phases=1, noise_scale=0.3, seed=2)
        solves = []
        for x in ocp.sample_initial_states(3, rng=8):
            solves += [solver.solve(x, k) for k in (0, 5, 11)]
        runs[direct] = (solver, traj, solves)
    (direct, traj, solves), (plain, traj_plain, solves_plain) = runs[True], runs[False]
    assert _direct_count(direct) > 0 and _direct_count(plain) == 0
    np.testing.assert_array_equal(traj.x, traj_plain.x)
    np.testing.assert_array_equal(traj.u, traj_plain.u)
    np.testing.assert_array_equal(traj.status, traj_plain.status)
    if problem == "lipm-v_min":  # the soft re-solve's branch ran
        assert ot.Status.SOFT_FALLBACK.code in traj.status
    for sol, ref in zip(solves, solves_plain, strict=True):
        assert sol.status is ref.status and sol.stats["iterations"] == ref.stats["iterations"]
        np.testing.assert_array_equal(sol.u, ref.u)


def test_a_state_row_that_is_not_one_entry_of_the_state_gets_no_direct_resolve() -> None:
    """``direct_data`` finds the rows of Clarabel's ``b`` that are the measured state (times +-1), and no other form.

    ``b = 2 x0`` is refused: another coefficient would need a product, which may round otherwise than cvxpy's.
    """
    import cvxpy as cp

    from solvers.cvxpy_mpc.clarabel_direct import direct_data

    for scale, found in ((1.0, True), (-1.0, True), (2.0, False)):
        x0 = cp.Parameter(3, value=np.array([0.3, -0.2, 0.1]))
        z, u = cp.Variable(3), cp.Variable((2, 2))
        problem = cp.Problem(cp.Minimize(cp.sum_squares(z) + cp.sum_squares(u - 1)), [z == scale * x0, z[0] <= 4])
        problem.solve(solver="CLARABEL")
        data = direct_data(problem, x0, u)
        assert (data is not None) is found, scale
        assert np.array_equal(x0.value, [0.3, -0.2, 0.1])  # the probes leave the parameter as it was
        if found:
            b = data.rhs_at(np.array([0.7, 0.5, -0.25]))
            x0.value = np.array([0.7, 0.5, -0.25])
            assert np.array_equal(b, problem.get_problem_data("CLARABEL")[0]["b"])


def test_a_direct_resolve_that_is_not_exact_is_not_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    """The check at a problem's first solve keeps ``Problem.solve`` where a direct answer differs in any bit."""
    from solvers.cvxpy_mpc.clarabel_direct import DirectData

    exact = DirectData.rhs_at
    monkeypatch.setattr(DirectData, "rhs_at", lambda self, x0: exact(self, x0) * (1.0 + 1e-9))
    ocp = point_mass.wall_ocp()
    solver = ot.make_solver("cvxpy-mpc", ocp)
    plain = ot.make_solver("cvxpy-mpc", ocp, direct_resolve=False)
    for x in ocp.sample_initial_states(3, rng=4):
        sol, ref = solver.solve(x), plain.solve(x)
        assert sol.status is ot.Status.SOLVED and sol.stats["iterations"] == ref.stats["iterations"]
        np.testing.assert_array_equal(sol.u, ref.u)
    checked = solver.direct_resolves
    assert checked and _direct_count(solver) == 0 and None not in checked.values()
