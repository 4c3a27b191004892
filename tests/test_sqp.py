"""SQP and the real-time iteration of ``osqp-mpc`` on nonlinear problems, against references written here.

The references: ``ipopt-ms`` (an interior-point method on the multiple-shooting NLP, written
independently of the condensed QPs) on problems built for this file; the exact linear MPC on an
affine-quadratic problem; the SQP answer itself for repeated real-time iterations.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.status import Status
from problems.cartpole import stabilization_ocp

# IPOPT solves to its own tolerance (set tight below); costs agree to this, first controls to the next.
COST_TOL = 1e-6
CONTROL_TOL = 1e-4
IPOPT_TIGHT = {"tol": 1e-12, "acceptable_tol": 1e-12}


def unicycle_around_a_disc(
    horizon: float = 2.0,
    radius: float = 0.3,
    centre: tuple[float, float] = (1.0, 0.05),
    goal: tuple[float, float] = (2.0, 0.0),
    name: str = "unicycle-disc",
) -> ot.OCP:
    """A unicycle to ``goal`` past a disc of ``radius`` at ``centre``: a non-convex path constraint.

    Least-squares costs (Gauss-Newton), time-invariant, speed and turn rate in a box.
    """
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    target = ca.DM(goal)
    clearance = (x[0] - centre[0]) ** 2 + (x[1] - centre[1]) ** 2
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1]),
        dt=0.1,
        phase_duration=None,
        horizon=horizon,
        running_cost=ca.sumsqr(x[:2] - target) + 0.1 * ca.sumsqr(u),
        terminal_cost=10 * ca.sumsqr(x[:2] - target),
        control_bounds=([0.0, -2.0], [1.5, 2.0]),
        path_constraints=clearance,
        path_bounds=([radius**2], [np.inf]),
        discretization="rk4",
        initial_state=[0.0, 0.0, 0.0],
        name=name,
    )


def van_der_pol_with_a_reset() -> ot.OCP:
    """A Van der Pol oscillator in phases of 1 s with a nonlinear reset and a cost that is not least squares.

    The horizon of 15 samples crosses a phase end (terminal cost and reset inside it); the
    ``1 - cos`` term makes ``hessian="auto"`` the exact Hessian of the Lagrangian.
    """
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], 0.8 * (1 - x[0] ** 2) * x[1] - x[0] + u),
        dt=0.1,
        phase_duration=1.0,
        running_cost=2 * (1 - ca.cos(x[0])) + x[1] ** 2 + 0.1 * u**2,
        terminal_cost=5 * (x[0] ** 2 + x[1] ** 2),
        control_bounds=([-1.0], [1.0]),
        reset=ca.vertcat(0.9 * x[0], 0.5 * ca.sin(x[1])),
        discretization="rk4",
        initial_state=[1.0, -0.5],
        name="van-der-pol-reset",
    )


def _same_guess(ocp: ot.OCP, H: int):
    """A cold start both backends take: the start state held, the mid-box control (so neither starts at a kink)."""
    mid = np.where(np.isfinite(ocp.u_lb) & np.isfinite(ocp.u_ub), 0.5 * (ocp.u_lb + ocp.u_ub), 0.0)

    def guess(x0: np.ndarray, start_sample: int) -> tuple[np.ndarray, np.ndarray]:
        return np.tile(x0, (H, 1)), np.tile(mid, (H, 1))

    return guess


@pytest.mark.parametrize(
    ("build", "horizon", "asked", "hessian"),
    [
        (unicycle_around_a_disc, None, "auto", "exact"),  # least squares, but a curved row: exact
        (unicycle_around_a_disc, None, "gauss-newton", "gauss-newton"),
        (van_der_pol_with_a_reset, 15, "auto", "exact"),  # a cost that is not least squares
    ],
    ids=["unicycle-disc", "unicycle-disc-gauss-newton", "van-der-pol-reset"],
)
def test_sqp_finds_the_optimum_ipopt_finds(build, horizon, asked, hessian) -> None:
    ocp = build()
    H = horizon or ocp.default_horizon
    guess = _same_guess(ocp, H)
    sqp = ot.make_solver("osqp-mpc", ocp, horizon=H, qp_solver="daqp", initial_guess=guess, hessian=asked)
    ref = ot.make_solver("ipopt-ms", ocp, horizon=H, initial_guess=guess, solver_options=IPOPT_TIGHT)
    assert sqp.nonlinear and sqp.hessian == hessian
    sol, want = sqp.solve(ocp.initial_state), ref.solve(ocp.initial_state)
    assert want.status is Status.SOLVED
    assert sol.status is Status.SOLVED, sol.stats
    assert sol.stats["kkt_residual"] <= sqp.options.kkt_tol
    assert abs(sol.cost - want.cost) <= COST_TOL * max(1.0, abs(want.cost))
    assert np.abs(sol.u[0] - want.u[0]).max() <= CONTROL_TOL
    assert np.abs(sol.u - want.u).max() <= 1e-3
    # The plan is the model's own trajectory (defects below the tolerance) and its cost is the OCP's.
    X, cost = ocp.plan_cost(ocp.initial_state, sol.u, 0)
    assert np.abs(X - sol.x).max() <= 1e-6
    assert cost == pytest.approx(sol.cost, abs=1e-8)


def test_a_non_convex_path_constraint_is_met_by_the_converged_plan() -> None:
    ocp = unicycle_around_a_disc()
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp").solve(ocp.initial_state)
    assert sol.status is Status.SOLVED
    clearance = (sol.x[1:, 0] - 1.0) ** 2 + (sol.x[1:, 1] - 0.05) ** 2
    assert clearance.min() >= 0.3**2 - 1e-6
    assert clearance.min() <= 0.3**2 + 1e-6  # it is active: the plan goes round the disc, touching it
    assert sol.stats["violation"] <= 1e-6


def test_cartpole_sqp_equals_ipopt_across_the_phase_end() -> None:
    # H = 50 > N = 40: the terminal cost is charged inside the horizon (identity reset). IPOPT's own defaults:
    # tightened, its interior point keeps the force ~2e-7 inside its active bound and its cost rises by 2.4e-6.
    ocp = stabilization_ocp()
    sol = ot.make_solver("osqp-mpc", ocp, horizon=50, qp_solver="osqp").solve(ocp.initial_state)
    want = ot.make_solver("ipopt-ms", ocp, horizon=50).solve(ocp.initial_state)
    assert sol.status is Status.SOLVED and want.status is Status.SOLVED
    assert abs(sol.cost - want.cost) <= COST_TOL
    assert np.abs(sol.u[0] - want.u[0]).max() <= CONTROL_TOL


def parametric_double_integrator(mass: float | None) -> ot.OCP:
    """``p'' = u / m``: affine in the state and control; with ``mass=None`` the mass is a parameter (default 2)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    m = ca.SX.sym("m") if mass is None else mass
    kw = {"parameters": m, "parameter_values": [2.0]} if mass is None else {}
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u / m),
        dt=0.1,
        phase_duration=1.0,
        running_cost=ca.sumsqr(x) + 0.5 * u**2,
        terminal_cost=5 * ca.sumsqr(x),
        control_bounds=([-1.0], [1.0]),
        path_constraints=x[0],
        path_bounds=([-np.inf], [0.4]),
        initial_state=[-1.0, 1.5],
        name="double-integrator-mass",
        **kw,
    )


