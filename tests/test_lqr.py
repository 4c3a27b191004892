"""The ``lqr`` backend against a hand Riccati recursion, a batch least-squares solve and Monte Carlo."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import ROUND_OFF, double_integrator

import ocp_toolbox as ot
from problems import lipm

NO_FEEDFORWARD = 1e-14  # regulation to the origin: the feedforward is zero but for round-off
# The condensed least squares (up to 80 samples across resets) loses digits to its conditioning; the recursion does not.
LSTSQ_RTOL, LSTSQ_ATOL, LSTSQ_COST = 1e-7, 1e-10, 1e-10
MC_STDERRS = 4  # a Monte Carlo mean against its expectation: within 4 standard errors (seeded)


def test_against_hand_riccati():
    Q, R, Qf, dt = np.diag([1.0, 0.5]), 0.2, np.diag([10.0, 3.0]), 0.1
    ocp = double_integrator(dt=dt, T=2.0, Q=Q, R=R, Qf=Qf)
    A = np.array([[1, dt], [0, 1]])
    B = np.array([[0], [dt]])
    # Textbook recursion for sum_k (x'Qx + u'Ru) dt + x_N' Qf x_N.
    P = Qf.copy()
    gains = []
    for _ in range(ocp.N):
        K = -np.linalg.solve(R * dt + B.T @ P @ B, B.T @ P @ A)
        P = Q * dt + A.T @ P @ A + A.T @ P @ B @ K
        gains.append(K)
    gains.reverse()
    solver = ot.make_solver("lqr", ocp)
    K, k, values = solver.backward_pass(0, ocp.N)
    np.testing.assert_allclose(K, np.stack(gains), rtol=ROUND_OFF)
    np.testing.assert_allclose(k, 0, atol=NO_FEEDFORWARD)
    np.testing.assert_allclose(values[0].P, 2 * P, rtol=ROUND_OFF)  # forms are 1/2 x'Px
    x0 = np.array([1.0, -0.5])
    sol = solver.solve(x0)
    assert sol.status is ot.Status.SOLVED and sol.success
    assert sol.cost == pytest.approx(x0 @ P @ x0, rel=ROUND_OFF)
    assert solver.value(x0) == pytest.approx(x0 @ P @ x0, rel=ROUND_OFF)


def condensed_unconstrained_optimum(ocp: ot.OCP, x0: np.ndarray, start: int, H: int) -> np.ndarray:
    """Independent check: stack the plan's states as affine functions of all controls and minimise exactly."""
    nx, nu = ocp.nx, ocp.nu
    m, r = ocp.affine_dynamics(), ocp.affine_reset()
    layout = ocp.horizon_layout(start, H)
    # State j = Phi_j x0 + Gam_j U + off_j, built forward through the resets.
    Phi, Gam, off = np.eye(nx), np.zeros((nx, H * nu)), np.zeros(nx)
    rows = []  # (weight matrix, reference, Phi, Gam, off) of every quadratic state term
    run, term = ocp.quadratic_running_cost(), ocp.quadratic_terminal_cost()
    Hxx, Huu = run.hessian[:nx, :nx] * ocp.dt / 2, run.hessian[nx:, nx:] * ocp.dt / 2
    Qf = term.hessian / 2
    for j in range(H):
        i = layout.sample[j]
        rows.append((Hxx, ocp.parameter(i), Phi, Gam, off))
        Gam_next = m.A @ Gam
        Gam_next[:, j * nu : (j + 1) * nu] += m.B
        Phi, Gam, off = m.A @ Phi, Gam_next, m.A @ off + m.c
        if layout.phase_end[j]:
            rows.append((Qf, ocp.parameter(ocp.N), Phi, Gam, off))
            if j < H - 1:
                Phi, Gam, off = r.A @ Phi, r.A @ Gam, r.A @ off + r.c
    if not layout.ends_on_phase_end:
        rows.append((Qf, ocp.parameter(layout.final_sample), Phi, Gam, off))
    # Least squares: sum ||W^(1/2) (Phi x0 + Gam U + off - ref)||^2 + U' (I kron Huu) U.
    lhs, rhs = [], []
    for W, ref, Ph, Gm, of in rows:
        Wh = np.linalg.cholesky(W).T
        lhs.append(Wh @ Gm)
        rhs.append(Wh @ (ref - Ph @ x0 - of))
    lhs.append(np.kron(np.eye(H), np.linalg.cholesky(Huu).T))
    rhs.append(np.zeros(H * nu))
    U, *_ = np.linalg.lstsq(np.vstack(lhs), np.concatenate(rhs), rcond=None)
    return U.reshape(H, nu)


