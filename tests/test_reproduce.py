"""`ocp-toolbox reproduce` end to end (shipped checkpoints): every figure and claim row is written.

The paper's experiments live beside its problem (``problems/lipm/reproduce.py``) and reach the
core's command only through the ``ocp_toolbox.reproductions`` entry point.
"""

from __future__ import annotations

import json
from importlib.metadata import entry_points

import pytest

import ocp_toolbox as ot
from ocp_toolbox import reproduce as core

pytestmark = pytest.mark.skipif(
    not {"fbsde", "osqp-mpc"} <= set(ot.available_solvers()), reason="needs the fbsde and osqp-mpc backends"
)


def test_reproduce_writes_every_figure_and_the_summary(tmp_path):
    out = tmp_path / "repro"
    numbers = core.reproduce(out, progress=False)  # the only registered reproduction
    files = {p.name for p in out.iterdir()}
    for name in (
        "fig2_start_end_map_box0.075.png",
        "fig2_start_end_map_box0.15.png",
        "fig4_walking_noisy_world.png",
        "fig5_velocity_constraint_box0.15.png",
        "fig6_computation_time.png",
        "summary.md",
        "numbers.json",
    ):
        assert name in files  # fmt: skip
    assert json.loads((out / "numbers.json").read_text()) == json.loads(json.dumps(numbers))
    # The exact one-step optimum recomputed here is DESIGN.md's (box +-0.075: end std 0.102, mean 1.542).
    fig2 = numbers["fig2_box0.075"]
    assert fig2["optimum_end_std"] == pytest.approx(0.102, abs=0.001)
    assert fig2["optimum_end_mean"] == pytest.approx(1.542, abs=0.001)
    summary = (out / "summary.md").read_text()
    assert summary.count("| Fig. 2") == 4 and summary.count("| Fig. 5") == 4 and "6.67x" in summary
    assert "could not be made" not in summary and "failed" not in summary


def test_the_reproduction_is_found_through_its_entry_point():
    declared = {ep.name: ep.value for ep in entry_points(group="ocp_toolbox.reproductions")}
    assert core.available_reproductions() == sorted(declared)
    from problems.lipm import reproduce as lipm_reproduce

    (name,) = declared  # one registered: the command needs no --paper
    assert core.reproduction() is core.reproduction(name) is lipm_reproduce.reproduce
    with pytest.raises(ot.ConfigError, match=rf"Did you mean {name!r}"):
        core.reproduction(name + "x")


def test_a_failed_step_is_noted_and_the_rest_is_written(tmp_path):
    """The core's bookkeeping, without any problem: a step that raises is a failure, the others' output is kept."""

    class Two(core.Reproduction):
        def steps(self):
            return [("good", self.good), ("bad", self.bad)]

        def good(self):
            self.numbers["good"] = 1
            self.claims.append(("claim", "paper", "measured", "none.png"))

        def bad(self):
            raise ot.InvalidInputError("simulated")

    numbers = Two().run(tmp_path / "out", progress=False)
    assert numbers["good"] == 1 and numbers["failures"] == ["bad could not be made: InvalidInputError: simulated"]
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "| claim | paper | measured | [none.png](none.png) |" in summary and "- bad could not be made" in summary
    assert json.loads((tmp_path / "out" / "numbers.json").read_text()) == numbers
