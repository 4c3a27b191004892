"""What the definition takes beyond the paper's problem, checked against references written here from the equations.

Discrete-time models (against the ``exact`` discretisation of the same system), parameters in the
model (a mass changed at run time against a rebuilt problem and a CasADi Opti written here), and
the checks at construction.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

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
    for name in ("osqp-mpc", "lqr"):
        assert "does not depend on the parameters" in refused[name], refused[name]
    assert "ipopt-ms" in ot.available_solvers(ocp)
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
