"""The core promise of every backend: a success status comes with a finite plan and cost (``check_finite``)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.solution import check_finite


def tiny_ocp() -> ot.OCP:
    """The double integrator, phases of 0.5 s, cost ``|x|^2 + u^2``, ``u`` in [-1, 2]."""
    from conftest import double_integrator

    return double_integrator(dt=0.1, T=0.5, box=(-1.0, 2.0))


class Liar(ot.Solver):
    """A backend that reports ``SOLVED`` whatever it computed; ``poison`` says which field it spoils at start 0."""

    name = "liar"

    def __init__(self, ocp: ot.OCP, poison: str, status: ot.Status = ot.Status.SOLVED) -> None:
        super().__init__(ocp)
        self.poison, self.status = poison, status

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> ot.Solution:
        U = np.full((self.horizon, self.ocp.nu), 0.5)
        X, cost = self.ocp.plan_cost(x0, U, start_sample)
        if x0[0] == 0.0:  # spoil only this start, so batches mix good and bad rows
            if self.poison == "cost":
                cost = np.nan
            elif self.poison == "u":
                U[3] = np.nan
            elif self.poison == "x":
                X[-1, 1] = np.inf
        return ot.Solution(X, U, cost, self.status, 1e-3, stats={}, warm_start="w", start_sample=start_sample)


@pytest.mark.parametrize("poison", ["cost", "u", "x"])
def test_solve_downgrades_a_non_finite_success(poison: str) -> None:
    ocp = tiny_ocp()
    solver = Liar(ocp, poison)
    sol = solver.solve(np.array([0.0, 1.0]))
    assert sol.status is ot.Status.NUMERICAL_ERROR and not sol.success
    assert sol.stats["reported_status"] == "solved" and "not finite" in sol.stats["note"]
    good = solver.solve(np.array([1.0, 1.0]))
    assert good.status is ot.Status.SOLVED and "note" not in good.stats


@pytest.mark.parametrize("poison", ["cost", "u", "x"])
def test_batch_solve_checks_every_row(poison: str) -> None:
    sol = Liar(tiny_ocp(), poison).solve(np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]]))
    assert sol.status == (ot.Status.SOLVED, ot.Status.NUMERICAL_ERROR, ot.Status.SOLVED)
    assert sol.success.tolist() == [True, False, True]
    assert "not finite" in sol.stats["per_start"][1]["note"]


def test_soft_fallback_and_inaccurate_successes_are_checked_too() -> None:
    for status in (ot.Status.SOLVED_INACCURATE, ot.Status.SOFT_FALLBACK):
        sol = Liar(tiny_ocp(), "cost", status).solve(np.array([0.0, 1.0]))
        assert sol.status is ot.Status.NUMERICAL_ERROR and sol.stats["reported_status"] == status.value


def test_failures_are_left_as_they_are() -> None:
    sol = Liar(tiny_ocp(), "cost", ot.Status.ITERATION_LIMIT).solve(np.array([0.0, 1.0]))
    assert sol.status is ot.Status.ITERATION_LIMIT and "reported_status" not in sol.stats


def test_a_failure_with_a_non_finite_plan_gets_the_safe_plan() -> None:
    ocp = tiny_ocp()
    x0 = np.array([0.0, 1.0])
    for poison in ("cost", "u", "x"):
        sol = Liar(ocp, poison, ot.Status.ITERATION_LIMIT).solve(x0)
        assert sol.status is ot.Status.ITERATION_LIMIT and sol.warm_start is None
        U = np.zeros((ocp.N, 1))  # zero lies in the box [-1, 2]
        X, cost = ocp.plan_cost(x0, U)
        np.testing.assert_array_equal(sol.u, U)
        np.testing.assert_array_equal(sol.x, X)
        assert sol.cost == cost and "safe control" in sol.stats["note"]
        assert sol.stats["iterations"] == 0 and sol.stats["solver_status"] == ""


def test_plan_is_solve_for_one_state() -> None:
    ocp = tiny_ocp()
    solver = Liar(ocp, "cost")
    x0 = np.array([1.0, 0.5])
    sol, ref = solver.plan(x0, start_sample=ocp.N + 2), solver.solve(x0, start_sample=2)
    assert sol.start_sample == ref.start_sample == 2  # a global sample index is fine
    np.testing.assert_array_equal(sol.u, ref.u)
    assert solver.plan(np.array([0.0, 1.0])).status is ot.Status.NUMERICAL_ERROR  # checked as solve() checks
    with pytest.raises(ot.InvalidInputError):
        solver.plan(np.zeros((2, 2)))  # a batch goes to solve()


def test_check_finite_returns_the_same_object() -> None:
    ocp = tiny_ocp()
    X, cost = ocp.plan_cost(np.zeros(2), np.zeros((ocp.N, 1)))
    sol = ot.Solution(X, np.zeros((ocp.N, 1)), cost, ot.Status.SOLVED, 0.0)
    assert check_finite(sol) is sol and sol.status is ot.Status.SOLVED


@pytest.mark.parametrize("poison", ["cost", "u", "x"])
def test_receding_horizon_controller_never_applies_a_non_finite_plan(poison: str) -> None:
    ocp = tiny_ocp()
    ctrl = ot.RecedingHorizonController(Liar(ocp, poison))
    u = ctrl(np.array([[1.0, 0.0], [0.0, 1.0]]), 0)
    assert np.isfinite(u).all()
    np.testing.assert_allclose(u[0], [0.5])  # the good row's plan
    np.testing.assert_allclose(u[1], ot.safe_control(ocp))  # the spoilt row: no earlier plan, the safe control
    assert ctrl.last_status == (ot.Status.SOLVED, ot.Status.SAFE_FALLBACK)
    assert ctrl.last_plans[1].status is ot.Status.NUMERICAL_ERROR


def test_real_backends_report_no_success_without_finite_numbers() -> None:
    """Every registered linear-quadratic and nonlinear backend here, on the cart-pole swing-up and the wall."""
    from problems import cartpole, point_mass

    cases = [(cartpole.swing_up_ocp(), ("lqr", "ipopt-ms")), (point_mass.wall_ocp(), ("lqr", "osqp-mpc", "ipopt-ms"))]
    if "cvxpy-mpc" in ot.available_solvers():
        cases[1] = (cases[1][0], (*cases[1][1], "cvxpy-mpc"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for ocp, names in cases:
            for name in names:
                sol = ot.make_solver(name, ocp).solve(ocp.initial_state)
                finite = np.isfinite(sol.x).all() and np.isfinite(sol.u).all() and np.isfinite(sol.cost)
                assert finite or not sol.success, (ocp.name, name, sol.status)
                if name == "lqr" and ocp.name == "cartpole-swing-up":
                    assert not sol.success  # the upright LQR policy diverges from hanging down
