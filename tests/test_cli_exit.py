"""Commands that could not do part of their job write what they could, then exit non-zero and say what failed."""

from __future__ import annotations

import json

import pytest

import ocp_toolbox as ot
from ocp_toolbox.lab.cli import main

ONE_BAD_CELL = """
[run]
rollouts = 2
n_phases = 1
latency_phases = 1

[problems.lipm]
factory = "lipm"

[solvers]
names = ["lqr"]

[solvers.variants."lqr sideways"]
solver = "lqr"
options = { mode = "sideways" }

[[scenarios]]
name = "noiseless"
noise_scale = 0.0

[[sweeps]]
name = "robustness"
parameter = "noise_scale"
values = [0.0, 0.1]
"""


def test_bench_with_a_failed_cell_writes_everything_and_exits_nonzero(tmp_path, capsys):
    config = tmp_path / "bench.toml"
    config.write_text(ONE_BAD_CELL)
    out = tmp_path / "out"
    assert main(["bench", "--config", str(config), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "3 of 6 cells failed" in err[-1] and str(out) in err[-1]
    assert any("lqr sideways" in line and "SolverOptionError" in line for line in err[:-1])
    report = (out / "report.md").read_text()
    assert "| lqr sideways | failed: SolverOptionError" in report
    assert {"metrics.json", "metrics.csv", "robustness.png", "call_times.png"} <= {p.name for p in out.iterdir()}
    cells = json.loads((out / "metrics.json").read_text())["cells"]
    assert [c["solver"] for c in cells if not c["error"]] == ["lqr"] * 3


def test_bench_without_failures_exits_zero(tmp_path):
    config = tmp_path / "bench.toml"
    config.write_text(ONE_BAD_CELL.split("[solvers.variants")[0] + '[[scenarios]]\nname = "a"\n')
    assert main(["bench", "--config", str(config), "--out", str(tmp_path / "out"), "--quiet"]) == 0


@pytest.mark.skipif(
    not {"fbsde", "osqp-mpc"} <= set(ot.available_solvers()), reason="needs the fbsde and osqp-mpc backends"
)
def test_reproduce_without_the_policy_writes_fig6_and_exits_nonzero(tmp_path, capsys, monkeypatch):
    from problems.lipm import reproduce as rep

    def no_policy(self, **kw):
        raise ot.CheckpointError("no shipped checkpoint fits this problem (simulated by the test)")

    monkeypatch.setattr(rep._Experiments, "policy", no_policy)
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "part(s) failed" in err[-1]
    assert any("Fig. 6 goes without the fbsde policy" in line for line in err)
    files = {p.name for p in out.iterdir()}
    assert {"summary.md", "numbers.json", "fig6_computation_time.png"} <= files  # Fig. 6 with the other backends
    numbers = json.loads((out / "numbers.json").read_text())
    assert set(numbers["fig6"]) >= {"osqp-mpc (H=60)"} and "fbsde (policy)" not in numbers["fig6"]
    assert any("Fig. 2" in f for f in numbers["failures"])
    assert "simulated by the test" in (out / "summary.md").read_text()
