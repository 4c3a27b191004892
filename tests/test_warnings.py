"""``osqp-mpc`` solves and closed loops raise no warning, with OSQP and with every QP solver it takes here.

The warnings once seen here were qpsolvers' ``SparseConversionWarning`` (dense matrices handed to a
sparse-only solver) and OSQP's ``PendingDeprecationWarning`` (``solve()`` called without
``raise_error``, through qpsolvers). They are fixed where they arise, so no filter is needed.

Every warning is recorded (``simplefilter("always")``) rather than turned into an error: the
qpsolvers adapter reports any exception of a solve as a failed status, so an error-mode warning
would be swallowed there. The statuses are checked as well.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import ocp_toolbox as ot
from problems import lipm
from solvers.osqp_mpc.backends import DIRECT_BACKENDS, qp_solver_names

_CASES = [("osqp", "direct")] + [
    (name, interface)
    for name in qp_solver_names()
    for interface in (("direct", "qpsolvers") if name in DIRECT_BACKENDS else ("qpsolvers",))
    if (name, interface) != ("osqp", "direct")
]


def _shown(caught: list[warnings.WarningMessage]) -> list[str]:
    return [f"{w.category.__name__} at {w.filename}:{w.lineno}: {w.message}" for w in caught]


@pytest.mark.parametrize("v_min", [None, 1.0], ids=["box", "v_min"])
@pytest.mark.parametrize(("qp_solver", "interface"), _CASES, ids=[f"{s}-{i}" for s, i in _CASES])
def test_osqp_mpc_raises_no_warning(qp_solver: str, interface: str, v_min: float | None) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ocp = lipm.walking_ocp(v_min=v_min)
        mpc = ot.make_solver("osqp-mpc", ocp, qp_solver=qp_solver, interface=interface)
        sol = mpc.solve(ocp.initial_state)
        # Spread starts with noise: with v_min some hard QPs are infeasible, so the soft re-solve runs too.
        starts = ocp.sample_initial_states(2, 0)
        traj = ot.simulate(ocp, mpc.controller(), starts, n_phases=1, noise_scale=0.1, seed=0)
    assert not caught, "\n".join(_shown(caught))
    assert sol.success, (sol.status, sol.stats)
    assert traj.status.shape == (2, ocp.N) and np.isfinite(traj.x).all()
