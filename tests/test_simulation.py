"""The shared simulator and evaluator."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from conftest import EARLY_PHASES, FEW_OPERATIONS, PHASE_ROUND_OFF, QP_TOL, ROUND_OFF

import ocp_toolbox as ot
from problems import lipm

SAMPLE_STD = 0.1  # the standard deviation of 560 noise draws against sigma sqrt(dt): about three standard errors
BATCHED = 1e-13  # a rollout alone and in a batch: the batched products may round differently


@pytest.fixture(scope="module")
def ocp() -> ot.OCP:
    return lipm.walking_ocp()


def test_nominal_controller_reproduces_periodic_orbit_over_20_phases():
    """Zero CoP from the exact nominal start, exact discretization, no noise.

    The orbit is unstable (a velocity error grows by cosh(w T) ~ 4.53 per phase under the
    fixed-start reset), so round-off stays below 1e-9 for six phases and grows at that rate after.
    """
    ocp = lipm.walking_ocp(discretization="exact")
    orbit = lipm.nominal_orbit()
    traj = ot.simulate(ocp, ot.ConstantController(ocp), ocp.initial_state, n_phases=20, noise_scale=0.0)
    assert traj.success[0]
    growth = np.cosh(orbit.omega * orbit.step_time)
    for p in range(20):
        err = max(
            np.abs(traj.x[0, p * 35 : (p + 1) * 35] - orbit.states[:35]).max(),
            np.abs(traj.phase_end[0, p] - orbit.end).max(),
        )
        assert err < PHASE_ROUND_OFF * growth ** (p + 1) * 10
        if p < 6:
            assert err < EARLY_PHASES
    np.testing.assert_allclose(traj.phase_start[0, :6], np.tile(orbit.start, (6, 1)), atol=EARLY_PHASES)
    # World frame: the feet advance by one step length per phase and the CoM path is continuous.
    np.testing.assert_allclose(traj.frame_offset[0, 1:7, :2], np.outer(np.arange(1, 7), [0.8, 0.8]), atol=EARLY_PHASES)
    world = traj.world_states()[0]
    jumps = np.abs(np.diff(world[: 6 * 35 + 1, :2], axis=0)).max()
    assert jumps < 0.05  # no 0.8 m jumps at the footsteps


class NoiseProbe(ot.Controller):
    """Controls that differ from rollout to rollout but are known, to recover the noise."""

    def __init__(self, ocp: ot.OCP, gain: float) -> None:
        self.ocp, self.gain = ocp, gain

    def __call__(self, x: Any, k: int) -> np.ndarray:
        return -self.gain * (np.asarray(x)[..., :2] - self.ocp.parameter(k % self.ocp.N)[:2])


def realised_noise(ocp: ot.OCP, traj: ot.Trajectory) -> np.ndarray:
    m = ocp.affine_dynamics()
    x, u = traj.x[:, :-1], traj.u
    predicted = x @ m.A.T + u @ m.B.T + m.c
    actual = traj.x[:, 1:].copy()
    ends = np.arange(1, traj.n_phases + 1) * ocp.N - 1
    actual[:, ends] = traj.phase_end  # compare with the state before the reset
    return actual - predicted


def test_same_seed_same_noise_across_controllers_and_runs(ocp):
    x0 = ocp.sample_initial_states(4, 0)
    a = ot.simulate(ocp, NoiseProbe(ocp, 0.05), x0, n_phases=2, noise_scale=0.1, seed=7)
    b = ot.simulate(ocp, NoiseProbe(ocp, 0.3), x0, n_phases=2, noise_scale=0.1, seed=7)
    c = ot.simulate(ocp, NoiseProbe(ocp, 0.05), x0, n_phases=2, noise_scale=0.1, seed=7)
    d = ot.simulate(ocp, NoiseProbe(ocp, 0.05), x0, n_phases=2, noise_scale=0.1, seed=8)
    na, nb = realised_noise(ocp, a), realised_noise(ocp, b)
    np.testing.assert_allclose(na, nb, atol=ROUND_OFF)
    assert np.abs(na[..., 2:]).max() > 1e-3  # noise on the velocities
    np.testing.assert_allclose(na[..., :2], 0, atol=ROUND_OFF)  # none on the positions
    assert not np.allclose(a.x, b.x)
    np.testing.assert_array_equal(a.x, c.x)
    assert not np.allclose(a.x, d.x)
    # Noise has the OCP's scale: Sigma * s * sqrt(dt) per sample.
    assert np.std(na[..., 2:]) == pytest.approx(0.1 * np.sqrt(0.02), rel=SAMPLE_STD)


def test_batch_equals_single_rollouts(ocp):
    x0 = ocp.sample_initial_states(5, 1)
    ctrl = ot.make_solver("lqr", ocp).controller()
    batch = ot.simulate(ocp, ctrl, x0, n_phases=3, noise_scale=0.2, seed=11)
    for b in range(5):
        noise = ot.draw_noise(11, 5, 3 * 35, ocp.nw)[b : b + 1]
        single = ot.simulate(ocp, ctrl, x0[b], n_phases=3, noise_scale=0.2, noise=noise)
        np.testing.assert_allclose(single.x[0], batch.x[b], rtol=BATCHED, atol=BATCHED)
        np.testing.assert_allclose(single.u[0], batch.u[b], rtol=BATCHED, atol=BATCHED)
    # The first rollouts of a larger batch are those of a smaller one.
    larger = ot.simulate(ocp, ctrl, ocp.sample_initial_states(8, 1)[:5], n_phases=3, noise_scale=0.2, seed=11)
    np.testing.assert_array_equal(larger.x, batch.x)


class NaNOnRow(ot.Controller):
    def __init__(self, ocp: ot.OCP, row: int, at: int) -> None:
        self.ocp, self.row, self.at = ocp, row, at
        self.inner = ot.make_solver("lqr", ocp).controller()

    def __call__(self, x: Any, k: int) -> np.ndarray:
        u = self.inner(x, k)
        if k >= self.at:
            u = np.array(u, copy=True)
            u[self.row] = np.nan
        return u


def test_nan_on_one_rollout_leaves_the_others_intact(ocp):
    x0 = ocp.sample_initial_states(4, 2)
    clean = ot.simulate(ocp, ot.make_solver("lqr", ocp).controller(), x0, n_phases=2, seed=0, noise_scale=0.05)
    faulty = ot.simulate(ocp, NaNOnRow(ocp, row=1, at=40), x0, n_phases=2, seed=0, noise_scale=0.05)
    assert faulty.success.tolist() == [True, False, True, True]
    assert faulty.failed_at[1] == 40 and "non-finite" in faulty.failure[1]
    for b in (0, 2, 3):
        np.testing.assert_array_equal(faulty.x[b], clean.x[b])
    np.testing.assert_array_equal(faulty.x[1, :41], clean.x[1, :41])
    assert np.isnan(faulty.x[1, 41:]).all()
    metrics = ot.evaluate(ocp, faulty)
    assert metrics["rollout_finite"] == [True, False, True, True] and metrics["finite_rate"] == 0.75
    assert not metrics["rollout_success"][1] and metrics["cost"][1] is None
    assert "controller returned a non-finite control" in metrics["failures"]


class RaisesOnState(ot.Controller):
    def __init__(self, ocp: ot.OCP) -> None:
        self.ocp = ocp

    def __call__(self, x: Any, k: int) -> np.ndarray:
        x = np.asarray(x)
        if k == 5 and (x[..., 2] > self.ocp.parameter(5)[2] + 0.05).any():
            raise RuntimeError("solver exploded")
        return np.zeros_like(x[..., :2])


def test_raising_controller_fails_only_its_rollout_per_rollout_mode(ocp):
    x0 = np.tile(ocp.initial_state, (3, 1))
    x0[1, 2] += 0.1
    traj = ot.simulate(ocp, RaisesOnState(ocp), x0, n_phases=1, batched=False)
    assert traj.success.tolist() == [True, False, True]
    assert "RuntimeError: solver exploded" in traj.failure[1]
    batched = ot.simulate(ocp, RaisesOnState(ocp), x0[1], n_phases=1)
    assert not batched.success[0] and batched.failed_at[0] == 5


# The backends whose solvers carry their last solve into the next one (OSQP's workspace warm-starts from it, cvxpy
# keeps Clarabel's set-up): a rollout's solves follow the other rollout's (or another simulation's) on the shared
# solver, so they agree with a rollout alone to the QP tolerance; every other backend's agree bit for bit.
CARRIES_LAST_SOLVE = {"osqp-mpc": QP_TOL, "cvxpy-mpc": QP_TOL}
PER_ROLLOUT = [(name, problem) for problem in ("lipm", "point-mass-wall")
               for name in ("lqr", "osqp-mpc", "ipopt-ms", "cvxpy-mpc", "fbsde")]  # fmt: skip


def _solver(name: str, problem: str) -> ot.Solver:
    """The backend on ``problem``: short horizons; fbsde's shipped policy on the LIPM, else its untrained one."""
    ocp = ot.make_problem(problem)
    if name == "fbsde":
        return ot.make_solver(name, ocp, **({"pretrained": True} if problem == "lipm" else {}))
    return ot.make_solver(name, ocp, **({} if name == "lqr" else {"horizon": 10}))