def test_on_an_affine_quadratic_model_the_sqp_path_is_one_qp_and_equals_the_linear_mpc() -> None:
    linear = ot.make_solver("osqp-mpc", parametric_double_integrator(2.0), qp_solver="daqp")
    assert not linear.nonlinear  # the exact condensed QP
    ocp = parametric_double_integrator(None)  # a parameter in the model: the SQP path
    sqp = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
    assert sqp.nonlinear
    x0 = ocp.initial_state
    want, sol = linear.solve(x0), sqp.solve(x0)
    assert sol.status is Status.SOLVED
    # One QP step lands on the optimum; the second linearisation only confirms the KKT conditions.
    assert sol.stats["sqp_iterations"] == 2
    assert np.abs(sol.u - want.u).max() <= 1e-9
    assert sol.cost == pytest.approx(want.cost, abs=1e-9)
    # A new mass at run time reaches the model: the same answer as a solver built on that table.
    sqp.set_parameter_values([3.0])
    built = ot.make_solver("osqp-mpc", parametric_double_integrator(3.0), qp_solver="daqp").solve(x0)
    assert np.abs(sqp.solve(x0).u - built.u).max() <= 1e-9


def test_repeated_real_time_iterations_at_a_fixed_state_converge_to_the_sqp_answer() -> None:
    ocp = unicycle_around_a_disc()
    solver = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp")
    x0 = ocp.initial_state
    want = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", kkt_tol=1e-11).solve(x0)
    assert want.status is Status.SOLVED
    ctrl = solver.controller()
    ctrl(x0 + np.array([0.2, -0.15, 0.3]), 0)  # the first call: SQP from another start
    assert ctrl.last_status == (Status.SOLVED,)
    gaps = []
    for _ in range(30):
        u = ctrl(x0, 0)  # same sample: the plan is not shifted, each call is one more SQP step
        assert ctrl.last_status == (Status.REAL_TIME_ITERATE,)
        gaps.append(float(np.abs(ctrl.last_plans[0].u - want.u).max()))
    assert gaps[0] > 1e-3  # the first iterate is still far from the answer ...
    assert gaps[-1] <= 1e-6  # ... the iterates converge to it (linearly: Gauss-Newton with an active constraint)
    assert gaps[10] < 0.1 * gaps[0]
    assert np.abs(u - want.u[0]).max() <= 1e-6


