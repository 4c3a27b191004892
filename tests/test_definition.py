"""What the definition takes beyond the paper's problem, checked against references written here from the equations.

Discrete-time models (against the ``exact`` discretisation of the same system), parameters in the
model (a mass changed at run time against a rebuilt problem and a CasADi Opti written here), and
the checks at construction.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import double_integrator_model

import ocp_toolbox as ot
from ocp_toolbox.model.discretization import expm

ROUND_OFF = 1e-12  # the same arithmetic in another order
IPOPT_PLAN = 1e-6  # two IPOPT solves (tol 1e-8) of the same NLP, or of an Opti written from the same equations


def double_integrator(discretization: str = "exact", mass: bool = False, **extra) -> ot.OCP:
    """``p'' = u / m`` with ``x = [p, v]``, cost ``|x - [1, 0]|^2 + 0.1 u^2``, phases of 1 s, ``|u| <= 2``.

    ``dynamics`` (a callable of the symbols ``x, u, m``) replaces the model, e.g. by a discrete step.
    """
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    m = ca.SX.sym("m") if mass else 1.0
    kw = {"parameters": m, "parameter_values": extra.pop("parameter_values", [1.0])} if mass else {}
    dynamics = extra.pop("dynamics", lambda x, u, m: ca.vertcat(x[1], u / m))(x, u, m)
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=dynamics,
        dt=0.1,
        phase_duration=1.0,
        running_cost=ca.sumsqr(x - ca.DM([1.0, 0.0])) + 0.1 * u**2,
        terminal_cost=10 * ca.sumsqr(x - ca.DM([1.0, 0.0])),
        control_bounds=([-2.0], [2.0]),
        discretization=discretization,
        name="double integrator",
        **kw,
        **extra,
    )


def exact_matrices(dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The zero-order hold of ``p'' = u`` written here: ``[[1, dt], [0, 1]]`` and ``[dt^2 / 2, dt]``."""
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[dt**2 / 2], [dt]])


# ------------------------------------------------------------------------------------ discrete-time models
def test_a_discrete_model_is_its_step_and_equals_the_exact_one_of_the_same_system():
    Ad, Bd = exact_matrices()

    def given_step(x, u, m):
        return ca.mtimes(ca.DM(Ad), x) + ca.mtimes(ca.DM(Bd), u)

    discrete = double_integrator("discrete", dynamics=given_step)
    exact = double_integrator("exact")
    assert not discrete.continuous_time and discrete.continuous_dynamics is None
    rng = np.random.default_rng(0)
    for xs, us in zip(rng.normal(size=(5, 2)), rng.normal(size=(5, 1))):
        for ocp in (discrete, exact):
            np.testing.assert_allclose(np.array(ocp.step(xs, us, [])).ravel(), Ad @ xs + Bd @ us, atol=ROUND_OFF)
    x0 = np.array([0.0, 0.5])
    for name in ("osqp-mpc", "ipopt-ms", "lqr"):
        a, b = ot.make_solver(name, discrete).solve(x0), ot.make_solver(name, exact).solve(x0)
        assert a.success and b.success, name
        np.testing.assert_allclose(a.u, b.u, atol=IPOPT_PLAN, err_msg=name)
        assert a.cost == pytest.approx(b.cost, abs=IPOPT_PLAN)
    # The simulator's noise is x+ = F + Sigma sqrt(dt) xi for a discrete model too: the same draws, the same path.
    noisy = {
        "discrete": double_integrator("discrete", dynamics=given_step, diffusion=[0.0, 1.0]),
        "exact": double_integrator("exact", diffusion=[0.0, 1.0]),
    }
    trajs = [ot.simulate(o, ot.ConstantController(o, [0.3]), x0, n_phases=2, noise_scale=0.5, seed=3)
             for o in noisy.values()]  # fmt: skip
    np.testing.assert_allclose(trajs[0].x, trajs[1].x, atol=1e-12)


def test_a_discrete_model_is_refused_where_continuous_time_is_needed():
    ocp = double_integrator(
        "discrete", dynamics=lambda x, u, m: ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u), diffusion=[0, 1]
    )
    reason = ot.refused_solvers(ocp)["fbsde"]
    assert "continuous-time model" in reason and "Hamiltonian" in reason
    with pytest.raises(ot.ProblemDefinitionError, match="discretization"):
        double_integrator("midpoint")