@pytest.mark.parametrize(("name", "problem"), PER_ROLLOUT)
def test_per_rollout_simulation_works_for_every_backend_and_matches_a_rollout_alone(name, problem):
    """``batched=False`` gives each rollout a :meth:`~ocp_toolbox.Controller.fresh` controller of the same solver.

    It used to deep-copy the controller with its solver, which CasADi's objects refuse (lqr and
    osqp-mpc always, ipopt-ms after ``prepare()`` or ``solve()``). Each rollout equals the batched
    simulation of its start alone (``B = 1``, a new controller of the solver) with the same noise.
    """
    if name == "cvxpy-mpc":
        pytest.importorskip("cvxpy")
    solver = _solver(name, problem)
    ocp = solver.ocp
    if name == "ipopt-ms":  # what used to break the copy: the compiled NLPs and a solve's results on the solver
        solver.prepare()
        solver.solve(ocp.initial_state)
    x0 = np.stack([ocp.initial_state, ocp.initial_state * 1.02 + 0.01])
    noise = ot.draw_noise(5, 2, ocp.N, ocp.nw)
    per = ot.simulate(ocp, solver.controller(), x0, 1, 0.3, noise=noise, batched=False)
    for b in range(2):
        alone = ot.simulate(ocp, solver.controller(), x0[b], 1, 0.3, noise=noise[b : b + 1])
        assert per.success[b] == alone.success[0]
        assert np.array_equal(per.status[b], alone.status[0])
        tol = CARRIES_LAST_SOLVE.get(name, 0.0)
        np.testing.assert_allclose(per.x[b], alone.x[0], rtol=0, atol=tol)
        np.testing.assert_allclose(per.u[b], alone.u[0], rtol=0, atol=tol)


