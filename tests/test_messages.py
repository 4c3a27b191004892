"""Error messages that tell the user what to set name arguments that exist."""

from __future__ import annotations

import inspect
import re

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
