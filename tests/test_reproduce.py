"""`ocp-toolbox reproduce` end to end (shipped checkpoints): every figure and claim row is written."""

from __future__ import annotations

import json

import pytest

import ocp_toolbox as ot
from ocp_toolbox.reproduce import reproduce

pytestmark = pytest.mark.skipif(
    not {"fbsde", "osqp-mpc"} <= set(ot.available_solvers()), reason="needs the fbsde and osqp-mpc backends"
)


def test_reproduce_writes_every_figure_and_the_summary(tmp_path):
    out = tmp_path / "repro"
    numbers = reproduce(out, progress=False)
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