def test_fresh_controllers_share_the_solver_and_no_rollout_state(ocp):
    """A fresh receding-horizon controller shares its solver, not the warm starts and plans of the original."""
    ctrl = ot.make_solver("ipopt-ms", ocp, horizon=10).controller()
    ctrl(ocp.initial_state, 0)
    plan = ctrl.last_plans[0].u.copy()
    twin = ctrl.fresh()
    assert twin.solver is ctrl.solver and type(twin) is type(ctrl)
    assert twin.last_status == () and twin.last_plans == [] and ctrl.last_status != ()
    twin(ocp.initial_state + 0.01, 0)
    assert np.array_equal(ctrl.last_plans[0].u, plan)  # the original's plans are its own
    assert not np.array_equal(twin.last_plans[0].u, plan)
    lqr = ot.make_solver("lqr", ocp).controller()
    assert lqr.fresh().solver is lqr.solver and lqr.fresh().K is not lqr.K  # the default: all but solver and problem


def test_divergence_is_a_recorded_failure(ocp):
    x0 = ocp.initial_state + np.array([0, 0, 0.3, 0.3])
    traj = ot.simulate(ocp, ot.ConstantController(ocp), x0, n_phases=20, divergence_bound=5.0)
    assert not traj.success[0] and "diverged" in traj.failure[0]
    assert 0 < traj.failed_at[0] < 20 * 35


