"""Tests of the ``osqp-mpc`` and ``cvxpy-mpc`` backends (condensed linear MPC and its cvxpy comparator)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import qpsolvers
from conftest import CLIPPED, COMPARATOR_U0, QP_TOL, ROUND_OFF

import ocp_toolbox as ot
from problems import lipm, pendulum
from solvers.osqp_mpc.backends import DIRECT_BACKENDS

HAS_CVXPY = importlib.util.find_spec("cvxpy") is not None
needs_cvxpy = pytest.mark.skipif(not HAS_CVXPY, reason="cvxpy is not installed")
QP_COST = 1e-7  # osqp-mpc's cost against lqr's: flat at the optimum, so closer than the plan
CONDENSED_STATES = 1e-10  # the condensed QP's states (prediction matrices times the controls) against a rollout
CONDENSED_COST = 1e-9  # and its cost against plan_cost of the same controls
SOFT_VIOLATION = 1e-5  # the soft plans' violations, osqp-mpc's against cvxpy-mpc's
SAME_QP = 1e-9  # the controller's answer and solve's first control: the same QP solved again (daqp)


def closed_loop(ocp: ot.OCP, ctrl: ot.Controller, n_phases: int = 3, x0: np.ndarray | None = None):
    """A plain noiseless closed loop: ``x+ = step(x, u)``, reset at phase ends. Returns states and controls."""
    x = ocp.initial_state.copy() if x0 is None else np.array(x0, dtype=float)
    ctrl.reset()
    xs, us = [], []
    for k in range(n_phases * ocp.N):
        u = ctrl(x, k)
        xs.append(x.copy())
        us.append(u)
        x = np.array(ocp.step(x, u, ocp.parameter(k % ocp.N))).reshape(-1)
        if k % ocp.N == ocp.N - 1:
            x = np.array(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
    return np.array(xs), np.array(us)


def start(ocp: ot.OCP, v: float) -> np.ndarray:
    """The nominal start position with velocity ``v`` in both axes."""
    x0 = ocp.initial_state.copy()
    x0[2:] = v
    return x0


def on_orbit(ocp: ot.OCP, sample: int, dv: float) -> np.ndarray:
    """The reference state at phase sample ``sample`` with both velocities shifted by ``dv``."""
    return ocp.parameter(sample) + np.array([0.0, 0.0, dv, dv])


@pytest.fixture(scope="module")
def box_ocp() -> ot.OCP:
    return lipm.walking_ocp()


@pytest.fixture(scope="module")
def vmin_ocp() -> ot.OCP:
    return lipm.walking_ocp(v_min=1.0)


# ---------------------------------------------------------------------- registry and errors
def test_registered() -> None:
    names = ot.available_solvers()
    assert "osqp-mpc" in names
    assert ("cvxpy-mpc" in names) == HAS_CVXPY


@needs_cvxpy
def test_nonlinear_problem_is_refused_by_cvxpy_mpc_naming_the_backends_that_take_it() -> None:
    with pytest.raises(ot.UnsupportedProblemError, match="linear") as info:
        ot.make_solver("cvxpy-mpc", pendulum.swing_up_ocp())
    assert "cvxpy-mpc" in str(info.value) and "ipopt-ms" in str(info.value) and "osqp-mpc" in str(info.value)


def test_a_nonlinear_problem_goes_through_sqp() -> None:
    solver = ot.make_solver("osqp-mpc", pendulum.swing_up_ocp())
    assert solver.nonlinear and not ot.make_solver("osqp-mpc", lipm.walking_ocp()).nonlinear


def test_bad_options(box_ocp: ot.OCP) -> None:
    with pytest.raises(ot.SolverOptionError, match="daqp"):
        ot.make_solver("osqp-mpc", box_ocp, qp_solver="no-such-solver")
    with pytest.raises(ot.SolverOptionError, match="qp_solver"):
        ot.make_solver("osqp-mpc", box_ocp, qp_sovler="daqp")
    with pytest.raises(ot.SolverOptionError, match="eps"):
        ot.make_solver("osqp-mpc", box_ocp, eps=-1.0)


# ---------------------------------------------------------------------- plan conventions and the LQR reference
@pytest.mark.parametrize("horizon", [35, 60])
def test_unconstrained_equals_lqr(horizon: int) -> None:
    ocp = lipm.walking_ocp(cop_limit=float("inf"))
    mpc = ot.make_solver("osqp-mpc", ocp, horizon=horizon)
    lqr = ot.make_solver("lqr", ocp, horizon=horizon)
    rng = np.random.default_rng(0)
    for start_sample in (0, 1, 17, 25, 34):
        x0 = ocp.initial_state + rng.uniform(-0.2, 0.2, size=4)
        a, b = mpc.solve(x0, start_sample), lqr.solve(x0, start_sample)
        assert a.status is ot.Status.SOLVED
        np.testing.assert_allclose(a.u, b.u, atol=QP_TOL)
        np.testing.assert_allclose(a.x, b.x, atol=QP_TOL)
        assert a.cost == pytest.approx(b.cost, rel=QP_COST)


@pytest.mark.parametrize("qp_solver", ["osqp", "daqp"])
def test_plan_matches_plan_cost(vmin_ocp: ot.OCP, qp_solver: str) -> None:
    mpc = ot.make_solver("osqp-mpc", vmin_ocp, horizon=60, qp_solver=qp_solver)
    for start_sample in (0, 20):
        x0 = on_orbit(vmin_ocp, start_sample, 0.05)
        sol = mpc.solve(x0, start_sample)
        assert sol.status is ot.Status.SOLVED
        X, cost = vmin_ocp.plan_cost(x0, sol.u, start_sample)
        assert sol.x.shape == (61, 4) and sol.u.shape == (60, 2)
        np.testing.assert_allclose(sol.x, X, atol=CONDENSED_STATES)
        assert sol.cost == pytest.approx(cost, rel=CONDENSED_COST)
        assert (np.abs(sol.u) <= 0.075).all()
        assert (sol.x[1:, 2:] >= 1.0 - QP_TOL).all()


# ---------------------------------------------------------------------- osqp-mpc against cvxpy-mpc (and ipopt-ms)
@needs_cvxpy
@pytest.mark.parametrize("scenario", ["box", "v_min"])
def test_closed_loop_matches_cvxpy(scenario: str, box_ocp: ot.OCP, vmin_ocp: ot.OCP) -> None:
    ocp = box_ocp if scenario == "box" else vmin_ocp
    mpc = ot.make_solver("osqp-mpc", ocp, horizon=60)
    cvx = ot.make_solver("cvxpy-mpc", ocp, horizon=60)
    xs, us = closed_loop(ocp, mpc.controller())
    ctrl = cvx.controller()
    for k, x in enumerate(xs):
        u = ctrl(x, k)
        assert ctrl.last_status[0].success
        np.testing.assert_allclose(u, us[k], atol=COMPARATOR_U0, err_msg=f"sample {k}")
    assert (np.abs(us) <= 0.075 + CLIPPED).all()
    if scenario == "v_min":
        assert (xs[:, 2:] >= 1.0 - QP_TOL).all()


def _ipopt_available() -> bool:
    try:
        import solvers.ipopt_ms  # noqa: F401
    except Exception:
        return False
    return True


@pytest.mark.skipif(not _ipopt_available(), reason="the ipopt-ms backend (solvers/ipopt_ms.py) is not importable")
@pytest.mark.parametrize("scenario", ["box", "v_min"])
def test_closed_loop_matches_ipopt(scenario: str, box_ocp: ot.OCP, vmin_ocp: ot.OCP) -> None:
    ocp = box_ocp if scenario == "box" else vmin_ocp
    mpc = ot.make_solver("osqp-mpc", ocp, horizon=60, qp_solver="daqp")
    ipopt = ot.make_solver("ipopt-ms", ocp, horizon=60)
    xs, us = closed_loop(ocp, mpc.controller())
    for k in range(0, len(xs), 7):  # every 7th state of the 3-phase loop keeps IPOPT's share short
        sol = ipopt.solve(xs[k], k % ocp.N)
        assert sol.success
        np.testing.assert_allclose(sol.u[0], us[k], atol=COMPARATOR_U0, err_msg=f"sample {k}")


# ---------------------------------------------------------------------- every QP solver, one formulation
_SOLVERS = sorted(set(qpsolvers.available_solvers) | {"osqp"})
_STATES = ((0, 0.05), (12, 0.1), (30, -0.05))  # (phase sample, velocity offset from the orbit)


@pytest.fixture(scope="module")
def osqp_reference(box_ocp: ot.OCP, vmin_ocp: ot.OCP) -> dict:
    out = {}
    for scenario, ocp in (("box", box_ocp), ("v_min", vmin_ocp)):
        mpc = ot.make_solver("osqp-mpc", ocp, horizon=60)
        for st, dv in _STATES:
            sol = mpc.solve(on_orbit(ocp, st, dv), st)
            out[scenario, st] = (sol.u, sol.cost)
    return out


# Every installed solver through qpsolvers, and the ones with a direct adapter also directly.
_INTERFACES = [(s, "qpsolvers") for s in _SOLVERS] + [(s, "direct") for s in _SOLVERS if s in DIRECT_BACKENDS]


@pytest.mark.parametrize(("qp_solver", "interface"), _INTERFACES)
def test_qp_solvers_agree_with_osqp(
    qp_solver: str, interface: str, osqp_reference: dict, box_ocp: ot.OCP, vmin_ocp: ot.OCP
) -> None:
    # First control to 1e-4 and cost to 1e-5 (relative); the whole plan only to 1e-3, since interior-point
    # and first-order solvers stop short along nearly flat directions of a degenerate active set.
    # SCS, a first-order conic solver, is looser by nature.
    tol_u0, tol_plan, tol_cost = (1e-3, 1e-2, 1e-4) if qp_solver == "scs" else (1e-4, 1e-3, 1e-5)
    for scenario, ocp in (("box", box_ocp), ("v_min", vmin_ocp)):
        mpc = ot.make_solver("osqp-mpc", ocp, horizon=60, qp_solver=qp_solver, interface=interface)
        for st, dv in _STATES:
            sol = mpc.solve(on_orbit(ocp, st, dv), st)
            assert sol.success, (scenario, st, sol.status, sol.stats)
            ref_u, ref_cost = osqp_reference[scenario, st]
            np.testing.assert_allclose(sol.u[0], ref_u[0], atol=tol_u0, err_msg=f"{scenario} {st}")
            np.testing.assert_allclose(sol.u, ref_u, atol=tol_plan, err_msg=f"{scenario} {st}")
            assert sol.cost == pytest.approx(ref_cost, rel=tol_cost)
            assert (np.abs(sol.u) <= 0.075).all()


# ---------------------------------------------------------------------- infeasibility
@pytest.mark.parametrize("qp_solver", ["osqp", "daqp", "proxqp", "quadprog"])
@pytest.mark.parametrize("horizon", [35, 60])
def test_infeasible_start_gives_soft_fallback(vmin_ocp: ot.OCP, qp_solver: str, horizon: int) -> None:
    mpc = ot.make_solver("osqp-mpc", vmin_ocp, horizon=horizon, qp_solver=qp_solver)
    sol = mpc.solve(start(vmin_ocp, 1.368))
    assert sol.status is ot.Status.SOFT_FALLBACK and sol.success
    assert np.isfinite(sol.x).all() and np.isfinite(sol.u).all() and np.isfinite(sol.cost)
    assert (np.abs(sol.u) <= 0.075).all()
    assert 0.05 < sol.stats["violation"] < 0.5
    # The reported violation is the plan's own.
    assert sol.stats["violation"] == pytest.approx(max(0.0, float((1.0 - sol.x[1:, 2:]).max())), abs=QP_TOL)
    ctrl = mpc.controller()
    u = ctrl(start(vmin_ocp, 1.368), 0)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    assert np.isfinite(u).all() and (np.abs(u) <= 0.075).all()


@pytest.mark.parametrize("v", [1.468, 1.568, 1.668])
def test_feasible_starts_solve_hard(vmin_ocp: ot.OCP, v: float) -> None:
    for qp_solver in ("osqp", "daqp"):
        sol = ot.make_solver("osqp-mpc", vmin_ocp, qp_solver=qp_solver).solve(start(vmin_ocp, v))
        assert sol.status is ot.Status.SOLVED, (qp_solver, sol.stats)
        assert sol.stats["violation"] <= QP_TOL


@needs_cvxpy
def test_cvxpy_soft_fallback_matches(vmin_ocp: ot.OCP) -> None:
    x0 = start(vmin_ocp, 1.368)
    a = ot.make_solver("osqp-mpc", vmin_ocp, qp_solver="daqp").solve(x0)
    b = ot.make_solver("cvxpy-mpc", vmin_ocp).solve(x0)
    assert a.status is b.status is ot.Status.SOFT_FALLBACK
    np.testing.assert_allclose(a.u, b.u, atol=COMPARATOR_U0)
    assert a.stats["violation"] == pytest.approx(b.stats["violation"], abs=SOFT_VIOLATION)


# ---------------------------------------------------------------------- controller details
def test_controller_batch_and_invalid_rows(box_ocp: ot.OCP) -> None:
    mpc = ot.make_solver("osqp-mpc", box_ocp, qp_solver="daqp")
    ctrl = mpc.controller()
    X = np.stack([box_ocp.initial_state, start(box_ocp, 1.4), np.full(4, np.nan)])
    U = ctrl(X, 3)
    assert U.shape == (3, 2) and np.isfinite(U).all()
    assert ctrl.last_status[2] is ot.Status.INVALID_INPUT
    np.testing.assert_allclose(U[0], mpc.solve(X[0], 3).u[0], atol=SAME_QP)
    np.testing.assert_allclose(U[1], ctrl(X[1], 3), atol=SAME_QP)
    with pytest.raises(ot.InvalidInputError):
        ctrl(np.zeros(3), 0)


def test_prepare_sets_up_every_offset(box_ocp: ot.OCP, vmin_ocp: ot.OCP) -> None:
    mpc = ot.make_solver("osqp-mpc", box_ocp, horizon=60, qp_solver="daqp")
    spent = mpc.prepare()
    assert isinstance(spent, float) and spent > 0
    assert mpc.build_count == box_ocp.N  # one QP per phase offset (no path constraints: no soft QP)
    # A control call only updates vectors: the prepared matrices are the ones used afterwards.
    P = mpc.qp(5).P
    ctrl = mpc.controller()
    ctrl(box_ocp.initial_state, 5)
    assert mpc.qp(5).P is P and mpc.build_count == box_ocp.N
    # With path constraints the soft QPs are set up too: a closed loop that needs them compiles nothing.
    soft = ot.make_solver("osqp-mpc", vmin_ocp, horizon=35)
    soft.prepare()
    assert soft.build_count == 2 * vmin_ocp.N
    ctrl = soft.controller()
    ctrl(start(vmin_ocp, 1.368), 0)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,) and soft.build_count == 2 * vmin_ocp.N


def test_control_plan_is_the_plan_without_its_states(vmin_ocp: ot.OCP) -> None:
    mpc = ot.make_solver("osqp-mpc", vmin_ocp, horizon=60, qp_solver="daqp")
    for x0, k in ((on_orbit(vmin_ocp, 12, 0.05), 12), (start(vmin_ocp, 1.368), 0)):
        U, status, stats, _ = mpc.control_plan(x0, k + 2 * vmin_ocp.N)  # a global sample index is fine
        sol = mpc.solve(x0, k)
        assert U.shape == (60, 2) and status is sol.status
        np.testing.assert_allclose(U, sol.u, atol=ROUND_OFF)
        assert stats["violation"] == pytest.approx(sol.stats["violation"], abs=ROUND_OFF)
    assert sol.status is ot.Status.SOFT_FALLBACK
    # The shared stats keys, and the soft re-solve's own beside them.
    assert sol.stats["iterations"] == sol.stats["hard_iterations"] + sol.stats["soft_iterations"]
    assert sol.stats["solver_status"] == sol.stats["soft_solver_status"] and sol.stats["solver_time"] > 0


def test_a_failed_solve_is_the_safe_plan(box_ocp: ot.OCP) -> None:
    starved = ot.make_solver("osqp-mpc", box_ocp, max_iter=1, eps=1e-12)
    x0 = start(box_ocp, 1.4)
    sol = starved.solve(x0)
    assert sol.status is ot.Status.ITERATION_LIMIT and sol.warm_start is None
    np.testing.assert_array_equal(sol.u, np.zeros((box_ocp.N, 2)))  # zero is inside the CoP box
    X, cost = box_ocp.plan_cost(x0, sol.u)
    np.testing.assert_array_equal(sol.x, X)
    assert sol.cost == cost and "safe control" in sol.stats["note"]
    assert sol.stats["solver_status"] == "maximum iterations reached" and sol.stats["iterations"] == 1


def test_noisy_closed_loop_with_state_constraint_never_needs_the_safe_fallback():
    """Noise pushes states where the hard QP is infeasible; the soft QP must then always be solved.

    (With OSQP also on the soft QP its ADMM hit the iteration limit on these nearly-LP problems and the
    controller fell back to the safe control; the soft re-solve now goes to an active-set solver.)
    """
    ocp = lipm.walking_ocp(cop_limit=0.15, v_min=1.0)
    ctrl = ot.make_solver("osqp-mpc", ocp, horizon=60).controller()
    traj = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=8, noise_scale=0.1, seed=0)
    statuses = ot.evaluate(ocp, traj)["statuses"]
    assert traj.success[0] and statuses.get("soft-constraint fallback", 0) > 0
    assert "safe fallback" not in statuses


def test_osqp_polishing_notes_are_not_printed_and_stdout_comes_back(capfd):
    """OSQP prints "Polishing not needed ..." even when not verbose (here on most calls): none may reach the user.

    ``capfd`` sees both ``sys.stdout`` and file descriptor 1; a print after the closed loop must get through.
    """
    ocp = lipm.walking_ocp()
    ctrl = ot.make_solver("osqp-mpc", ocp, horizon=60).controller()
    traj = ot.simulate(ocp, ctrl, ocp.initial_state, n_phases=1, noise_scale=0.0, seed=0)
    assert traj.success[0]
    print("after the loop")
    out = capfd.readouterr().out
    assert "olish" not in out and out == "after the loop\n"


@pytest.mark.skipif("daqp" not in DIRECT_BACKENDS, reason="daqp is not installed")
def test_daqp_without_a_linear_term_answers_as_with_a_zero_one_and_refuses_a_new_one():
    """Set up with ``q=None``, DAQP keeps no linear term: the same answers as with ``q = 0``, bit for bit.

    A random box-and-rows QP (not a problem of this repository), 50 random bounds; ``solve``
    with a linear term must then refuse (DAQP would ignore it), and an adapter without
    ``bounds_form`` must refuse ``q=None`` at set-up.
    """
    from ocp_toolbox.errors import SolverOptionError
    from solvers.osqp_mpc.backends import QPData, QPSettings, make_backend

    rng = np.random.default_rng(7)
    n, m = 12, 5
    L = rng.standard_normal((n, n))
    P, C = L @ L.T + n * np.eye(n), rng.standard_normal((m, n))
    lb, ub, l, u = -np.ones(n), np.ones(n), -np.ones(m), np.ones(m)
    settings = QPSettings(eps=1e-9, max_iter=100, options={})
    zero = make_backend("daqp", "direct", QPData(P, np.zeros(n), lb, ub, C, l, u), settings)
    none = make_backend("daqp", "direct", QPData(P, None, lb, ub, C, l, u), settings)
    solved = 0
    for _ in range(50):
        lower = rng.uniform(-1.0, 0.5, n + m)  # mostly feasible, with several bounds binding
        upper = lower + rng.uniform(0.2, 1.5, n + m)
        a, b = zero.solve_bounds(lower, upper), none.solve_bounds(lower, upper)
        assert a.status is b.status and a.iterations == b.iterations
        if a.z is not None:
            np.testing.assert_array_equal(a.z, b.z)
            solved += 1
    assert solved >= 25
    with pytest.raises(SolverOptionError, match="solve_bounds"):
        none.solve(rng.standard_normal(n), l, u)
    with pytest.raises(SolverOptionError, match="bounds_form"):
        make_backend("osqp", "direct", QPData(P, None, lb, ub, C, l, u), settings)


@pytest.mark.parametrize("problem", ["lipm-vmin", "point-mass-wall"])
def test_daqp_about_the_minimiser_equals_the_plain_qp(problem, monkeypatch):
    """DAQP's QPs posed about the unconstrained minimiser (bounds only move) give the plain QP's closed loop.

    On the LIPM with its velocity row and on the point mass against a wall (rows binding); the
    plain form is the same solver with the minimiser form switched off.
    """
    from problems import point_mass
    from solvers.osqp_mpc.qp_workspace import QPWorkspace

    ocp = lipm.walking_ocp(v_min=1.0) if problem == "lipm-vmin" else point_mass.wall_ocp()
    x0 = ocp.sample_initial_states(3, 1)
    shifted = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
    traj = ot.simulate(ocp, shifted.controller(), x0, n_phases=2, noise_scale=0.1, seed=3)
    offsets = range(ocp.n_offsets)
    assert all(shifted.qp_offset(i).minimiser is not None for i in offsets)
    monkeypatch.setattr(QPWorkspace, "_minimiser_form", lambda self, qp: None)
    plain = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
    ref = ot.simulate(ocp, plain.controller(), x0, n_phases=2, noise_scale=0.1, seed=3)
    assert all(plain.qp_offset(i).minimiser is None for i in offsets)
    np.testing.assert_allclose(traj.u, ref.u, atol=1e-9)
    assert [list(s) for s in traj.status] == [list(s) for s in ref.status]
