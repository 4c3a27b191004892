"""What a newcomer does first, on every backend: their own problem, time in seconds, parameters changed at run time.

The problem is a point mass with drag written as a user would (continuous dynamics, so the
default Runge-Kutta 4 step; the position target is a parameter, so that every backend takes it), in
both time structures: time-invariant (a 2 s horizon) and phased (1 s phases, a reset that
moves the target frame back). Every backend is asked the same three things:

1. single-state closed loops (``simulate(batched=False)``) equal the batched run of each start
   alone, before and after ``prepare()`` and ``solve()`` (issue 36, item 1);
2. a closed loop of ``duration=`` seconds, and a horizon in seconds refused with the sample
   count to pass instead (item 2);
3. after ``set_parameter_values``, ``evaluate`` and a plan's ``parameter_values`` price with the
   table the run used, checked against a pricing by hand with NumPy (item 3).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import ROUND_OFF

import ocp_toolbox as ot
from ocp_toolbox.errors import InvalidInputError, SolverOptionError, UnsupportedProblemError

DT = 0.1
HORIZON = 20  # samples (2 s)
BACKENDS = ["lqr", "osqp-mpc", "ipopt-ms", "fatrop-ms", "cvxpy-mpc", "fbsde"]
# A rollout alone and the same rollout among others differ by the warm start a receding QP/NLP solver carries over
# from its previous call (the solvers' tolerances), nothing where the answer does not depend on it.
DETERMINISTIC = 1e-9
WARM_STARTED = {"osqp-mpc": 1e-6, "cvxpy-mpc": 1e-6, "ipopt-ms": 1e-6, "fatrop-ms": 1e-6}


def drag_mass(phased: bool) -> ot.OCP:
    """``p' = v``, ``v' = u - 0.5 v``, costs on the distance to a target ``r``, a parameter."""
    x, u, r = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("r")
    time = {"phase_duration": 1.0} if phased else {"phase_duration": None, "horizon": 2.0}
    extra = {"reset": (np.eye(2), np.array([-0.5, 0.0]))} if phased else {}
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u - 0.5 * x[1]),
        dt=DT,
        **time,
        **extra,
        running_cost=(x[0] - r) ** 2 + 0.1 * x[1] ** 2 + 0.05 * u**2,
        terminal_cost=5.0 * (x[0] - r) ** 2 + x[1] ** 2,
        parameters=r,
        parameter_values=[1.0],
        control_bounds=([-2.0], [2.0]),
        diffusion=[[0.0], [0.2]],
        initial_state=[0.0, 0.0],
        name="drag-mass" + ("-phased" if phased else ""),
    )


def make(name: str, ocp: ot.OCP) -> ot.Solver:
    if name == "cvxpy-mpc":
        pytest.importorskip("cvxpy")
    if name == "fbsde":  # an untrained policy: the plumbing is what is tested, and it is deterministic
        return ot.make_solver(name, ocp, horizon=ocp.N)
    return ot.make_solver(name, ocp, **({} if name == "lqr" else {"horizon": HORIZON}))


def by_hand(ocp: ot.OCP, traj: ot.Trajectory, r: float) -> np.ndarray:
    """Each rollout's cost with NumPy: ``dt`` times the running cost per sample, the terminal cost per charge."""
    x, u = traj.x, traj.u
    K, N = traj.n_samples, traj.phase_length
    running = (x[:, :K, 0] - r) ** 2 + 0.1 * x[:, :K, 1] ** 2 + 0.05 * u[:, :, 0] ** 2
    total = DT * running.sum(axis=1)
    ends = traj.phase_end if not ocp.time_invariant else x[:, K][:, None]
    total += (5.0 * (ends[..., 0] - r) ** 2 + ends[..., 1] ** 2).sum(axis=1)
    assert ocp.time_invariant or ends.shape[1] == K // N
    return total


@pytest.mark.parametrize("phased", [False, True], ids=["time-invariant", "phased"])
@pytest.mark.parametrize("name", BACKENDS)
def test_single_state_loops_equal_each_start_alone_before_and_after_prepare_and_solve(name, phased):
    ocp = drag_mass(phased)
    solver = make(name, ocp)
    x0 = np.array([[0.0, 0.0], [0.3, -0.2]])
    noise = ot.draw_noise(3, 2, ocp.N, ocp.nw)
    tol = WARM_STARTED.get(name, DETERMINISTIC)
    for stage in ("fresh", "prepared", "solved"):
        if stage == "prepared":
            solver.prepare()
        if stage == "solved":
            solver.solve(x0[1])
        single = ot.simulate(ocp, solver.controller(), x0, 1, 1.0, noise=noise, batched=False)
        for b in range(2):
            alone = ot.simulate(ocp, solver.controller(), x0[b], 1, 1.0, noise=noise[b : b + 1])
            assert single.success[b] and alone.success[0], (stage, single.failure[b], alone.failure[0])
            np.testing.assert_allclose(single.u[b], alone.u[0], rtol=0, atol=tol, err_msg=stage)
            np.testing.assert_allclose(single.x[b], alone.x[0], rtol=0, atol=tol, err_msg=stage)


