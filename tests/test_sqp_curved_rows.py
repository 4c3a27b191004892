"""Curved constraint rows on the SQP path: the QP adapters' row multipliers, and convergence where a curved row binds.

The references: the KKT conditions of each QP (written here from the definition, not by the
adapters), a dense active-set answer (DAQP) for the polish, and ``ipopt-ms`` on two obstacle
problems the SQP was not written for (a unicycle past a larger disc, the kinematic car of
``benchmarks/check_car_obstacle.py``), each called as a newcomer would: default options, default
cold start.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_sqp import unicycle_around_a_disc

import ocp_toolbox as ot
from benchmarks.check_car_obstacle import car_ocp
from ocp_toolbox.contract.status import Status
from solvers.osqp_mpc.backends import make_backend, qp_solver_names
from solvers.osqp_mpc.qp_base import QPData, QPSettings, polish

IPOPT_TIGHT = {"tol": 1e-12, "acceptable_tol": 1e-12}


def _random_qp(seed: int, n: int = 10, m: int = 8) -> QPData:
    """A strictly convex QP in ``n`` free decisions with ``m`` two-sided rows, several binding at the optimum."""
    rng = np.random.default_rng(seed)
    L = rng.standard_normal((n, n))
    P = L @ L.T + 0.1 * np.eye(n)
    C = rng.standard_normal((m, n))
    centre = rng.uniform(-0.5, 0.5, m)
    free = np.full(n, np.inf)
    return QPData(P, 5 * rng.standard_normal(n), -free, free, C, centre - 0.3, centre + 0.3)


@pytest.mark.parametrize(
    ("qp_solver", "interface"),
    [("daqp", "direct"), ("osqp", "direct"), ("proxqp", "direct"), ("quadprog", "qpsolvers")],
)
def test_the_adapters_row_multipliers_satisfy_the_qps_kkt_conditions(qp_solver, interface) -> None:
    """``P z + q + C^T y = 0``, ``y >= 0`` only at an upper bound and ``y <= 0`` only at a lower one."""
    if qp_solver not in qp_solver_names():
        pytest.skip(f"{qp_solver} is not installed here")
    checked = 0
    for seed in range(5):
        data = _random_qp(seed)
        settings = QPSettings(eps=1e-9, max_iter=10000, options={}, duals=True)
        backend = make_backend(qp_solver, interface, data, settings)
        res = backend.solve(data.q, data.l, data.u)
        assert res.status is Status.SOLVED and res.duals is not None
        z, y = res.z, res.duals
        Cz = data.C @ z
        scale = 1.0 + np.abs(data.q).max()
        assert np.abs(data.P @ z + data.q + data.C.T @ y).max() <= 1e-6 * scale
        at_upper, at_lower = Cz >= data.u - 1e-6, Cz <= data.l + 1e-6
        assert np.all(y[~at_upper] <= 1e-6 * scale) and np.all(y[~at_lower] >= -1e-6 * scale)
        checked += int(np.count_nonzero(np.abs(y) > 1e-3))
    assert checked >= 5  # rows did bind: the signs were tested
    # Not asked for (the linear MPC's adapters): none are returned.
    plain = make_backend(qp_solver, interface, data, QPSettings(eps=1e-9, max_iter=10000, options={}))
    assert plain.solve(data.q, data.l, data.u).duals is None


def test_polish_gives_the_active_set_answer_and_refuses_a_wrong_guess() -> None:
    data = _random_qp(7)
    exact = make_backend("daqp", "direct", data, QPSettings(eps=1e-12, max_iter=1000, options={}, duals=True))
    want = exact.solve(data.q, data.l, data.u)
    # A perturbed answer with the right active set is put back on it to round-off.
    rng = np.random.default_rng(0)
    z = want.z + 1e-4 * rng.standard_normal(want.z.shape)
    y = want.duals + 1e-4 * np.sign(want.duals)
    got = polish(data.P, data.q, data.C, data.l, data.u, z, y)
    assert got is not None
    np.testing.assert_allclose(got[0], want.z, atol=1e-9)
    np.testing.assert_allclose(got[1], want.duals, atol=1e-8)
    # The unconstrained minimiser with no multipliers guesses no active rows: its answer violates rows and is refused.
    free = np.linalg.solve(data.P, -data.q)
    assert np.any(data.C @ free > data.u) or np.any(data.C @ free < data.l)
    assert polish(data.P, data.q, data.C, data.l, data.u, free, np.zeros(data.C.shape[0])) is None


def unicycle_past_a_larger_disc() -> ot.OCP:
    """A unicycle to (3, 0) in 4 s past a disc of radius 0.5 at (1.5, 0.02): the clearance binds along an arc."""
    return unicycle_around_a_disc(4.0, 0.5, (1.5, 0.02), (3.0, 0.0), "unicycle-larger-disc")


@pytest.mark.parametrize("build", [unicycle_past_a_larger_disc, car_ocp], ids=["unicycle-larger-disc", "car"])
@pytest.mark.parametrize("qp_solver", [None, "daqp", "proxqp"])
def test_sqp_from_the_defaults_finds_ipopts_optimum_where_a_curved_row_binds(build, qp_solver) -> None:
    """Least-squares costs but a curved row: ``hessian="auto"`` takes the exact Hessian and converges.

    Gauss-Newton on these problems stops at the iteration limit (benchmarks/check_curved_rows.py).
    """
    if qp_solver is not None and qp_solver not in qp_solver_names():
        pytest.skip(f"{qp_solver} is not installed here")
    ocp = build()
    options = {} if qp_solver is None else {"qp_solver": qp_solver}
    sqp = ot.make_solver("osqp-mpc", ocp, **options)
    assert sqp.hessian == "exact"
    sol = sqp.solve(ocp.initial_state)
    want = ot.make_solver("ipopt-ms", ocp, solver_options=IPOPT_TIGHT).solve(ocp.initial_state)
    assert want.status is Status.SOLVED
    assert sol.status is Status.SOLVED, sol.stats
    assert abs(sol.cost - want.cost) <= 1e-6 * max(1.0, abs(want.cost))
    assert np.abs(sol.u - want.u).max() <= 1e-3
    assert sol.stats["violation"] <= 1e-6
    # The iterates' KKT residuals end below the tolerance, the last of them superlinearly.
    kkt = sol.stats["kkt_history"]
    assert kkt[-1] <= sqp.options.kkt_tol < kkt[-2]
    assert kkt[-1] <= 0.1 * kkt[-2]


@pytest.mark.parametrize("qp_solver", ["daqp", "osqp"])
def test_a_second_solve_from_the_same_state_gives_the_same_plan(qp_solver) -> None:
    """The QP solver set up by the first solve takes the second's matrices (DAQP refused them once: exit flag -1)."""
    ocp = unicycle_past_a_larger_disc()
    solver = ot.make_solver("osqp-mpc", ocp, qp_solver=qp_solver)
    first, second = solver.solve(ocp.initial_state), solver.solve(ocp.initial_state)
    assert first.status is Status.SOLVED and second.status is Status.SOLVED, second.stats
    np.testing.assert_allclose(second.u, first.u, atol=1e-9)
