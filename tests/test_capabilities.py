"""Capabilities declared as data: ``ot.available_solvers(ocp)`` knows, without building anything, who takes a problem.

Checked against what no declaration chose: actually building every installed backend on every
registered problem and on problems written here (a time-invariant nonlinear unicycle, a
time-invariant linear one, a problem without noise).
"""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from conftest import double_integrator

import ocp_toolbox as ot
from ocp_toolbox.contract import registry


def unicycle_ocp(horizon: float = 2.0, dt: float = 0.1) -> ot.OCP:
    """A time-invariant nonlinear problem: a unicycle ``[px, py, theta]`` driven by ``[v, omega]`` to a target."""
    x, u, goal = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("goal", 3)
    e = x - goal
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1]),
        dt=dt,
        phase_duration=None,
        horizon=horizon,
        running_cost=ca.sumsqr(e) + 0.1 * ca.sumsqr(u),
        terminal_cost=10 * ca.sumsqr(e),
        parameters=goal,
        parameter_values=[1.0, 0.5, 0.0],
        control_bounds=([0.0, -1.0], [1.0, 1.0]),
        discretization="rk4",
        initial_state=[0.0, 0.0, 0.3],
        name="unicycle",
    )


def variants() -> dict[str, ot.OCP]:
    """Problems that use the definition's newer parts, one each (the model being the double integrator)."""
    x, u, m = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("mass")
    base = dict(states=x, controls=u, dt=0.1, phase_duration=1.0, running_cost=ca.sumsqr(x) + u**2)
    return {
        "discrete-time model": ot.OCP(
            dynamics=ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u), discretization="discrete", **base
        ),
        "mass as a parameter": ot.OCP(
            dynamics=ca.vertcat(x[1], u / m), parameters=m, parameter_values=[2.0], discretization="rk4", **base
        ),
        "mixed constraint": ot.OCP(
            dynamics=ca.vertcat(x[1], u), path_constraints=x[1] + 0.5 * u, path_bounds=([-1.0], [1.0]), **base
        ),
        "terminal constraint": ot.OCP(
            dynamics=ca.vertcat(x[1], u), terminal_constraints=x, terminal_bounds=([0.0, 0.0], [0.0, 0.0]), **base
        ),
        "kinked cost": ot.OCP(dynamics=ca.vertcat(x[1], u), **{**base, "running_cost": ca.fabs(x[0]) + u**2}),
        "soft wall": ot.OCP(
            dynamics=ca.vertcat(x[1], u),
            path_constraints=x[0],
            path_bounds=([-np.inf], [0.5]),
            path_soft={0: (10.0, 1.0)},
            **base,
        ),
    }


def problems() -> dict[str, ot.OCP]:
    found = {name: ot.make_problem(name) for name in ot.available_problems()}
    found["lipm (v_min=1)"] = ot.make_problem("lipm", v_min=1.0)
    found["lipm (no noise)"] = ot.make_problem("lipm", noise_scale=0.0)
    found["unicycle"] = unicycle_ocp()
    found.update(variants())
    found["ti-double-integrator"] = double_integrator(
        T=1.5, time_invariant=True, Qf=10.0, box=1.0, wall=1.2, name="ti-double-integrator"
    )
    return found


PROBLEMS = problems()


@pytest.mark.parametrize("label", sorted(PROBLEMS))
def test_available_solvers_lists_exactly_the_backends_that_build(label):
    ocp = PROBLEMS[label]
    built, refused = set(), {}
    for name in ot.available_solvers():
        try:
            ot.make_solver(name, ocp)
        except ot.UnsupportedProblemError as exc:
            refused[name] = str(exc)
        else:
            built.add(name)
    assert set(ot.available_solvers(ocp)) == built, refused
    reasons = ot.refused_solvers(ocp)
    assert set(reasons) == set(refused)
    for name, reason in reasons.items():  # the refusal make_solver raised starts with the declared reason
        assert refused[name].startswith(reason), (refused[name], reason)


