"""The problem layer: LIPM model against its closed form, structure queries, validation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import EARLY_PHASES, FEW_OPERATIONS, PHASE_ROUND_OFF, ROUND_OFF, SAME_STEPS

import ocp_toolbox as ot
from problems import lipm, pendulum

CLOSED_FORM = 1e-14  # the orbit's numbers against the same closed form written here
FINE_GRID_MIN = 1e-7  # the minimum velocity sampled every 1e-4 s misses the true one by O((w h)^2 v / 8)
FINITE_DIFFERENCE = 1e-6  # a central second difference with h = 1e-4: truncation O(h^2), round-off O(eps / h^2)
FIRST_PHASE = 1e-13  # the first phase along the orbit, before the instability has grown the round-off
TAYLOR_REMAINDER = 0.05  # the dt^3 term against the dt^2 term of one Euler step at dt = 0.02
ORDER_RATIO = 0.1  # the ratio of errors at halved steps approaches 2**order only as dt -> 0
FIRST_ORDER_IN_DT = 0.1  # an rk4 step's Jacobian against its first-order term in dt = 0.05


def step_np(ocp: ot.OCP, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array(ocp.step(x, u, ocp.parameter(0))).reshape(-1)  # the LIPM's model uses no parameters


# ------------------------------------------------------------------ the LIPM against theory
def test_nominal_orbit_closed_form():
    """The orbit from its defining numbers: g = 9.81, z = 1 m, step L = 0.8 m, step time T = 0.7 s, dt = 0.02 s."""
    orbit = lipm.nominal_orbit()
    g, z, L, T, dt = 9.81, 1.0, 0.8, 0.7, 0.02
    w = np.sqrt(g / z)
    # Zero CoP from c(0) = -L/2 to c(T) = L/2: c(t) = -L/2 cosh(w t) + v0/w sinh(w t) ends at L/2 iff
    # v0 = (L w / 2) coth(w T / 2) (the reference of docs/design.md, "The paper's problem").
    v0 = (L * w / 2) / np.tanh(w * T / 2)
    assert orbit.v0 == pytest.approx([v0, v0], rel=CLOSED_FORM)
    np.testing.assert_allclose(orbit.start, [-L / 2, -L / 2, v0, v0], atol=FEW_OPERATIONS)
    np.testing.assert_allclose(orbit.end, [L / 2, L / 2, v0, v0], atol=ROUND_OFF)
    # Energy conservation, v^2 - w^2 c^2 = v0^2 - w^2 (L/2)^2, puts the minimum velocity at c = 0 (mid-step):
    # v_min = sqrt(v0^2 - w^2 c0^2) with c0 = L/2, and v(t) = v_min cosh(w (t - T/2)) around it.
    v_min = np.sqrt(v0**2 - w**2 * (L / 2) ** 2)
    fine = orbit.state(np.linspace(0, T, 7001))
    assert fine[:, 2].min() == pytest.approx(v_min, abs=FINE_GRID_MIN)
    assert v_min < 1.0  # the orbit dips below 1 m/s mid-step, so v_min = 1 binds
    # The grid's nearest sample is at most dt/2 from mid-step: its minimum lies in [v_min, v_min cosh(w dt / 2)].
    grid_min = orbit.states[:, 2].min()
    assert v_min <= grid_min <= v_min * np.cosh(w * dt / 2) + ROUND_OFF
    # It solves c'' = w^2 c (zero CoP): check by finite differences.
    t = np.linspace(0.1, 0.6, 11)
    h = 1e-4
    acc = (orbit.state(t + h)[:, 0] - 2 * orbit.state(t)[:, 0] + orbit.state(t - h)[:, 0]) / h**2
    np.testing.assert_allclose(acc, w**2 * orbit.state(t)[:, 0], rtol=FINITE_DIFFERENCE, atol=FINITE_DIFFERENCE)


def test_nominal_orbit_keywords_shared_with_walking_ocp():
    kw = {"step_length": (0.6, 0.2), "step_time": 0.6, "cop_limit": 0.1}
    orbit = lipm.nominal_orbit(**kw)
    ocp = lipm.walking_ocp(**kw)
    np.testing.assert_allclose(ocp.initial_state, orbit.start)
    np.testing.assert_allclose(ocp.parameter(ocp.N), orbit.end, atol=ROUND_OFF)
    with pytest.raises(ot.ProblemDefinitionError, match="unknown keyword"):
        lipm.nominal_orbit(step_lenght=0.5)


def test_exact_discretization_reproduces_periodic_orbit():
    """Zero CoP from the nominal start follows the closed-form orbit, phase after phase.

    The orbit is unstable: under the fixed-start reset a velocity error grows by
    cosh(w T) ~ 4.53 per phase, so round-off (~1e-15) stays below 1e-9 for the first
    phases and then grows at exactly that rate.
    """
    ocp = lipm.walking_ocp(discretization="exact")
    orbit = lipm.nominal_orbit()
    growth = np.cosh(orbit.omega * orbit.step_time)
    x = ocp.initial_state.copy()
    errors = []
    for phase in range(20):
        worst = 0.0
        for k in range(ocp.N):
            worst = max(worst, np.abs(x - orbit.states[k]).max())
            x = step_np(ocp, x, np.zeros(2))
        worst = max(worst, np.abs(x - orbit.end).max())
        errors.append(worst)
        if phase < 6:
            assert worst < EARLY_PHASES
        assert worst < PHASE_ROUND_OFF * growth ** (phase + 1) * 10
        x = np.array(ocp.reset(x, ocp.parameter(ocp.N))).reshape(-1)
    assert errors[0] < FIRST_PHASE


def test_euler_local_error_matches_taylor_term():
    """One Euler step misses the exact step by dt^2/2 * xddot, to third order."""
    ocp_e = lipm.walking_ocp()
    ocp_x = lipm.walking_ocp(discretization="exact")
    x = ocp_e.initial_state + np.array([0.05, -0.02, 0.1, -0.1])
    u = np.array([0.03, -0.04])
    w2 = 9.81
    xdot = np.array(ocp_e.continuous_dynamics(x, u, ocp_e.parameter(0))).reshape(-1)
    xddot = np.concatenate([xdot[2:], w2 * xdot[:2]])  # d/dt [v, w^2 (c - p)] with p constant
    predicted = 0.5 * ocp_e.dt**2 * xddot
    err = step_np(ocp_x, x, u) - step_np(ocp_e, x, u)
    np.testing.assert_allclose(err, predicted, rtol=TAYLOR_REMAINDER)


@pytest.mark.parametrize(("method", "order"), [("euler", 1), ("rk4", 4)])
def test_global_error_order(method, order):
    """Halving dt divides the end-of-phase error by 2**order."""
    errors = []
    for dt in (0.02, 0.01, 0.005):
        ocp = lipm.walking_ocp(dt=dt, discretization=method)
        x = ocp.initial_state.copy()
        for _ in range(ocp.N):
            x = step_np(ocp, x, np.zeros(2))
        errors.append(np.abs(x - lipm.nominal_orbit(dt=dt).end).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 2.0**order, rtol=ORDER_RATIO)


def test_lipm_structure():
    ocp = lipm.walking_ocp()
    assert ocp.nx == 4 and ocp.nu == 2 and ocp.N == 35 and ocp.dt == 0.02
    assert ocp.is_linear()
    m = ocp.affine_dynamics()
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [9.81 * np.eye(2), np.zeros((2, 2))]])
    Bc = np.vstack([np.zeros((2, 2)), -9.81 * np.eye(2)])
    np.testing.assert_allclose(m.A, np.eye(4) + 0.02 * Ac, atol=FEW_OPERATIONS)
    np.testing.assert_allclose(m.B, 0.02 * Bc, atol=FEW_OPERATIONS)
    np.testing.assert_allclose(m.c, 0, atol=FEW_OPERATIONS)
    f, G = ocp.control_affine()
    np.testing.assert_allclose(np.array(G(np.ones(4))), Bc)
    np.testing.assert_allclose(ocp.control_cost_matrix(), 100 * np.eye(2))
    run = ocp.quadratic_running_cost()
    np.testing.assert_allclose(run.hessian, 2 * np.diag([1, 1, 1, 1, 100, 100]))
    ref = ocp.parameter(3)
    np.testing.assert_allclose(np.array(run.linear(ref)).reshape(-1), np.concatenate([-2 * ref, [0, 0]]))
    term = ocp.quadratic_terminal_cost()
    np.testing.assert_allclose(term.hessian, 200 * np.eye(4))
    reset = ocp.affine_reset()
    np.testing.assert_allclose(reset.A, np.diag([0, 0, 1, 1]))
    np.testing.assert_allclose(reset.c, [-0.4, -0.4, 0, 0])
    fixed_step = lipm.walking_ocp(reset="fixed_step").affine_reset()
    np.testing.assert_allclose(fixed_step.A, np.eye(4))
    np.testing.assert_allclose(fixed_step.c, [-0.8, -0.8, 0, 0])
    np.testing.assert_allclose(ocp.diffusion, np.diag([0, 0, 1, 1]))
    np.testing.assert_allclose(lipm.walking_ocp(noise_scale=0.5).diffusion, np.diag([0, 0, 0.5, 0.5]))
    np.testing.assert_allclose(ocp.u_ub, [0.075, 0.075])
    np.testing.assert_allclose(lipm.walking_ocp(cop_limit=0.15).u_ub, [0.15, 0.15])
    con = lipm.walking_ocp(v_min=1.0)
    assert con.nh == 2
    np.testing.assert_allclose(con.h_lb, [1, 1])


def test_pendulum_structure():
    ocp = pendulum.swing_up_ocp()
    assert not ocp.has_affine_dynamics
    with pytest.raises(ot.UnsupportedProblemError, match="nonlinear.*available_solvers"):
        ocp.affine_dynamics("osqp-mpc")
    f, G = ocp.control_affine()
    np.testing.assert_allclose(np.array(G(np.array([0.3, 0.1]))).reshape(-1), [0.0, 1.0])
    np.testing.assert_allclose(ocp.control_cost_matrix(), [[0.05]])
    with pytest.raises(ot.UnsupportedProblemError, match="quadratic"):
        ocp.quadratic_running_cost("osqp-mpc")
    lin = ocp.linearize(np.zeros(2), np.zeros(1))
    # Upright: theta'' = (g/l) theta - b theta' + u, rk4 of it to first order in dt.
    assert lin.A[1, 0] == pytest.approx(9.81 * 0.05, rel=FIRST_ORDER_IN_DT)


def test_non_control_affine_is_refused():
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    ocp = ot.OCP(states=x, controls=u, dynamics=ca.sin(u), dt=0.1, phase_duration=1.0, running_cost=x**2 + u**2)
    with pytest.raises(ot.UnsupportedProblemError, match="control-affine"):
        ocp.control_affine("fbsde")
    cross = ot.OCP(states=x, controls=u, dynamics=u, dt=0.1, phase_duration=1.0, running_cost=x * u + u**2)
    with pytest.raises(ot.UnsupportedProblemError, match="q\\(x, p\\) \\+ u\\^T R u"):
        cross.control_cost_matrix("fbsde")
    no_r = ot.OCP(states=x, controls=u, dynamics=u, dt=0.1, phase_duration=1.0, running_cost=x**2)
    with pytest.raises(ot.UnsupportedProblemError, match="positive-definite"):
        no_r.control_cost_matrix("fbsde")
    concave = ot.OCP(states=x, controls=u, dynamics=u, dt=0.1, phase_duration=1.0, running_cost=-(x**2) + u**2)
    with pytest.raises(ot.UnsupportedProblemError, match="convex"):
        concave.quadratic_running_cost("osqp-mpc")


def test_plan_cost_hand_sum_across_reset():
    ocp = lipm.walking_ocp()
    rng = np.random.default_rng(1)
    H, start = 12, 30  # crosses the phase end after 5 steps
    U = rng.uniform(-0.05, 0.05, (H, 2))
    X, cost = ocp.plan_cost(ocp.initial_state, U, start)
    x, total = ocp.initial_state.copy(), 0.0
    ref = ocp.parameter_values
    for j in range(H):
        i = (start + j) % 35
        total += 0.02 * (np.sum((x - ref[i]) ** 2) + 100 * np.sum(U[j] ** 2))
        x = step_np(ocp, x, U[j])
        if i == 34:
            total += 100 * np.sum((x - ref[35]) ** 2)
            x = np.concatenate([[-0.4, -0.4], x[2:]])
        np.testing.assert_allclose(X[j + 1], x, atol=SAME_STEPS)
    total += 100 * np.sum((x - ref[(start + H) % 35]) ** 2)
    assert cost == pytest.approx(total, rel=ROUND_OFF)


def test_plan_cost_ending_on_phase_end_charges_terminal_once():
    ocp = lipm.walking_ocp()
    U = np.zeros((35, 2))
    X, cost = ocp.plan_cost(ocp.initial_state, U, 0)
    stage = sum(0.02 * np.sum((X[j] - ocp.parameter(j)) ** 2) for j in range(35))
    assert cost == pytest.approx(stage + 100 * np.sum((X[35] - ocp.parameter(35)) ** 2), rel=ROUND_OFF)
    assert X[35][0] > 0.3  # the last state is before the reset


@pytest.mark.parametrize(("start", "H"), [(0, 35), (30, 12), (34, 1), (10, 80), (5, 3)])
def test_horizon_layout_states_the_rule(start, H):
    """The layout's arrays from first principles: phase ends where the phase sample is N - 1."""
    ocp = lipm.walking_ocp()
    N = ocp.N
    layout = ocp.horizon_layout(start, H)
    samples = [(start + j) % N for j in range(H)]
    ends = [i == N - 1 for i in samples]
    assert layout.sample.tolist() == samples == layout.stage_row.tolist()
    assert layout.terminal_row.tolist() == [N if e else -1 for e in ends]
    assert layout.reset.tolist() == [e and j < H - 1 for j, e in enumerate(ends)]
    assert layout.final_row == (-1 if ends[-1] else samples[-1] + 1)
    # x_j's row: after a reset (phase start) 0; at the horizon's end the phase end N when it ends one.
    assert layout.state_row.tolist() == [start, *samples[1:], samples[-1] + 1]
    assert layout.final_sample == layout.state_row[-1] and layout.ends_on_phase_end == ends[-1]
    # The walk applies it: record what it charges, with which row, in which order.
    charged = []
    layout.walk(
        0.0,
        control=lambda j, x: 0.0,
        step=lambda j, x, u: x,
        reset=lambda j, x: x,
        stage=lambda j, x, u, row: charged.append(("stage", j, row)) or 0.0,
        terminal=lambda j, x, row: charged.append(("terminal", j, row)) or 0.0,
    )
    expected = []
    for j in range(H):
        expected.append(("stage", j, samples[j]))
        if ends[j]:
            expected.append(("terminal", j, N))
    if not ends[-1]:
        expected.append(("terminal", H, samples[-1] + 1))
    assert charged == expected