def test_rti_stabilises_the_cartpole_and_the_preparation_can_run_ahead() -> None:
    ocp = stabilization_ocp()
    solver = ot.make_solver("osqp-mpc", ocp, horizon=50, qp_solver="daqp")
    ctrl = solver.controller()
    x = ocp.initial_state.copy()
    u = ctrl(x, 0)
    for k in range(1, 60):
        x = np.asarray(ocp.step(x, u, [])).reshape(-1)
        ctrl.prepare(k)
        u = ctrl(x, k)
        stats = ctrl.last_plans[0].stats
        assert ctrl.last_status == (Status.REAL_TIME_ITERATE,)
        assert not stats["prepared_in_call"] and stats["feedback_time"] > 0
    assert np.abs(x).max() < 0.05  # upright and back at the origin after 3 s
    # Without prepare() the call does both parts, and says so.
    x = np.asarray(ocp.step(x, u, [])).reshape(-1)
    ctrl(x, 60)
    assert ctrl.last_plans[0].stats["prepared_in_call"]


def test_rti_closed_loop_cost_is_close_to_receding_ipopt() -> None:
    ocp = stabilization_ocp()
    starts = ocp.sample_initial_states(4, 1)
    costs = {}
    for name in ("osqp-mpc", "ipopt-ms"):
        opts = {"qp_solver": "daqp"} if name == "osqp-mpc" else {}
        ctrl = ot.make_solver(name, ocp, horizon=50, **opts).controller()
        traj = ot.simulate(ocp, ctrl, starts, n_phases=1, noise_scale=1.0, seed=3)
        metrics = ot.evaluate(ocp, traj)
        assert metrics["success_rate"] == 1.0
        costs[name] = metrics["cost_mean"]
        if name == "osqp-mpc":
            assert metrics["fallback_rate"] == 0.0  # REAL_TIME_ITERATE is an answer, not a fallback
    assert costs["osqp-mpc"] == pytest.approx(costs["ipopt-ms"], rel=0.01)


def test_from_hanging_down_the_terminal_guess_finds_the_swing_up_ipopt_finds() -> None:
    # Hanging at rest is a stationary point of the costs (1 - cos has zero slope there): from the 'hold' guess
    # SQP would stay; the default guess heads for the terminal cost's minimiser, as ipopt-ms's does.
    from problems.pendulum import swing_up_ocp

    ocp = swing_up_ocp()
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp").solve(ocp.initial_state)
    want = ot.make_solver("ipopt-ms", ocp).solve(ocp.initial_state)
    assert sol.status is Status.SOLVED and want.status is Status.SOLVED
    # The same cost: the swing one way or its mirror image the other (the problem is symmetric in the angle).
    assert abs(sol.cost - want.cost) <= COST_TOL * abs(want.cost)
    assert np.abs(np.abs(sol.u) - np.abs(want.u)).max() <= 1e-3