@pytest.mark.parametrize("name", BACKENDS)
def test_a_three_second_loop_on_a_two_second_horizon_needs_no_rebuild(name):
    ocp = drag_mass(phased=False)
    solver = make(name, ocp)
    traj = ot.simulate(ocp, solver.controller(), ocp.initial_state, duration=3.0)
    assert traj.n_samples == 30 and traj.x.shape == (1, 31, 2) and traj.success[0]
    assert traj.phase_length == 30 and traj.n_phases == 1  # one block: no reset, the terminal cost once, at 3 s
    cost = ot.evaluate(ocp, traj)["cost"][0]
    np.testing.assert_allclose(cost, by_hand(ocp, traj, 1.0)[0], rtol=ROUND_OFF * 100)
    with pytest.raises(SolverOptionError, match=r"2 s is 20 samples at dt 0.1 s; pass horizon=20"):
        ot.make_solver(name, ocp, horizon=2.0)


def test_duration_counts_whole_phases_on_a_phased_problem_and_says_what_to_pass():
    ocp = drag_mass(phased=True)
    ctrl = ot.make_solver("lqr", ocp).controller()
    traj = ot.simulate(ocp, ctrl, ocp.initial_state, duration=3.0)
    assert traj.n_phases == 3 and traj.phase_length == 10
    same = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=3)
    assert np.array_equal(traj.x, same.x)
    with pytest.raises(InvalidInputError, match=r"2.5 phases: pass duration=2 or 3 \(n_phases=2 or 3\)"):
        ot.simulate(ocp, ctrl, ocp.initial_state, duration=2.5)
    with pytest.raises(InvalidInputError, match=r"not both"):
        ot.simulate(ocp, ctrl, ocp.initial_state, 2, duration=2.0)
    with pytest.raises(InvalidInputError, match=r"0.25 s is 2.5 samples \(not a whole number\)"):
        ot.simulate(drag_mass(phased=False), ctrl, ocp.initial_state, duration=0.25)


@pytest.mark.parametrize("phased", [False, True], ids=["time-invariant", "phased"])
@pytest.mark.parametrize("name", BACKENDS)
def test_a_run_after_a_parameter_change_is_priced_with_the_parameters_it_used(name, phased):
    ocp = drag_mass(phased)
    solver = make(name, ocp)
    new = np.full((ocp.n_rows, 1), 0.4)  # a nearer target
    if name == "fbsde":  # a policy is trained for one table: it refuses, saying what to build instead
        with pytest.raises(UnsupportedProblemError, match="Build"):
            solver.set_parameter_values(new)
        traj = ot.simulate(ocp, solver.controller(), ocp.initial_state, duration=2.0, parameter_values=new)
    else:
        solver.set_parameter_values(new)
        traj = ot.simulate(ocp, solver.controller(), ocp.initial_state, duration=2.0)
    np.testing.assert_array_equal(traj.parameter_values, new)
    metrics = ot.evaluate(ocp, traj)
    np.testing.assert_allclose(metrics["cost"][0], by_hand(ocp, traj, 0.4)[0], rtol=1e-12)
    under_own = ot.evaluate(ocp, traj, parameter_values=ocp.parameter_values)["cost"][0]  # asked for: the OCP's
    np.testing.assert_allclose(under_own, by_hand(ocp, traj, 1.0)[0], rtol=1e-12)
    assert abs(under_own - metrics["cost"][0]) > 1e-3  # the two tables price this run differently
    sol = solver.solve(ocp.initial_state)
    np.testing.assert_array_equal(sol.parameter_values, ocp.parameter_values if name == "fbsde" else new)
    _, repriced = ocp.plan_cost(sol.x[0], sol.u, sol.start_sample, sol.parameter_values)
    np.testing.assert_allclose(sol.cost, repriced, rtol=1e-9)


def test_continuous_dynamics_take_one_runge_kutta_4_step_by_default():
    """No ``discretization=``: the classical RK4 step, checked against the four stages written out with NumPy."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    dt = 0.2
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.3 * x[1] + u),  # a damped pendulum
        dt=dt,
        phase_duration=None,
        horizon=1.0,
        running_cost=ca.sumsqr(x) + u**2,
    )
    assert ocp.discretization == "rk4"

    def f(s: np.ndarray, a: float) -> np.ndarray:
        return np.array([s[1], -9.81 * np.sin(s[0]) - 0.3 * s[1] + a])

    s, a = np.array([2.5, -1.0]), 0.7
    k1 = f(s, a)
    k2 = f(s + dt / 2 * k1, a)
    k3 = f(s + dt / 2 * k2, a)
    k4 = f(s + dt * k3, a)
    expected = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    got = np.asarray(ocp.step(s, a, np.zeros(0))).ravel()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-14)
    euler = s + dt * f(s, a)
    assert np.abs(got - euler).max() > 1e-2  # not Euler's step, which the default used to be