def test_wrong_shape_and_bad_arguments(ocp):
    class Wrong(ot.Controller):
        def __call__(self, x: Any, k: int) -> np.ndarray:
            return np.zeros(3)

    traj = ot.simulate(ocp, Wrong(), ocp.initial_state)
    assert not traj.success[0] and "shape" in traj.failure[0]
    with pytest.raises(ot.InvalidInputError, match="n_phases"):
        ot.simulate(ocp, Wrong(), ocp.initial_state, n_phases=0)
    with pytest.raises(ot.InvalidInputError, match="shape"):
        ot.simulate(ocp, Wrong(), np.zeros(2))
    with pytest.raises(ot.InvalidInputError, match="noise_scale"):
        ot.simulate(ocp, Wrong(), ocp.initial_state, noise_scale=-1.0)
    with pytest.raises(ot.InvalidInputError, match="callable"):
        ot.simulate(ocp, "lqr", ocp.initial_state)


def test_controls_are_clipped_and_requests_kept(ocp):
    class Push(ot.Controller):
        def __call__(self, x: Any, k: int) -> np.ndarray:
            return np.tile([0.2, -0.01], (np.asarray(x).shape[0], 1))

    traj = ot.simulate(ocp, Push(), ocp.sample_initial_states(2, 0), n_phases=1)
    np.testing.assert_allclose(traj.u[..., 0], 0.075)
    np.testing.assert_allclose(traj.u_requested[..., 0], 0.2)
    metrics = ot.evaluate(ocp, traj)
    assert metrics["max_control_violation"] == pytest.approx(0.125)
    assert metrics["control_violation_count"] == 2 * 35


def test_evaluate_cost_equals_hand_sum():
    ocp = lipm.walking_ocp(v_min=1.0)
    x0 = ocp.sample_initial_states(2, 5)
    traj = ot.simulate(ocp, ot.make_solver("lqr", ocp).controller(), x0, n_phases=2, noise_scale=0.1, seed=1)
    metrics = ot.evaluate(ocp, traj)
    ref = ocp.parameter_values
    for b in range(2):
        total = 0.0
        for k in range(70):
            x, u = traj.x[b, k], traj.u[b, k]
            total += 0.02 * (np.sum((x - ref[k % 35]) ** 2) + 100 * np.sum(u**2))
        for p in range(2):
            total += 100 * np.sum((traj.phase_end[b, p] - ref[35]) ** 2)
        assert metrics["cost"][b] == pytest.approx(total, rel=ROUND_OFF)
    # lqr is blind to v_min: rollouts that break it do not succeed, and cost_mean is over the successful ones.
    kept = [c for c, ok in zip(metrics["cost"], metrics["rollout_success"]) if ok]
    assert metrics["cost_mean"] == (pytest.approx(np.mean(kept), rel=ROUND_OFF) if kept else None)
    free = lipm.walking_ocp(cop_limit=float("inf"))
    m_free = ot.evaluate(free, ot.simulate(free, ot.make_solver("lqr", free).controller(), x0, n_phases=2, seed=1))
    assert m_free["success_rate"] == 1.0
    assert m_free["cost_mean"] == pytest.approx(np.mean(m_free["cost"]), rel=ROUND_OFF)
    # State constraint: the hand count of samples below v_min.
    v = np.concatenate([traj.x[:, 1:, 2:], traj.phase_end[:, :, 2:]], axis=1)
    assert metrics["max_state_violation"] == pytest.approx(max(0.0, (1.0 - v).max()), abs=FEW_OPERATIONS)
    json.dumps(metrics)  # plain data


def test_evaluate_reports_timing_and_statuses(ocp):
    traj = ot.simulate(ocp, ot.make_solver("lqr", ocp).controller(), ocp.initial_state, n_phases=2)
    m = ot.evaluate(ocp, traj)
    assert traj.call_time.shape == (70,) and (traj.call_time > 0).all()
    assert 0 < m["call_time_median"] <= m["call_time_p95"] <= m["call_time_p99"] <= m["call_time_max"]
    assert m["statuses"] == {"solved": 70} and m["fallback_rate"] == 0.0
    assert m["phase_end_mean"][2] == pytest.approx(traj.phase_end[0, :, 2].mean())


def test_nonlinear_problem_simulates():
    from problems import pendulum

    ocp = pendulum.swing_up_ocp()
    traj = ot.simulate(ocp, ot.ConstantController(ocp), np.array([0.1, 0.0]), n_phases=1, noise_scale=1.0, seed=0)
    # Without torque the pendulum falls from near upright.
    assert traj.success[0] and abs(traj.x[0, -1, 0]) > 1.0