def test_the_iteration_limit_is_not_a_success() -> None:
    ocp = unicycle_around_a_disc()
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", sqp_max_iter=2).solve(ocp.initial_state)
    assert sol.status is Status.ITERATION_LIMIT
    assert sol.stats["kkt_residual"] > 1e-6
    assert "SQP stopped after 2 iterations" in sol.stats["note"]
    assert np.isfinite(sol.u).all() and (sol.u == np.clip(0.0, ocp.u_lb, ocp.u_ub)).all()  # the safe plan


def test_a_non_smooth_problem_is_refused_with_the_reason() -> None:
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=-x + u,
        dt=0.1,
        phase_duration=1.0,
        running_cost=ca.fabs(x) + u**2,
        name="kinked",
    )
    assert "osqp-mpc" not in ot.available_solvers(ocp)
    with pytest.raises(ot.UnsupportedProblemError, match=r"twice-differentiable.*running_cost of 'kinked' uses fabs"):
        ot.make_solver("osqp-mpc", ocp)


def test_bad_qp_answers_give_the_fallback_never_a_nan(monkeypatch) -> None:
    from solvers.osqp_mpc.backends import DAQPBackend, QPResult

    ocp = stabilization_ocp()
    ctrl = ot.make_solver("osqp-mpc", ocp, horizon=50, qp_solver="daqp").controller()
    x = ocp.initial_state.copy()
    u = ctrl(x, 0)
    good = ctrl.last_plans[0].u
    bad = {
        "nan": QPResult(np.full(50, np.nan), Status.SOLVED, 1, "nan"),
        "fail": QPResult(None, Status.INFEASIBLE, 1, "x"),
    }
    for k, kind in ((1, "nan"), (2, "fail")):
        monkeypatch.setattr(DAQPBackend, "solve", lambda self, q, l, u, guess=None, r=bad[kind]: r)
        x = np.asarray(ocp.step(x, u, [])).reshape(-1)
        u = ctrl(x, k)
        assert ctrl.last_status == (Status.SAFE_FALLBACK,)
        assert np.isfinite(u).all()
        assert np.allclose(u, np.clip(good[k], ocp.u_lb, ocp.u_ub))  # the kept plan's next control
    sol = ot.make_solver("osqp-mpc", ocp, horizon=50, qp_solver="daqp").solve(x)
    assert not sol.status.success and np.isfinite(sol.u).all()


def test_soft_and_terminal_rows_on_the_sqp_path_match_ipopt() -> None:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], -ca.sin(x[0]) + u),
        dt=0.1,
        phase_duration=None,
        horizon=1.5,
        running_cost=ca.sumsqr(x - ca.DM([1.0, 0.0])) + 0.1 * u**2,
        control_bounds=([-2.0], [2.0]),
        path_constraints=ca.vertcat(x[1] + 0.2 * u, x[0] ** 2),
        path_bounds=([-np.inf, -np.inf], [0.6, 0.1]),
        path_soft={1: (0.05, 0.5)},
        terminal_constraints=x[1],
        terminal_bounds=([-0.05], [0.05]),
        discretization="rk4",
        initial_state=[0.0, 0.0],
        name="pendulum-soft-terminal",
    )
    H = ocp.default_horizon
    guess = _same_guess(ocp, H)
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp", initial_guess=guess).solve(ocp.initial_state)
    want = ot.make_solver("ipopt-ms", ocp, initial_guess=guess, solver_options=IPOPT_TIGHT).solve(ocp.initial_state)
    assert sol.status is Status.SOLVED and want.status is Status.SOLVED
    assert sol.stats["soft_violation"] > 1e-3  # the soft row is used: its price is paid in the cost
    assert abs(sol.cost - want.cost) <= COST_TOL * max(1.0, abs(want.cost))
    assert np.abs(sol.u[0] - want.u[0]).max() <= CONTROL_TOL
    assert abs(sol.x[-1, 1]) <= 0.05 + 1e-6 and sol.stats["violation"] <= 1e-6


@pytest.mark.parametrize("qp_solver", ["osqp", "proxqp", "quadprog"])
def test_every_qp_solver_gives_the_sqp_answer(qp_solver) -> None:
    from solvers.osqp_mpc.backends import qp_solver_names

    if qp_solver not in qp_solver_names():
        pytest.skip(f"{qp_solver} is not installed here")
    ocp = unicycle_around_a_disc()
    want = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp").solve(ocp.initial_state)
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver=qp_solver).solve(ocp.initial_state)
    assert sol.status is Status.SOLVED
    assert abs(sol.cost - want.cost) <= COST_TOL