@pytest.mark.parametrize(("start", "horizon"), [(0, 35), (10, 60), (34, 60), (0, 80)])
def test_lipm_across_resets_equals_batch_least_squares(start, horizon):
    ocp = lipm.walking_ocp(cop_limit=np.inf)
    x0 = ocp.initial_state + np.array([0.01, -0.02, 0.2, -0.15])
    solver = ot.make_solver("lqr", ocp, horizon=horizon)
    sol = solver.solve(x0, start_sample=start)
    U = condensed_unconstrained_optimum(ocp, x0, start, horizon)
    np.testing.assert_allclose(sol.u, U, rtol=LSTSQ_RTOL, atol=LSTSQ_ATOL)
    _, cost = ocp.plan_cost(x0, U, start)
    assert sol.cost == pytest.approx(cost, rel=LSTSQ_COST)
    assert solver.value(x0, start) == pytest.approx(cost, rel=LSTSQ_COST)


def test_value_with_noise_matches_monte_carlo():
    """E[cost] of the shrinking-horizon LQR policy under noise = Riccati value + noise term."""
    ocp = lipm.walking_ocp(cop_limit=np.inf)
    solver = ot.make_solver("lqr", ocp, mode="shrinking")
    x0 = np.tile(ocp.initial_state + np.array([0, 0, 0.1, -0.1]), (4000, 1))
    traj = ot.simulate(ocp, solver.controller(), x0, n_phases=1, noise_scale=0.5, seed=3)
    costs = ot.rollout_costs(ocp, traj)[0]
    expected = solver.value(x0[0], noise_scale=0.5)
    noiseless = solver.value(x0[0])
    assert expected > noiseless * 1.5  # the noise term matters here
    stderr = costs.std() / np.sqrt(costs.size)
    assert abs(costs.mean() - expected) < MC_STDERRS * stderr


def test_controller_modes_and_batching():
    ocp = lipm.walking_ocp(cop_limit=np.inf)
    x = ocp.sample_initial_states(6, 0)
    for mode in ("receding", "shrinking"):
        ctrl = ot.make_solver("lqr", ocp, mode=mode).controller()
        batch = ctrl(x, 3)
        assert batch.shape == (6, 2) and ctrl.last_status == (ot.Status.SOLVED,) * 6
        np.testing.assert_allclose(ctrl(x[2], 3), batch[2])
    # Shrinking at sample 0 is the one-phase plan's first control.
    solver = ot.make_solver("lqr", ocp, mode="shrinking")
    np.testing.assert_allclose(solver.controller()(x[0], 0), solver.solve(x[0]).u[0], rtol=ROUND_OFF)


def test_nonlinear_problem_linearized_at_the_operating_point():
    from problems import pendulum

    ocp = pendulum.swing_up_ocp()
    solver = ot.make_solver("lqr", ocp)  # around upright, the origin
    traj = ot.simulate(ocp, solver.controller(), np.array([0.2, 0.0]), n_phases=1)
    assert traj.success[0] and abs(traj.x[0, -1, 0]) < 0.05


def test_options_are_checked():
    ocp = lipm.walking_ocp()
    with pytest.raises(ot.SolverOptionError, match="mode"):
        ot.make_solver("lqr", ocp, mode="sideways")
    with pytest.raises(ot.SolverOptionError, match="Did you mean 'mode'"):
        ot.make_solver("lqr", ocp, mdoe="receding")
    with pytest.raises(ot.SolverOptionError, match="horizon"):
        ot.make_solver("lqr", ocp, horizon=0)
    with pytest.raises(ot.InvalidInputError, match="shape"):
        ot.make_solver("lqr", ocp).solve(np.zeros(3))