# ------------------------------------------------------------------------------------ parameters in the model
def opti_plan(mass: float, x0: np.ndarray, H: int = 10) -> np.ndarray:
    """The open-loop optimum written here with CasADi Opti from the equations (RK4, the same costs, the box)."""
    opti = ca.Opti()
    X, U = opti.variable(2, H + 1), opti.variable(1, H)
    dt, target = 0.1, ca.DM([1.0, 0.0])

    def f(x, u):
        return ca.vertcat(x[1], u / mass)

    cost = 0
    opti.subject_to(X[:, 0] == x0)
    for j in range(H):
        x, uj = X[:, j], U[:, j]
        k1 = f(x, uj)
        k2 = f(x + dt / 2 * k1, uj)
        k3 = f(x + dt / 2 * k2, uj)
        k4 = f(x + dt * k3, uj)
        opti.subject_to(X[:, j + 1] == x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        cost += dt * (ca.sumsqr(x - target) + 0.1 * uj**2)
        opti.subject_to(opti.bounded(-2.0, uj, 2.0))
    opti.minimize(cost + 10 * ca.sumsqr(X[:, H] - target))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": 1e-10})
    return np.array(opti.solve().value(U)).reshape(H, 1)


def test_a_mass_changed_at_run_time_gives_the_plan_of_a_rebuilt_problem():
    x0 = np.array([0.0, 0.0])
    ocp = double_integrator("rk4", mass=True)
    solver = ot.make_solver("ipopt-ms", ocp)
    light = solver.solve(x0)
    solver.set_parameter_values([3.0])
    heavy = solver.solve(x0)
    rebuilt = ot.make_solver("ipopt-ms", double_integrator("rk4", mass=True, parameter_values=[3.0])).solve(x0)
    assert light.success and heavy.success and rebuilt.success
    np.testing.assert_allclose(heavy.u, rebuilt.u, atol=IPOPT_PLAN)
    np.testing.assert_allclose(light.u, opti_plan(1.0, x0), atol=IPOPT_PLAN)
    np.testing.assert_allclose(heavy.u, opti_plan(3.0, x0), atol=IPOPT_PLAN)
    assert np.abs(heavy.u - light.u).max() > 0.1  # the mass reached the model


def test_the_plant_runs_with_the_controllers_table_unless_told_otherwise():
    ocp = double_integrator("rk4", mass=True, parameter_values=[1.0])
    solver = ot.make_solver("ipopt-ms", ocp)
    solver.set_parameter_values([2.0])
    ctrl = ot.ConstantController(ocp, [1.0])
    x0 = np.zeros(2)
    own = ot.simulate(ocp, ctrl, x0)  # a controller without a solver: the OCP's own table (mass 1)
    assert own.x[0, 1, 1] == pytest.approx(0.1)  # v after one step of u / m = 1
    with_solver = ot.simulate(ocp, solver.controller(), x0, n_phases=1)
    assert (with_solver.parameter_values == 2.0).all()
    mismatch = ot.simulate(ocp, ctrl, x0, parameter_values=[4.0])  # a plant heavier than the model
    assert mismatch.x[0, 1, 1] == pytest.approx(0.025)
    reference = ocp.rollout(x0, lambda j, x: np.array([1.0]), 0, ocp.N, parameter_values=[4.0])[0]
    np.testing.assert_allclose(mismatch.x[0], reference, atol=ROUND_OFF)


def test_backends_that_cannot_follow_the_model_refuse_it_saying_why():
    ocp = double_integrator("rk4", mass=True)
    refused = ot.refused_solvers(ocp)
    assert "does not depend on the parameters" in refused["lqr"], refused["lqr"]
    assert {"ipopt-ms", "osqp-mpc"} <= set(ot.available_solvers(ocp))  # osqp-mpc through SQP
    with pytest.raises(ot.ProblemDefinitionError, match="exponential of numbers"):
        double_integrator("exact", mass=True)


def test_a_model_using_parameters_changes_the_fingerprint_and_keeps_the_others():
    assert double_integrator("rk4", mass=True).fingerprint() != double_integrator("rk4").fingerprint()
    a = double_integrator("rk4", mass=True, parameter_values=[1.0])
    assert a.fingerprint() != double_integrator("rk4", mass=True, parameter_values=[2.0]).fingerprint()


def test_expm_of_the_double_integrator_is_the_hand_formula():
    M = np.zeros((3, 3))
    M[0, 1], M[1, 2] = 1.0, 1.0
    E = expm(M * 0.1)
    Ad, Bd = exact_matrices()
    np.testing.assert_allclose(E[:2, :2], Ad, atol=ROUND_OFF)
    np.testing.assert_allclose(E[:2, 2:], Bd, atol=ROUND_OFF)


# ------------------------------------------------------------------------------------ soft rows across backends
CROSS_BACKEND_COST = 1e-6  # the bar: three solvers of one priced problem agree on its cost
CROSS_BACKEND_PLAN = 1e-4  # the controls of a flat optimum agree less closely than its cost


def soft_problem() -> ot.OCP:
    """The double integrator pushed past a soft wall, a soft mixed row and a soft arrival, with a hard box."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=1.0,
        running_cost=(x[0] - 1.0) ** 2 + 0.1 * u**2,
        terminal_cost=10 * (x[0] - 1.0) ** 2,
        control_bounds=([-2.0], [2.0]),
        path_constraints=ca.vertcat(x[0], x[1] + 0.5 * u),
        path_bounds=([-np.inf, -np.inf], [0.6, 0.8]),
        path_soft={0: (2.0, 5.0), 1: (1.0, 0.0)},
        terminal_constraints=x[1],
        terminal_bounds=([0.0], [0.0]),
        terminal_soft={0: (0.0, 3.0)},
    )


def test_soft_rows_are_priced_identically_by_every_backend_that_takes_them():
    ocp = soft_problem()
    takers = [n for n in ("osqp-mpc", "cvxpy-mpc", "ipopt-ms") if n in ot.available_solvers(ocp)]
    assert {"osqp-mpc", "ipopt-ms"} <= set(takers)
    x0 = np.array([0.0, 0.0])
    sols = {name: ot.make_solver(name, ocp, horizon=15).solve(x0) for name in takers}
    costs = {name: sol.cost for name, sol in sols.items()}
    for name, sol in sols.items():
        assert sol.status is ot.Status.SOLVED, (name, sol.status)
        assert sol.cost == pytest.approx(ocp.plan_cost(x0, sol.u)[1], abs=ROUND_OFF * 1e3)  # the OCP's own price
        assert sol.stats["soft_violation"] > 0.05, name  # the optimum does pay for the soft rows
    first = sols[takers[0]]
    for name in takers[1:]:
        assert costs[name] == pytest.approx(costs[takers[0]], abs=CROSS_BACKEND_COST), costs
        np.testing.assert_allclose(sols[name].u, first.u, atol=CROSS_BACKEND_PLAN, err_msg=name)


# ------------------------------------------------------------------------------------ references along the horizon
PREVIEW_MARGIN = 0.5  # preview must at least halve the tracking cost of the same controller without it


def tracking_ocp(table: np.ndarray, horizon: float = 1.0) -> ot.OCP:
    """A time-invariant double integrator tracking a position reference ``r`` (one row, or a trajectory)."""
    x, u, r = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("r")
    return ot.OCP(
        **double_integrator_model(x, u),
        dt=0.05,
        phase_duration=None,
        horizon=horizon,
        running_cost=10 * (x[0] - r) ** 2 + 0.01 * u**2,
        terminal_cost=10 * (x[0] - r) ** 2,
        parameters=r,
        parameter_values=table,
        control_bounds=([-50.0], [50.0]),
    )


class WithoutPreview(ot.Controller):
    """The same controller told only the current reference (a one-row table changed at every call)."""

    def __init__(self, solver: ot.Solver, reference: np.ndarray) -> None:
        self.solver, self.ocp, self.reference = solver, solver.ocp, reference
        self.inner = solver.controller()

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, x, k):
        self.solver.set_parameter_values([self.reference[min(k, len(self.reference) - 1)]])
        u = self.inner(x, k)
        self.last_status = self.inner.last_status
        return u


@pytest.mark.parametrize("name", ["lqr", "osqp-mpc", "ipopt-ms"])
def test_preview_of_a_sine_reference_beats_the_same_controller_without_it(name):
    K = 120
    reference = 0.5 * np.sin(2 * 0.05 * np.arange(K))
    preview = tracking_ocp(reference[:, None])
    assert preview.parameter_trajectory and preview.horizon_layout(30, 20).stage_row[0] == 30
    ahead = ot.simulate(preview, ot.make_solver(name, preview).controller(), np.zeros(2), n_phases=5)
    blind = ot.make_solver(name, tracking_ocp(np.zeros(1)))
    behind = ot.simulate(preview, WithoutPreview(blind, reference), np.zeros(2), n_phases=5)
    with_preview, without = (ot.evaluate(preview, t)["cost_mean"] for t in (ahead, behind))
    assert with_preview < PREVIEW_MARGIN * without, (with_preview, without)
    # Each sample is priced with its own row: the rollout's cost is the horizon rule over the whole trajectory.
    X, U = ahead.x[0], ahead.u[0]
    by_hand = sum(float(preview.stage_cost(X[k], U[k], reference[min(k, K - 1)])) for k in range(U.shape[0]))
    by_hand += float(preview.terminal_cost(X[-1], reference[min(U.shape[0], K - 1)]))
    assert ot.evaluate(preview, ahead)["cost"][0] == pytest.approx(by_hand, rel=ROUND_OFF * 1e3)


# ------------------------------------------------------------------------------------ checks and identity
def _with(**over) -> ot.OCP:
    """The double integrator of this file's soft problem, with keywords replaced."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    kw = dict(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=1.0,
        running_cost=ca.sumsqr(x) + u**2,
        path_constraints=ca.vertcat(x[0], x[1] + 0.5 * u),
        path_bounds=([-1.0, -1.0], [1.0, 1.0]),
        terminal_constraints=x[1],
        terminal_bounds=([0.0], [0.0]),
    )
    kw.update({k: (v(x, u) if callable(v) else v) for k, v in over.items()})
    return ot.OCP(**kw)


