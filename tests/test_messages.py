"""Error messages that tell the user what to set name arguments that exist."""

from __future__ import annotations

import inspect
import re

import numpy as np
import pytest

import ocp_toolbox as ot
from problems import lipm, pendulum


def test_fbsde_noiseless_problem_names_the_diffusion_argument() -> None:
    with pytest.raises(ot.UnsupportedProblemError) as info:
        ot.make_solver("fbsde", lipm.walking_ocp(noise_scale=0.0))
    message = str(info.value)
    assert "diffusion=" in message
    # Every keyword the message tells the user to set is an argument of what it names.
    assert "diffusion" in inspect.signature(ot.OCP).parameters
    for factory in (lipm.walking_ocp, pendulum.swing_up_ocp):
        assert factory.__name__ in message
        assert "noise_scale" in inspect.signature(factory).parameters
    offered = set(re.findall(r"\b(\w+)=", message)) | set(re.findall(r"positive (\w+)", message))
    known = set(inspect.signature(ot.OCP).parameters) | set(inspect.signature(lipm.walking_ocp).parameters)
    assert offered and offered <= known, offered - known


def test_lqr_at_a_point_where_the_model_is_undefined_or_not_at_rest_says_pass_an_operating_point() -> None:
    """The chain's springs have no direction at the origin (every mass on the fixed one); the quadrotor falls there."""
    from problems.chain import rest_state

    chain = ot.make_problem("hanging-chain", masses=3)
    failed = ot.make_solver("lqr", chain).solve(chain.initial_state)
    assert failed.status is ot.Status.NUMERICAL_ERROR
    assert re.search(r"not finite.*operating_point=\(x, u\)", failed.stats["note"]), failed.stats["note"]
    at_rest = ot.make_solver("lqr", chain, operating_point=(rest_state(3), np.zeros(3)))
    assert at_rest.operating_point_note == ""
    assert at_rest.solve(chain.initial_state).status is ot.Status.SOLVED
    quad = ot.make_problem("planar-quadrotor")
    assert "not at rest" in ot.make_solver("lqr", quad).operating_point_note
    hover = ([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [2.4525, 2.4525])  # each thrust m g / 2
    assert ot.make_solver("lqr", quad, operating_point=hover).operating_point_note == ""


def test_n_phases_says_what_it_counts_and_describe_says_when_there_is_no_noise() -> None:
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    ocp = ot.OCP(states=x, controls=u, dynamics=ca.vertcat(x[1], u), dt=0.1, phase_duration=None, horizon=2.0,
                 running_cost=ca.sumsqr(x) + u**2, initial_state=[1.0, 0.0], name="double-integrator")  # fmt: skip
    with pytest.raises(
        ot.InvalidInputError, match=r"blocks of the default horizon to simulate \(20 samples = 2 s each"
    ):
        ot.simulate(ocp, ot.ConstantController(ocp), ocp.initial_state, n_phases=1.5)
    assert "no noise (zero diffusion)" in ocp.describe()
    assert "noise channels 4" in ot.make_problem("cartpole-stabilization").describe()