def test_batch_solve():
    ocp = lipm.walking_ocp()
    solver = ot.make_solver("lqr", ocp)
    xs = ocp.sample_initial_states(3, 1)
    sol = solver.solve(xs)
    assert sol.x.shape == (3, 36, 4) and sol.u.shape == (3, 35, 2) and sol.cost.shape == (3,)
    assert sol.success.tolist() == [True] * 3
    np.testing.assert_allclose(sol.u[1], solver.solve(xs[1]).u)


# ---------------------------------------------------------------------- divergence is a status, never NaN
def test_swing_up_divergence_is_a_status_not_nan():
    """From hanging down the upright LQR policy diverges on the nonlinear cart-pole: report it, compute no NaN."""
    import warnings

    from ocp_toolbox.lq.riccati import DIVERGED
    from problems import cartpole

    ocp = cartpole.swing_up_ocp()
    x0 = ocp.initial_state
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any RuntimeWarning (overflow, invalid value in matmul) fails the test
        solver = ot.make_solver("lqr", ocp)
        # Independently: the policy's own closed loop on the model leaves every meaningful range.
        K, k, _ = solver.backward_pass(0, ocp.N)
        x, peak, states = x0.copy(), 0.0, []
        for j in range(ocp.N):
            states.append(x)
            x = np.array(ocp.step(x, K[j] @ x + k[j], ocp.parameter(j))).reshape(-1)
            if not np.all(np.abs(x) < 1e6):
                break
            peak = max(peak, float(np.abs(x).max()))
        assert not np.all(np.abs(x) < 1e6) and peak > 100.0  # it diverged within the horizon

        sol = solver.solve(x0)
        assert not sol.success and sol.status is ot.Status.NUMERICAL_ERROR
        assert np.isfinite(sol.x).all() and np.isfinite(sol.u).all() and np.isfinite(sol.cost)
        np.testing.assert_array_equal(sol.u, np.tile(ot.safe_control(ocp), (ocp.N, 1)))
        assert sol.stats["diverged_at"] >= len(states) - 1 and "diverged" in sol.stats["note"]

        ctrl = solver.controller()
        U = ctrl(np.array(states), 0)  # the diverging states, as a batch
        assert np.isfinite(U).all()
        u = ctrl(np.array([0.0, np.pi, 10 * DIVERGED, 0.0]), 0)  # a diverged state is refused, safely
        np.testing.assert_array_equal(u, ot.safe_control(ocp))
        assert ctrl.last_status == (ot.Status.INVALID_INPUT,)
        traj = ot.simulate(ocp, ctrl, x0, n_phases=1, clip_controls=False)
        assert not traj.success[0] and "diverged" in traj.failure[0]
        ran = traj.failed_at[0]  # every call before the rollout left |x| <= 100 answered a finite control
        assert ran > 0 and np.isfinite(traj.u_requested[0, :ran]).all()