def test_check_state_and_sampling():
    ocp = lipm.walking_ocp()
    with pytest.raises(ot.InvalidInputError, match=r"shape \(4,\)"):
        ocp.check_state(np.zeros(3))
    with pytest.raises(ot.InvalidInputError, match="NaN or inf"):
        ocp.check_state([0, 0, np.nan, 0])
    assert ocp.check_state(np.zeros((5, 4)), batch=True).shape == (5, 4)
    xs = ocp.sample_initial_states(1000, 3)
    np.testing.assert_allclose(xs[:, :2], -0.4)
    assert np.abs(xs[:, 2:] - ocp.initial_state[2:]).max() <= 0.3
    assert np.abs(xs[:, 2:] - ocp.initial_state[2:]).max() > 0.29
    np.testing.assert_array_equal(xs, ocp.sample_initial_states(1000, 3))


# ------------------------------------------------------------------ validation
def _base(**over):
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 2)
    kw = {
        "states": x,
        "controls": u,
        "dynamics": ca.vertcat(x[1], u),
        "dt": 0.1,
        "phase_duration": 1.0,
        "running_cost": ca.sumsqr(x - p) + u**2,
        "parameters": p,
        "parameter_values": np.zeros(2),
    }
    kw.update({k: (v(x, u, p) if callable(v) else v) for k, v in over.items()})
    return kw


