"""``ot.evaluate``'s success: finite, bounded, and within every constraint (to the stated tolerance)."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pytest
from conftest import ROUND_OFF, double_integrator

import ocp_toolbox as ot
from ocp_toolbox.harness.evaluation import VIOLATION_TOLERANCE


def _wall_ocp() -> ot.OCP:
    """A 1-D point mass pushed towards a wall at p = 1 (p <= 1), force box +-1."""
    return double_integrator(dt=0.1, T=2.0, target=2.0, R=0.1, box=1.0, wall=1.0, initial_state=[0.0, 0.0])


class Constant(ot.Controller):
    """``u = value`` for every row (a fixed open-loop push), or ``u = gain * x`` with a gain."""

    def __init__(self, ocp: ot.OCP, value: float, gain: Any = None) -> None:
        self.ocp, self.value, self.gain = ocp, value, gain

    def __call__(self, x: Any, k: int) -> np.ndarray:
        xs = np.atleast_2d(np.asarray(x, dtype=float))
        u = np.full((xs.shape[0], 1), self.value) if self.gain is None else xs @ np.asarray(self.gain)[:, None]
        return u if np.ndim(x) == 2 else u[0]


def test_a_rollout_through_the_wall_does_not_succeed():
    ocp = _wall_ocp()
    starts = np.array([[0.0, 0.0], [-3.0, 0.0]])  # the second never reaches the wall in 2 s
    traj = ot.simulate(ocp, Constant(ocp, 1.0), starts, n_phases=1)
    m = ot.evaluate(ocp, traj)
    assert traj.success.all()  # both ran to the end...
    assert m["rollout_finite"] == [True, True] and m["rollout_bounded"] == [True, True]
    assert m["rollout_constraints_met"] == [False, True]  # ...but the first went through the wall
    assert m["rollout_success"] == [False, True] and m["success_rate"] == 0.5
    # The cost is over the successful rollout only.
    assert m["cost_mean"] == pytest.approx(m["cost"][1], rel=ROUND_OFF)
    assert m["max_state_violation"] > 0.2


def test_a_request_outside_the_control_box_is_a_violation_even_when_clipped():
    ocp = _wall_ocp()
    traj = ot.simulate(ocp, Constant(ocp, -1.0 - 10 * VIOLATION_TOLERANCE), [0.0, 0.0], n_phases=1)
    m = ot.evaluate(ocp, traj)
    assert np.abs(traj.u).max() <= 1.0  # the simulator applied the clipped control
    assert m["rollout_constraints_met"] == [False] and m["success_rate"] == 0.0
    within = ot.evaluate(ocp, ot.simulate(ocp, Constant(ocp, -1.0 - VIOLATION_TOLERANCE / 2), [0.0, 0.0]))
    assert within["success_rate"] == 1.0  # inside the stated tolerance


def test_divergence_and_non_finite_controls_are_reported_as_their_own_parts():
    ocp = _wall_ocp()
    # An unstable mass (a spring pushing it away, p'' = 25 p + u), left alone from a start off the origin.
    x, u = ocp.x, ocp.u
    unstable = ot.OCP(
        states=x, controls=u, dynamics=ca.vertcat(x[1], 25 * x[0] + u), dt=0.1, phase_duration=2.0,
        running_cost=ca.sumsqr(x) + u**2, path_constraints=x[0], path_bounds=([-np.inf], [1.0]),
    )  # fmt: skip
    diverging = ot.simulate(unstable, Constant(unstable, 0.0), [-0.5, 0.0], divergence_bound=50.0)
    m = ot.evaluate(unstable, diverging)
    assert m["rollout_bounded"] == [False] and m["rollout_finite"] == [True] and m["success_rate"] == 0.0
    assert m["bounded_rate"] == 0.0 and m["cost_mean"] is None
    nan = ot.evaluate(ocp, ot.simulate(ocp, Constant(ocp, np.nan), [0.0, 0.0]))
    assert nan["rollout_finite"] == [False] and nan["finite_rate"] == 0.0 and nan["success_rate"] == 0.0


def test_success_parts_are_consistent_on_the_lipm():
    from problems import lipm

    ocp = lipm.walking_ocp(v_min=1.0)
    x0 = ocp.sample_initial_states(6, 3)
    m = ot.evaluate(ocp, ot.simulate(ocp, ot.make_solver("lqr", ocp).controller(), x0, n_phases=2, seed=0))
    expected = [
        f and b and c for f, b, c in zip(m["rollout_finite"], m["rollout_bounded"], m["rollout_constraints_met"])
    ]
    assert m["rollout_success"] == expected
    assert m["success_rate"] == pytest.approx(np.mean(expected))
    # lqr ignores the CoP box and v_min, so its requests leave the box on this spread of starts.
    assert m["max_control_violation"] > VIOLATION_TOLERANCE and m["success_rate"] < 1.0


@pytest.mark.parametrize("problem", ["lipm-vmin", "pendulum"])
def test_evaluate_raises_no_warning_on_read_only_tables(problem: str):
    """The OCP's frozen tables (also the empty one of a problem without parameters) reach torch without
    "The given NumPy array is not writable"."""
    import warnings

    from problems import lipm, pendulum

    ocp = lipm.walking_ocp(v_min=1.0) if problem == "lipm-vmin" else pendulum.swing_up_ocp()
    assert not ocp.parameter_values.flags.writeable
    for x0 in (ocp.initial_state, ocp.sample_initial_states(3, 0)):
        traj = ot.simulate(ocp, ot.make_solver("lqr", ocp).controller(), x0, n_phases=2)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            m = ot.evaluate(ocp, traj)
        assert m["n_rollouts"] == traj.batch_size