def unreachable_unstable_ocp(a: float = 20.0, dt: float = 0.05, duration: float = 1.0) -> ot.OCP:
    """``x1' = a x1`` (unstable, not actuated) beside ``x2' = u``: the Riccati recursion grows like (1 + a dt)^2k."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(a * x[0], u),
        discretization="euler",  # the growth (1 + a dt)^2k is Euler's
        dt=dt,
        phase_duration=duration,
        running_cost=x[0] ** 2 + x[1] ** 2 + 0.1 * u**2,
        terminal_cost=x[0] ** 2 + x[1] ** 2,
    )


def test_riccati_divergence_is_detected_where_it_happens():
    import warnings

    from ocp_toolbox.lq.riccati import DIVERGED, RiccatiDivergenceError

    ocp = unreachable_unstable_ocp()
    H = 400  # long enough for (1 + a dt)^(2H) to pass 1e100
    # The unactuated mode's Hessian of the cost-to-go, as a scalar recursion: p_H = 2, p_j = 2 dt + A^2 p_{j+1}.
    A, p, expected = 1.0 + 20.0 * ocp.dt, 2.0, None
    for j in range(H - 1, -1, -1):
        p = 2.0 * ocp.dt + A**2 * p
        if p > DIVERGED:
            expected = j
            break
    assert expected is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solver = ot.make_solver("lqr", ocp, horizon=H)
        with pytest.raises(RiccatiDivergenceError, match="diverged") as info:
            solver.backward_pass(0, H)
        assert info.value.step == expected and isinstance(info.value, ot.OCPToolboxError)
        sol = solver.solve(np.array([0.1, -0.2]))
        assert sol.status is ot.Status.NUMERICAL_ERROR and np.isfinite(sol.u).all()
        assert sol.stats["riccati_diverged_at"] == expected
        ctrl = solver.controller()  # every phase sample's H-step problem diverges: no gains anywhere
        assert not ctrl.has_gains.any()
        u = ctrl(np.array([[0.1, -0.2], [0.0, 0.3]]), 5)
        np.testing.assert_array_equal(u, np.zeros((2, 1)))
        assert ctrl.last_status == (ot.Status.NUMERICAL_ERROR,) * 2
        # The one-phase problem (20 steps) does not diverge: same system, gains everywhere.
        short = ot.make_solver("lqr", ocp, mode="shrinking").controller()
        assert short.has_gains.all()
        assert np.isfinite(short(np.array([0.1, -0.2]), 3)).all() and short.last_status == (ot.Status.SOLVED,)


def test_shrinking_controller_has_gains_only_after_a_divergence():
    """Over one long phase the shrinking policy exists for the samples whose remaining phase is short enough."""
    import warnings

    from ocp_toolbox.lq.riccati import RiccatiDivergenceError

    ocp = unreachable_unstable_ocp(duration=20.0)  # 400 samples in the phase
    solver = ot.make_solver("lqr", ocp, mode="shrinking")
    with pytest.raises(RiccatiDivergenceError) as info:
        solver.backward_pass(0, ocp.N)
    first = info.value.step + 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = solver.controller()
        assert not ctrl.has_gains[:first].any() and ctrl.has_gains[first:].all()
        x = np.array([0.1, -0.2])
        np.testing.assert_array_equal(ctrl(x, first - 1), [0.0])
        assert ctrl.last_status == (ot.Status.NUMERICAL_ERROR,)
        K, k, _ = solver.backward_pass(first + 7, ocp.N - first - 7)  # the remaining-phase problem itself
        np.testing.assert_allclose(ctrl(x, first + 7), K[0] @ x + k[0], rtol=ROUND_OFF)
        assert ctrl.last_status == (ot.Status.SOLVED,)


def test_options_prepare_and_stats() -> None:
    ocp = lipm.walking_ocp(v_min=1.0)
    with pytest.raises(ot.SolverOptionError, match="does not use option 'warm_start': the LQR plan"):
        ot.make_solver("lqr", ocp, warm_start=False)
    with pytest.raises(ot.SolverOptionError, match="does not use option 'solver_options'"):
        ot.make_solver("lqr", ocp, solver_options={"tol": 1e-9})
    solver = ot.make_solver("lqr", ocp, horizon=60)
    spent = solver.prepare()
    assert isinstance(spent, float) and spent > 0
    sol = solver.solve(ocp.initial_state)
    assert sol.stats["iterations"] == 0 and sol.stats["solver_status"] == ""
    assert 0 < sol.stats["solver_time"] <= sol.solve_time
    # lqr ignores the velocity constraint; the violation reported is the plan's own (v >= 1 on x_1..x_H).
    assert sol.stats["violation"] == pytest.approx(max(0.0, float((1.0 - sol.x[1:, 2:]).max())), abs=ROUND_OFF)
    assert sol.stats["violation"] > 0.01