def test_compiled_horizon_functions_give_the_same_numbers() -> None:
    import shutil

    if not (shutil.which("gcc") or shutil.which("cc")):
        pytest.skip("no C compiler here")
    ocp = unicycle_around_a_disc(horizon=0.6)
    opts = {"qp_solver": "daqp", "hessian": "exact"}  # Gauss-Newton crawls on this short horizon's large residuals
    plain = ot.make_solver("osqp-mpc", ocp, **opts).solve(ocp.initial_state)
    fast = ot.make_solver("osqp-mpc", ocp, jit=True, **opts).solve(ocp.initial_state)
    assert fast.status is Status.SOLVED
    assert np.abs(fast.u - plain.u).max() <= 1e-12


@pytest.mark.parametrize(("nx", "nu", "H"), [(3, 1, 6), (5, 2, 7)])
def test_the_numpy_riccati_recursion_equals_the_sx_one(nx: int, nu: int, H: int) -> None:
    """Both implementations of the gains, Riccati blocks and closed-loop maps give the same numbers."""
    from ocp_toolbox.model.buffered import BufferedFunction
    from solvers.osqp_mpc.codegen import FlatFunction
    from solvers.osqp_mpc.riccati import NumpyRiccati, _riccati_inline, _riccati_layouts

    rng = np.random.default_rng(3)
    nz = nx + nu
    M = rng.standard_normal((H + 1, nz, nz))
    values = {
        "A": np.eye(nx) + 0.3 * rng.standard_normal((H, nx, nx)),
        "B": rng.standard_normal((H, nx, nu)),
        "c": rng.standard_normal((H, nx)),
        "hess": np.einsum("kij,kil->kjl", M, M) + 0.1 * np.eye(nz),
        "lin": rng.standard_normal((H + 1, nz)),
        "floor": 1e-9,
    }
    inp, out = _riccati_layouts(H, nx, nu)
    sx = FlatFunction(BufferedFunction(_riccati_inline(inp, H, nx, nu)), inp, out)(**values)
    npy = NumpyRiccati(H, nx, nu)(**values)
    for name in ("K", "T", "Quu", "qu"):
        want = out.view(sx, name)
        np.testing.assert_allclose(out.view(npy, name), want, rtol=1e-10, atol=1e-10 * np.abs(want).max(), err_msg=name)


def test_the_riccati_recursion_in_numpy_gives_the_same_plan_on_a_problem_with_rows(monkeypatch) -> None:
    """The unicycle past the disc solved with the recursion forced into NumPy (it is small: SX by default)."""
    from solvers.osqp_mpc import riccati

    ocp = unicycle_around_a_disc()
    H = ocp.default_horizon
    assert not riccati.riccati_in_numpy(H, ocp.nx, ocp.nu)
    want = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp").solve(ocp.initial_state)
    monkeypatch.setattr(riccati, "NUMPY_RICCATI_FROM", 0)
    assert riccati.riccati_in_numpy(H, ocp.nx, ocp.nu)
    sol = ot.make_solver("osqp-mpc", ocp, qp_solver="daqp").solve(ocp.initial_state)
    assert sol.status is Status.SOLVED and want.status is Status.SOLVED
    assert sol.stats["sqp_iterations"] == want.stats["sqp_iterations"]
    np.testing.assert_allclose(sol.u, want.u, rtol=0, atol=1e-9)


def test_the_default_qp_solver_is_osqp_on_linear_problems_and_daqp_on_nonlinear_ones() -> None:
    from problems import lipm
    from solvers.osqp_mpc.backends import qp_solver_names

    linear = ot.make_solver("osqp-mpc", lipm.walking_ocp())
    assert linear.qp_solver == "osqp"
    ocp = unicycle_around_a_disc()
    nonlinear = ot.make_solver("osqp-mpc", ocp)
    assert nonlinear.qp_solver == ("daqp" if "daqp" in qp_solver_names() else "osqp")
    sol = nonlinear.solve(ocp.initial_state)
    assert sol.status is Status.SOLVED and sol.stats["qp_solver"] == nonlinear.qp_solver
    assert ot.make_solver("osqp-mpc", ocp, qp_solver="osqp").qp_solver == "osqp"  # a name is taken as given
