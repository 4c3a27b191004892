"""The hanging chain of masses: its rest is a true rest, its layout is the benchmark's, three backends agree.

The rest state is checked against the force balance itself (the chain's continuous dynamics at
rest with the end held are zero), not against numbers chosen here; the optimum from the
disturbed start against each other: IPOPT, fatrop and ``osqp-mpc``'s SQP (DAQP) solve the same
problem by three methods.
"""

from __future__ import annotations

import numpy as np
import pytest

import ocp_toolbox as ot
from problems.chain import chain_dynamics, rest_state

BALANCE = 1e-9  # the free masses' accelerations at the computed rest (Newton's method to 1e-13)


@pytest.mark.parametrize("masses", [3, 4, 6, 8])
def test_the_rest_state_balances_every_force(masses: int) -> None:
    rest = rest_state(masses)
    assert rest.shape == (6 * masses - 9,)
    dx = np.array(chain_dynamics(masses, 0.033, 1.0, 0.033)(rest, np.zeros(3))).ravel()
    assert np.abs(dx).max() <= BALANCE  # velocities zero, accelerations zero: at rest
    np.testing.assert_array_equal(rest[3 * (masses - 2) : 3 * (masses - 1)], [1.0, 0.0, 0.0])  # the end
    z = rest[2 : 3 * (masses - 1) : 3]
    assert (z[:-1] < 0).all()  # the free masses hang below the line between the ends


def test_the_problem_is_the_benchmarks_layout_and_its_start_a_disturbance() -> None:
    ocp = ot.make_problem("hanging-chain", masses=6)
    assert (ocp.nx, ocp.nu, ocp.nh, ocp.N, ocp.dt) == (27, 3, 5, 20, 0.2) and ocp.time_invariant
    rest = rest_state(6)
    assert np.abs(ocp.initial_state - rest).max() > 0.1  # pushed away from rest
    ys = ocp.initial_state[1:15:3]
    assert (ys >= ocp.h_lb).all()  # on the wall's side
    assert ot.make_problem("hanging-chain", masses=3).nx == 9
    with pytest.raises(ot.ProblemDefinitionError, match="at least 3 masses"):
        ot.make_problem("hanging-chain", masses=2)


def test_three_backends_find_one_optimum() -> None:
    ocp = ot.make_problem("hanging-chain", masses=4, horizon=2.0)
    sols = {
        name: ot.make_solver(name, ocp, **options).solve(ocp.initial_state)
        for name, options in (("ipopt-ms", {}), ("fatrop-ms", {}), ("osqp-mpc", {"qp_solver": "daqp"}))
    }
    assert all(s.status is ot.Status.SOLVED for s in sols.values()), {k: s.stats for k, s in sols.items()}
    ref = sols["ipopt-ms"]
    for name, sol in sols.items():
        assert sol.cost == pytest.approx(ref.cost, rel=1e-6), name
        np.testing.assert_allclose(sol.u[0], ref.u[0], rtol=0, atol=1e-4, err_msg=name)
        assert sol.stats["violation"] <= 1e-6, name