BAD_DEFINITIONS = {
    "dynamics of wrong size": ({"dynamics": lambda x, u, p: x[0]}, "dynamics must have shape"),
    "cost not scalar": ({"running_cost": lambda x, u, p: x}, "scalar"),
    "undeclared symbol": ({"running_cost": lambda x, u, p: ca.sumsqr(x) + ca.SX.sym("q") * u}, "does not declare"),
    "dynamics using a symbol not declared": (
        {"dynamics": lambda x, u, p: ca.vertcat(x[1], u + ca.SX.sym("mass"))},
        "does not declare",
    ),
    "terminal cost using controls": ({"terminal_cost": lambda x, u, p: u**2}, "uses the controls"),
    "lower above upper": ({"control_bounds": ([1.0], [-1.0])}, "exceeds upper"),
    "NaN bound": ({"control_bounds": ([np.nan], [1.0])}, "NaN"),
    "bounds wrong length": ({"control_bounds": ([-1.0, -1.0], [1.0, 1.0])}, "shape"),
    "inf in diffusion": ({"diffusion": np.array([[0.0], [np.inf]])}, "inf"),
    "diffusion wrong rows": ({"diffusion": np.ones((3, 1))}, "diffusion"),
    "dt does not divide phase": ({"dt": 0.3}, "whole number of samples"),
    "negative dt": ({"dt": -0.1}, "positive"),
    "NaN dt": ({"dt": np.nan}, "NaN"),
    "parameter table wrong shape": ({"parameter_values": np.zeros((5, 2))}, "parameter_values must have shape"),
    "parameters without values": ({"parameter_values": None}, "parameter_values is missing"),
    "path constraint without bounds": ({"path_constraints": lambda x, u, p: x[1]}, "without path_bounds"),
    "path bounds without constraint": ({"path_bounds": ([0.0], [1.0])}, "without path_constraints"),
    "terminal constraint using controls": (
        {"terminal_constraints": lambda x, u, p: u, "terminal_bounds": ([0.0], [1.0])},
        "uses the controls .u.*no control is applied",
    ),
    "reset wrong shape": ({"reset": (np.eye(3), np.zeros(3))}, "reset"),
    "reset wrong type": ({"reset": "identity"}, "reset must be"),
    "unknown discretization": ({"discretization": "midpoint"}, "unknown discretization"),
    "exact on nonlinear": ({"dynamics": lambda x, u, p: ca.vertcat(x[1], ca.sin(x[0]) + u)}, None),
    "states not symbols": ({"states": lambda x, u, p: 2 * x}, "plain symbols"),
    "duplicate symbol names": ({"controls": lambda x, u, p: ca.SX.sym("x", 2)[0:1]}, "plain symbols|appears in"),
    "MX symbols": ({"states": ca.MX.sym("x", 2)}, "SX"),
    "names wrong length": ({"state_names": ["a"]}, "state_names must have 2 entries"),
    "negative spread": ({"initial_spread": [-1.0, 0.0]}, "non-negative"),
    "non-finite constant in cost": ({"running_cost": lambda x, u, p: ca.sumsqr(x) + u**2 + np.inf}, "non-finite"),
    "infinite lower bound on the wrong side": ({"control_bounds": ([np.inf], [np.inf])}, "admits nothing"),
}