@pytest.mark.parametrize(
    ("over", "pattern"),
    [
        ({"path_soft": {2: (1.0, 1.0)}}, r"path_soft names row 2, but path_constraints has rows 0\.\.1"),
        ({"path_soft": {0: (-1.0, 0.0)}}, r"non-negative"),
        ({"path_soft": {0: (0.0, 0.0)}}, r"not both zero .*keep it hard"),
        ({"path_soft": [1.0, 2.0]}, r"map row indices"),
        ({"terminal_soft": {1: (1.0, 0.0)}}, r"terminal_soft names row 1"),
        ({"terminal_constraints": None}, r"terminal_bounds given without terminal_constraints"),
        ({"terminal_bounds": None}, r"terminal_constraints given without terminal_bounds"),
        ({"terminal_constraints": lambda x, u: x[0] + u}, r"terminal_constraints uses the controls \[u\]"),
        ({"reset": lambda x, u: x + u}, r"reset uses the controls \[u\]"),
    ],
)
def test_new_fields_are_checked_with_what_to_write_instead(over, pattern):
    with pytest.raises(ot.ProblemDefinitionError, match=pattern):
        _with(**over)


def test_which_path_rows_involve_the_controls():
    ocp = _with()
    assert ocp.path_rows.mixed.tolist() == [False, True] and ocp.terminal_rows.n == 1


