"""Parameters at run time: ``solver.set_parameter_values(table)`` against a solver built afresh on that table.

For every backend that supports it the new table must give, to solver tolerance, what a
fresh solver built on ``OCP(..., parameter_values=table)`` gives (open-loop plans and a
short closed loop through ``ot.simulate``), for controllers made before and after the
change, and without compiling another problem.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import IPOPT_TOL, QP_TOL, ROUND_OFF, double_integrator_model, planar_point_mass

import ocp_toolbox as ot
from problems import lipm

BACKENDS = ("lqr", "ipopt-ms", "osqp-mpc", "cvxpy-mpc")
RICCATI_AGAIN = 1e-11  # the Riccati recursion on the new table and on a fresh solver's: round-off only
# Agreement between two solves of the same problem: exact for the Riccati recursion, else the solvers' tolerance.
TOL = {"lqr": RICCATI_AGAIN, "ipopt-ms": IPOPT_TOL, "osqp-mpc": QP_TOL, "cvxpy-mpc": QP_TOL}
WALL_BINDS = 1e-5  # the plan reaches the moved wall to within the solvers' tolerance on the constraint
# The constructor's keywords that an OCP keeps as given, under the same names: rebuilt() passes them on as they are.
KEPT_AS_GIVEN = ("dt", "diffusion", "discretization", "initial_state", "initial_spread", "name")


def rebuilt(ocp: ot.OCP, table: np.ndarray) -> ot.OCP:
    """The same problem written again through the constructor, with another parameter table."""
    time = {"horizon": ocp.horizon_duration} if ocp.time_invariant else {"phase_duration": ocp.phase_duration}
    return ot.OCP(
        states=ocp.x,
        controls=ocp.u,
        dynamics=ocp.dynamics_expr,
        **time,
        running_cost=ocp.running_cost_expr,
        terminal_cost=ocp.terminal_cost_expr,
        parameters=ocp.p,
        parameter_values=table,
        control_bounds=(ocp.u_lb, ocp.u_ub),
        path_constraints=ocp.path_expr if ocp.nh else None,
        path_bounds=(ocp.h_lb, ocp.h_ub) if ocp.nh else None,
        reset=ocp.reset_expr,
        **{key: getattr(ocp, key) for key in KEPT_AS_GIVEN},
    )


def target_ocp() -> ot.OCP:
    """A point mass driven to a parameterised target behind the wall ``px <= 1`` (phases of 1 s, no reset)."""
    return planar_point_mass(
        dt=0.1,
        T=1.0,
        goal=(1.5, 1.0),
        goal_symbol="target",
        initial_state=[0.0, 0.0, 0.0, 0.0],
        name="point-mass-target",
    )


def lipm_case() -> tuple[ot.OCP, np.ndarray, np.ndarray]:
    """The LIPM (10 samples a step) and a reference table shifted off the nominal orbit."""
    ocp = lipm.walking_ocp(dt=0.07, step_time=0.7, cop_limit=0.15)
    table = np.array(ocp.parameter_values) + np.array([0.01, -0.01, 0.05, -0.03])
    return ocp, table, ocp.initial_state + np.array([0.0, 0.0, 0.05, -0.1])


def target_case() -> tuple[ot.OCP, np.ndarray, np.ndarray]:
    ocp = target_ocp()
    return ocp, np.array([1.3, -0.6]), np.array([0.2, 0.1, 0.4, 0.0])


CASES = {"lipm": lipm_case, "point-mass": target_case}


def _prepare(solver: ot.Solver) -> None:
    if hasattr(solver, "prepare"):
        solver.prepare()


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("name", BACKENDS)
def test_new_table_equals_a_solver_built_on_it(name: str, case: str) -> None:
    ocp, table, x0 = CASES[case]()
    fresh = ot.make_solver(name, rebuilt(ocp, table))
    solver = ot.make_solver(name, ocp)
    _prepare(solver)
    before = solver.solve(x0, start_sample=3)
    early = solver.controller()  # made before the change: must follow it
    early(x0, 0)
    builds = solver.build_count

    solver.set_parameter_values(table)
    assert solver.parameter_version == 1 and solver.parameters_changed
    sol, ref = solver.solve(x0, start_sample=3), fresh.solve(x0, start_sample=3)
    assert sol.success and ref.success
    assert np.abs(before.u - ref.u).max() > 100 * TOL[name]  # the change matters
    np.testing.assert_allclose(sol.u, ref.u, atol=TOL[name])
    assert sol.cost == pytest.approx(ref.cost, rel=TOL[name])

    for ctrl in (early, solver.controller()):
        traj = ot.simulate(ocp, ctrl, x0, n_phases=1)
        expected = ot.simulate(fresh.ocp, fresh.controller(), x0, n_phases=1)
        assert traj.success.all() and expected.success.all()
        np.testing.assert_allclose(traj.u, expected.u, atol=10 * TOL[name])
    # Nothing was compiled for the new table: the set-up QPs, NLPs and cvxpy problems were reused.
    assert solver.build_count == builds


def test_pricing_with_the_new_table() -> None:
    ocp, table, x0 = target_case()
    solver = ot.make_solver("osqp-mpc", ocp)
    solver.set_parameter_values(table)
    traj = ot.simulate(ocp, solver.controller(), x0, n_phases=1)
    fresh = rebuilt(ocp, table)
    assert ot.evaluate(ocp, traj, parameter_values=table)["cost"] == ot.evaluate(fresh, traj)["cost"]
    sol = solver.solve(x0)
    assert sol.cost == pytest.approx(fresh.plan_cost(x0, sol.u)[1], rel=ROUND_OFF)
    assert ocp.plan_cost(x0, sol.u, parameter_values=table)[1] == fresh.plan_cost(x0, sol.u)[1]


@pytest.mark.parametrize("name", BACKENDS)
def test_table_is_validated(name: str) -> None:
    ocp, _, _ = target_case()
    solver = ot.make_solver(name, ocp)
    with pytest.raises(ot.InvalidInputError, match=r"must have shape \(11, 2\)"):
        solver.set_parameter_values(np.zeros((4, 2)))
    with pytest.raises(ot.InvalidInputError, match="NaN"):
        solver.set_parameter_values([np.nan, 0.0])
    assert solver.parameter_version == 0 and solver.parameter_values is ocp.parameter_values
    solver.set_parameter_values(np.tile([1.5, 1.0], (11, 1)))  # the same numbers again, as a full table
    assert not solver.parameters_changed


def test_the_path_constraint_may_depend_on_the_parameters() -> None:
    """A wall that is a parameter: the QP's row bounds and cvxpy's offset parameter follow the table."""
    x, u, w = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("wall", 1)
    ocp = ot.OCP(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=None,
        horizon=1.5,
        running_cost=(x[0] - 2.0) ** 2 + 0.1 * u[0] ** 2,
        terminal_cost=10 * (x[0] - 2.0) ** 2 + x[1] ** 2,
        parameters=w,
        parameter_values=[1.0],
        path_constraints=x[0] - w,
        path_bounds=([-np.inf], [0.0]),
        control_bounds=([-3.0], [3.0]),
    )
    x0 = np.array([0.5, 0.0])
    for name in ("ipopt-ms", "osqp-mpc", "cvxpy-mpc"):
        solver = ot.make_solver(name, ocp)
        solver.solve(x0)
        builds = solver.build_count
        solver.set_parameter_values([1.4])
        sol = solver.solve(x0)
        ref = ot.make_solver(name, rebuilt(ocp, np.array([1.4]))).solve(x0)
        np.testing.assert_allclose(sol.u, ref.u, atol=TOL[name], err_msg=name)
        assert sol.x[:, 0].max() == pytest.approx(1.4, abs=WALL_BINDS), name  # the moved wall binds
        assert solver.build_count == builds, name


def test_fbsde_refuses_with_the_reason() -> None:
    from solvers.fbsde import shipped_checkpoints

    if not shipped_checkpoints():  # pragma: no cover - the checkpoints ship with the repository
        pytest.skip("no shipped fbsde checkpoint")
    ocp = lipm.walking_ocp()
    fb = ot.make_solver("fbsde", ocp, pretrained=True)
    with pytest.raises(ot.UnsupportedProblemError, match="trained for the reference"):
        fb.set_parameter_values(np.array(ocp.parameter_values) + 0.01)
    assert fb.parameter_version == 0 and not fb.parameters_changed
    assert fb.ocp.fingerprint() == ocp.fingerprint()