@pytest.mark.parametrize("case", sorted(BAD_DEFINITIONS))
def test_malformed_definition_is_refused(case):
    over, pattern = BAD_DEFINITIONS[case]
    if case == "exact on nonlinear":
        over = {**over, "discretization": "exact"}
        pattern = "affine"
    with pytest.raises(ot.ProblemDefinitionError, match=pattern):
        ot.OCP(**_base(**over))


def test_lipm_factory_validation():
    with pytest.raises(ot.ProblemDefinitionError, match="reset"):
        lipm.walking_ocp(reset="teleport")
    with pytest.raises(ot.ProblemDefinitionError, match="oscillator"):
        lipm.walking_ocp(g=-9.81)
    with pytest.raises(ot.ProblemDefinitionError, match="cop_limit"):
        lipm.walking_ocp(cop_limit=-0.1)
    with pytest.raises(ot.ProblemDefinitionError, match="whole number"):
        lipm.walking_ocp(dt=0.03)
    with pytest.raises(ot.ProblemDefinitionError, match="step_length"):
        lipm.walking_ocp(step_length=(1, 2, 3))
    with pytest.raises(ot.ProblemDefinitionError, match="noise_scale"):
        lipm.walking_ocp(noise_scale=-1)


def test_well_formed_custom_problem():
    """A five-line problem from scratch: a double integrator reaching the origin."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u),
        dt=0.1,
        phase_duration=2.0,
        running_cost=ca.sumsqr(x) + u**2,
        terminal_cost=10 * ca.sumsqr(x),
    )
    assert ocp.N == 20 and ocp.is_linear() and ocp.np == 0
    sol = ot.make_solver("lqr", ocp).solve([1.0, 0.0])
    assert sol.success and abs(sol.x[-1]).max() < 0.2


def test_the_problem_caches_its_own_tables_and_refuses_backend_state() -> None:
    ocp = lipm.walking_ocp()
    assert ocp.cached(("model", "probe"), lambda: 42) == 42 == ocp.cached(("model", "probe"), lambda: 0)
    with pytest.raises(ValueError, match="backend keeps its compilations itself"):
        ocp.cached(("osqp-mpc", "horizon model"), object)
    with pytest.raises(TypeError, match="tuple key"):
        ocp.cached("features", object)


def test_one_index_map_per_concept_with_phases() -> None:
    ocp = lipm.walking_ocp()
    N = ocp.N
    # A plan from global sample k starts at phase sample k % N and gets that offset's horizon rule.
    assert [ocp.plan_start(k) for k in (0, N - 1, N, 2 * N + 3)] == [0, N - 1, 0, 3]
    assert [ocp.horizon_offset(k) for k in (0, N - 1, N, 2 * N + 3)] == [0, N - 1, 0, 3]
    # Global sample N is row 0 of the next phase; the phase end (phase sample N) reads row N.
    assert ocp.sample_row(N) == 0 and ocp.end_row == N
    np.testing.assert_array_equal(ocp.parameter(N), ocp.parameter_values[N])