def test_the_problems_here_exercise_every_answer():
    """Each backend both takes and refuses at least one of the problems above (the test is not vacuous)."""
    takes = {
        name: {label for label, ocp in PROBLEMS.items() if name in ot.available_solvers(ocp)}
        for name in ot.available_solvers()
    }
    for name, labels in takes.items():
        assert labels, name
        if name == "lqr":  # it ignores every constraint; only a model that uses the parameters it refuses
            assert labels == set(PROBLEMS) - {"mass as a parameter"}, name
        elif name in ("ipopt-ms", "fatrop-ms"):  # the general backends (one NLP) take every problem here
            assert labels == set(PROBLEMS), name
        else:
            assert labels != set(PROBLEMS), name
    unicycle = ot.available_solvers(PROBLEMS["unicycle"])
    assert "ipopt-ms" in unicycle and "lqr" in unicycle and "osqp-mpc" in unicycle and "cvxpy-mpc" not in unicycle
    assert "osqp-mpc" not in ot.available_solvers(PROBLEMS["kinked cost"])


def test_refusals_say_why_and_suggest_from_the_declarations():
    ocp = PROBLEMS["kinked cost"]
    with pytest.raises(ot.UnsupportedProblemError) as info:
        ot.make_solver("osqp-mpc", ocp)
    message = str(info.value)
    assert "twice-differentiable" in message and "running_cost of 'ocp' uses fabs" in message
    assert info.value.feature == "smooth"
    takers = ot.available_solvers(ocp)
    assert "ipopt-ms" in takers and f"Backends that take 'ocp': {', '.join(takers)}." in message
    reason = ot.refused_solvers(PROBLEMS["unicycle"])["fbsde"]
    assert "diffusion" in reason and "time-invariant" not in reason  # fbsde takes time-invariant problems
    # A linear-only backend's refusal of a nonlinear problem names the real-time nonlinear backend among the takers.
    if "cvxpy-mpc" in ot.available_solvers():
        with pytest.raises(ot.UnsupportedProblemError) as info:
            ot.make_solver("cvxpy-mpc", PROBLEMS["unicycle"])
        assert "linear (affine) dynamics" in str(info.value) and "osqp-mpc" in str(info.value)


def test_a_new_declaration_changes_the_suggestions():
    """The suggestion comes from the declarations: a backend registered here shows up in it."""

    class TakesLinearOnly(ot.Solver):
        name = "linear-only-probe"
        capabilities = ot.Capabilities(nonlinear_dynamics=False)

        def _solve_one(self, x0, start_sample, warm_start=None):  # pragma: no cover - never solved here
            raise NotImplementedError

    ot.register_solver(TakesLinearOnly)
    try:
        nonlinear, linear = PROBLEMS["unicycle"], PROBLEMS["ti-double-integrator"]
        assert "linear-only-probe" not in ot.available_solvers(nonlinear)
        assert "linear-only-probe" in ot.available_solvers(linear)
        with pytest.raises(ot.UnsupportedProblemError, match="x\\+ = A x \\+ B u \\+ c"):
            ot.make_solver("linear-only-probe", nonlinear)
        with pytest.raises(ot.UnsupportedProblemError) as info:  # fbsde refuses it (no phases) and lists the takers
            ot.make_solver("fbsde", linear)
        assert "linear-only-probe" in str(info.value).split("Backends that take")[1]
    finally:
        registry._registered.pop("linear-only-probe")


def test_capabilities_refuse_unknown_structures():
    with pytest.raises(ValueError, match="unknown structure"):
        ot.Capabilities(needs=("quadratic_dynamics",))


def test_cli_solvers_for_a_problem_prints_who_takes_it():
    out = subprocess.run(
        [sys.executable, "-m", "ocp_toolbox", "solvers", "--problem", "pendulum"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    lines = {line.split()[0]: line for line in out.splitlines()[2:] if line.strip()}
    ocp = ot.make_problem("pendulum")
    for name in ot.available_solvers(ocp):
        assert "takes it" in lines[name]
    for name, reason in ot.refused_solvers(ocp).items():
        assert "refuses" in lines[name] and reason in lines[name]