@pytest.mark.parametrize(
    "over",
    [
        {"path_constraints": lambda x, u: ca.vertcat(x[0], x[1] + 0.4 * u)},  # another mixed row
        {"terminal_constraints": lambda x, u: x[0]},
        {"terminal_bounds": ([0.0], [0.1])},
        {"path_soft": {1: (1.0, 0.0)}},
        {"terminal_soft": {0: (0.0, 2.0)}},
        {"dynamics": lambda x, u: ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u), "discretization": "discrete"},
    ],
    ids=["mixed row", "terminal row", "terminal bounds", "path soft", "terminal soft", "discrete model"],
)
def test_every_new_field_is_part_of_the_identity(over):
    assert _with(**over).fingerprint() != _with().fingerprint()


def test_soft_prices_enter_the_identity_by_value():
    a = _with(path_soft={1: (1.0, 0.0)}).fingerprint()
    assert a == _with(path_soft={1: (1.0, 0.0)}).fingerprint() != _with(path_soft={1: (2.0, 0.0)}).fingerprint()


QP_BACKENDS_AGREE = 1e-6  # OSQP (eps 1e-7), Clarabel and the Riccati recursion on one unconstrained QP


def test_a_reference_trajectory_gives_every_linear_backend_the_same_plan_at_every_start():
    """Starts inside the trajectory, at its last row and past its end (where the last row holds)."""
    K = 40
    reference = 0.5 * np.sin(2 * 0.05 * np.arange(K))
    ocp = tracking_ocp(reference[:, None], horizon=0.5)
    names = [n for n in ("osqp-mpc", "cvxpy-mpc", "lqr") if n in ot.available_solvers(ocp)]
    solvers = {n: ot.make_solver(n, ocp) for n in names}
    for k in (0, 13, 39, 45):
        sols = {n: s.solve([0.1, 0.0], start_sample=k) for n, s in solvers.items()}
        assert all(sol.success for sol in sols.values()), k
        X, cost = ocp.plan_cost([0.1, 0.0], sols["lqr"].u, k)
        for name, sol in sols.items():
            np.testing.assert_allclose(sol.u, sols["lqr"].u, atol=QP_BACKENDS_AGREE, err_msg=f"{name} at {k}")
            assert sol.cost == pytest.approx(cost, abs=QP_BACKENDS_AGREE)
    # Past the end every start sees the last row: the same plan at 45 and at 60.
    np.testing.assert_array_equal(solvers["lqr"].solve([0.1, 0.0], 45).u, solvers["lqr"].solve([0.1, 0.0], 60).u)
