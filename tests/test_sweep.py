"""Sweeps over any axis, and the benchmark and training on Dask: same metrics serially and on a cluster, nothing lost.

The cluster tests start their own scheduler and two workers on localhost as separate
processes (``python -m distributed.cli.dask_scheduler`` / ``dask_worker``: the ``dask scheduler``
and ``dask worker`` commands), shared by the tests of this module and torn down at its end.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import ocp_toolbox as ot
from ocp_toolbox.errors import DistributedError
from ocp_toolbox.lab.bench import load_config, run_bench, tidy_table
from ocp_toolbox.lab.cli import main

distributed = pytest.importorskip("distributed", reason="needs the distributed extra")
pytest.importorskip("pandas")

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
SERIAL_CLUSTER = 1e-9  # a policy trained and evaluated in-process and on a worker: the same seeds, another process

TIMING = {"wall_time", "call_time_median", "call_time_p95", "call_time_p99", "call_time_max", "call_time_mean",
          "call_times"}  # fmt: skip

# 5 walls x 5 noise scales x 2 seeds x 2 zipped points x 2 solvers = 200 cheap cells (5 samples, 1-2 rollouts).
GRID = """
[run]
seeds = [0]
rollouts = 1
n_phases = 1
latency_phases = 1

[problems.wall]
factory = "point-mass-wall"
options = { duration = 0.25, dt = 0.05 }

[solvers]
names = ["lqr", "osqp-mpc"]

[solvers.options.osqp-mpc]
horizon = 5

[[sweeps]]
name = "grid"
[sweeps.grid]
problem.wall = [0.2, 0.4, 0.6, 0.8, 1.0]
noise_scale = [0.0, 0.1, 0.3, 1.0, 3.0]
seed = [0, 1]
[sweeps.zip]
"problem.accel_limit" = [1.0, 3.0]
rollouts = [1, 2]
"""


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _cells(out: Path) -> list[dict]:
    return json.loads((out / "metrics.json").read_text())["cells"]


def _slow_config(marker: Path, n: int, delay: float, bad: bool = False) -> str:
    """``n`` cells that each wait ``delay`` s (leaving a file in ``marker`` as they start), plus one bad one."""
    text = f"""
[run]
rollouts = 1
n_phases = 1
latency_phases = 1

[problems.slow]
factory = "sweep_cells:slow_wall"
options = {{ delay = {delay}, marker = "{marker}", duration = 0.25, dt = 0.05 }}

[solvers]
names = ["lqr"]

[[sweeps]]
name = "slow"
grid = {{ seed = {list(range(n))} }}
solvers = ["lqr"]
"""
    if bad:
        text += '\n[solvers.variants."lqr sideways"]\nsolver = "lqr"\noptions = { mode = "sideways" }\n'
        text += '\n[[scenarios]]\nname = "bad"\nsolvers = ["lqr sideways"]\n'
    return text


# ------------------------------------------------------------------------------------------- a cluster
def _stop(processes: list[subprocess.Popen]) -> None:
    """Terminate the processes; kill what is left after 15 s."""
    for proc in processes:
        if proc.poll() is None:
            proc.terminate()
    deadline = time.monotonic() + 15
    for proc in processes:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler and two single-threaded workers on localhost, as separate processes; yields (address, client)."""
    folder = tmp_path_factory.mktemp("cluster")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), str(ROOT), env.get("PYTHONPATH")]))
    scheduler_file = folder / "scheduler.json"
    logs = [open(folder / name, "w") for name in ("scheduler.log", "worker0.log", "worker1.log")]
    processes = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(scheduler_file)],
            env=env, stdout=logs[0], stderr=subprocess.STDOUT, cwd=folder,
        )
    ]  # fmt: skip
    client = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.is_file() or not scheduler_file.read_text().strip():
            if time.monotonic() > deadline or processes[0].poll() is not None:
                pytest.fail("the dask scheduler did not start: " + (folder / "scheduler.log").read_text()[-2000:])
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        for i in range(2):
            processes.append(
                subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1", "--nthreads",
                     "1", "--no-dashboard", "--local-directory", str(folder / f"w{i}")],
                    env=env, stdout=logs[i + 1], stderr=subprocess.STDOUT, cwd=folder,
                )
            )  # fmt: skip
        client = distributed.Client(address, timeout="30s", set_as_default=False)
        client.wait_for_workers(2, timeout=60)
        yield address, client
    finally:
        if client is not None:
            client.close()
        _stop(processes[1:])  # SIGTERM: the workers (and their nannies) close in well under a second
        _stop(processes[:1])
        for log in logs:
            log.close()


def _worker_pids(client) -> dict[str, int]:
    return client.run(os.getpid)


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


# ------------------------------------------------------------------------------------------- the config
def test_grid_and_zip_give_every_combination_with_its_values():
    cfg = load_config(GRID)
    assert len(cfg.cells) == 200
    first = cfg.cells[0]
    assert first.axes == {"problem.wall": 0.2, "noise_scale": 0.0, "seed": 0, "problem.accel_limit": 1.0,
                          "rollouts": 1}  # fmt: skip
    assert first.problem_options == {"duration": 0.25, "dt": 0.05, "wall": 0.2, "accel_limit": 1.0}
    assert first.scenario == "grid problem.wall=0.2, noise_scale=0, problem.accel_limit=1, rollouts=1"
    # zipped: accel_limit 3 always with 2 rollouts; the grid's axes every combination
    assert {(c.problem_options["accel_limit"], c.rollouts) for c in cfg.cells} == {(1.0, 1), (3.0, 2)}
    points = {(c.problem_options["wall"], c.noise_scale, c.seed, c.rollouts, c.solver) for c in cfg.cells}
    assert len(points) == 200 and len({c.cell_id for c in cfg.cells}) == 200
    # solver options as an axis, restricted to the solvers that take them
    text = GRID.split("[[sweeps]]")[0] + (
        '[[sweeps]]\nname = "h"\nsolvers = ["osqp-mpc"]\nnoise_scale = 0.1\n'
        "grid = { solver.horizon = [3, 5], n_phases = [1, 2], start = ['spread', 'nominal'] }\n"
    )
    cells = load_config(text).cells
    assert [(c.solver_options["horizon"], c.n_phases, c.start) for c in cells[:3]] == [
        (3, 1, "spread"), (3, 1, "nominal"), (3, 2, "spread")]  # fmt: skip
    assert len(cells) == 8 and all(c.noise_scale == 0.1 and c.axes.keys() == {"solver.horizon", "n_phases", "start"}
                                   for c in cells)  # fmt: skip


def test_the_old_noise_sweep_keeps_its_cells():
    cfg = load_config(GRID.split("[[sweeps]]")[0] + '[[sweeps]]\nname = "r"\nparameter = "noise_scale"\n'
                      "values = [0.0, 0.05]\n")  # fmt: skip
    assert [c.scenario for c in cfg.cells] == ["r noise_scale=0"] * 2 + ["r noise_scale=0.05"] * 2
    assert [c.axes for c in cfg.cells] == [{"noise_scale": 0.0}] * 2 + [{"noise_scale": 0.05}] * 2


BASE = GRID.split("[[sweeps]]")[0] + '[[sweeps]]\nname = "s"\n'


@pytest.mark.parametrize(
    ("sweep", "pattern"),
    [
        ("grid = { noise = [0.1] }", r"unknown axis 'noise'\. Did you mean 'noise_scale'\?"),
        ("grid = { cop_limit = [0.1] }", r"unknown axis 'cop_limit'.*'problem\.\w+'"),
        (
            "grid = { problem.wal = [0.1] }",
            r"'sweeps\[0\]\.grid\.problem\.wal' \(line \d+\).*no keyword 'wal'.*"
            r"Did you mean 'problem\.wall'",
        ),
        ("grid = { solver.qp_solver = ['daqp'] }", r"solver 'lqr': lqr has no option 'qp_solver'.*solvers = \[\.\.\]"),
        ('zip = { "problem.wall" = [0.1, 0.2], seed = [0] }', r"one length.*problem\.wall: 2, seed: 1"),
        ("grid = { seed = [0] }\nzip = { seed = [1] }", r"axis 'seed' is given twice"),
        ("noise_scale = 0.1\ngrid = { noise_scale = [0.2] }", r"both a fixed key of the sweep and an axis"),
        ("grid = { noise_scale = [] }", r"non-empty list"),
        ("grid = { noise_scale = 0.1 }", r"non-empty list"),
        ("grid = { noise_scale = [-1] }", r"non-negative numbers"),
        ("grid = { rollouts = [0] }", r"positive integers"),
        ("grid = { seed = [1.5] }", r"seeds must be non-negative integers"),
        ("grid = { start = ['middle'] }", r"'spread' or 'nominal'"),
        ("", r"a sweep needs axes"),
        ("grid = [1]", r"'sweeps\[0\]\.grid'.*table of axis"),
        ("problems = ['nowhere']\ngrid = { seed = [0] }", r"'sweeps\[0\]\.problems'"),
    ],
)
def test_bad_sweeps_say_what_is_wrong(sweep, pattern):
    with pytest.raises(ot.ConfigError, match=pattern):
        load_config(BASE + sweep + "\n")


def test_bad_execution_choices_are_typed_errors(tmp_path, monkeypatch):
    with pytest.raises(DistributedError, match="not both"):
        run_bench(GRID, out=tmp_path / "x", workers=2, scheduler="tcp://127.0.0.1:1")
    with pytest.raises(DistributedError, match="positive integer"):
        run_bench(GRID, out=tmp_path / "x", workers=0)
    with pytest.raises(DistributedError, match="could not reach a Dask scheduler"):
        from ocp_toolbox.lab.distributed import connect

        with connect(scheduler="tcp://127.0.0.1:9", announce=lambda line: None, timeout=2):
            pass
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if the extra were not installed
    with pytest.raises(DistributedError, match=r'pip install -e "\.\[distributed\]"'):
        run_bench(GRID, out=tmp_path / "x", workers=2)
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------------------------------- serial = cluster
@pytest.fixture(scope="module")
def serial_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "out"
    rows = run_bench(GRID, out=out, progress=False)
    return out, rows


def test_serial_sweep_writes_a_tidy_table_and_groups_the_report(serial_grid):
    import pandas as pd

    out, rows = serial_grid
    assert len(rows) == 200 and not any(r["error"] for r in rows)
    table = pd.read_parquet(out / "cells.parquet")
    csv = pd.read_csv(out / "cells.csv")
    assert len(table) == len(csv) == 200 and list(table.columns) == list(csv.columns)
    for column in ("cell_id", "problem.wall", "problem.accel_limit", "noise_scale", "rollouts", "seed",
                   "solver", "solver.horizon", "success_rate", "cost_mean", "call_time_median", "error"):  # fmt: skip
        assert column in table.columns
    assert table["cell_id"].is_unique
    assert table["solver.horizon"].isna().sum() == 100  # lqr cells leave it at the default
    records = tidy_table(rows)
    assert [r["cost_mean"] for r in records] == [r["cost_mean"] for r in rows]
    assert table["success_rate"].tolist() == [r["success_rate"] for r in rows]
    report = (out / "report.md").read_text()
    varying = "solver x noise_scale x rollouts x problem.accel_limit x problem.wall x solver.horizon"
    assert f"## Sweep grid: {varying}" in report
    assert "seeds 0, 1 pooled" in report and "measured serially" in report
    assert json.loads((out / "metrics.json").read_text())["meta"]["execution"]["mode"] == "serial"


def test_200_cells_same_metrics_with_two_local_workers(serial_grid, tmp_path, capsys):
    out, rows = serial_grid
    config = tmp_path / "grid.toml"
    config.write_text(GRID)
    assert main(["bench", "--config", str(config), "--out", str(tmp_path / "w"), "--workers", "2", "--quiet"]) == 0
    assert "dask dashboard: http" in capsys.readouterr().err
    cells = _cells(tmp_path / "w")
    assert _strip(cells) == _strip(_cells(out))
    assert json.loads((tmp_path / "w" / "metrics.json").read_text())["meta"]["execution"]["workers"] == 2
    assert "one task per worker process at a time" in (tmp_path / "w" / "report.md").read_text()


def test_200_cells_same_metrics_on_a_running_scheduler(serial_grid, cluster, tmp_path, capsys):
    out, _ = serial_grid
    address, _client = cluster
    config = tmp_path / "grid.toml"
    config.write_text(GRID)
    assert main(["bench", "--config", str(config), "--out", str(tmp_path / "c"), "--scheduler", address]) == 0
    assert "2 worker(s)" in capsys.readouterr().err
    assert _strip(_cells(tmp_path / "c")) == _strip(_cells(out))
    # the progress bar runs on the client
    run_bench(GRID.replace("[0.2, 0.4, 0.6, 0.8, 1.0]", "[0.2]"), out=tmp_path / "bar", scheduler=address,
              progress=True)  # fmt: skip
    assert "bench: 100%" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- faults
def test_a_worker_killed_mid_cell_loses_and_duplicates_nothing(cluster, tmp_path):
    address, client = cluster
    marker = tmp_path / "started"
    pids = set(_worker_pids(client).values())
    killed: list[int] = []

    def kill_the_first_busy_worker() -> None:
        started = _wait_for(lambda: sorted(marker.glob("*")) if marker.is_dir() else [], 60, "a cell to start")
        pid = int(started[0].name.split("-")[0])
        assert pid in pids
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    killer = threading.Thread(target=kill_the_first_busy_worker, daemon=True)
    killer.start()
    rows = run_bench(_slow_config(marker, 4, 1.0, bad=True), out=tmp_path / "out", scheduler=address,
                     progress=False)  # fmt: skip
    killer.join(timeout=10)
    assert killed, "no worker was killed"
    assert len(rows) == 5 and len({r["cell_id"] for r in rows}) == 5  # every cell exactly once
    good = [r for r in rows if r["solver"] == "lqr"]
    assert [r["seed"] for r in good] == [0, 1, 2, 3] and not any(r["error"] for r in good)
    bad = [r for r in rows if r["solver"] == "lqr sideways"]
    assert len(bad) == 1 and "SolverOptionError" in bad[0]["error"]  # a cell that raises is reported, as serially
    assert len(list(marker.glob("*"))) >= 5  # the killed cell started again elsewhere
    assert len(_cells(tmp_path / "out")) == 5
    client.wait_for_workers(2, timeout=60)  # the nanny restarts the killed worker for the next tests


def test_ctrl_c_on_the_client_leaves_the_previous_results(cluster, tmp_path):
    address, client = cluster
    client.wait_for_workers(2, timeout=60)
    out = tmp_path / "out"
    run_bench(GRID.replace("[0.2, 0.4, 0.6, 0.8, 1.0]", "[0.2]").replace("[0.0, 0.1, 0.3, 1.0, 3.0]", "[0.0]"),
              out=out, progress=False)  # fmt: skip
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    marker = tmp_path / "started"
    done = threading.Event()

    def interrupt() -> None:
        _wait_for(lambda: marker.is_dir() and any(marker.iterdir()), 60, "a cell to start")
        # Ctrl-C until it lands: Python drops a KeyboardInterrupt raised inside a finaliser (a future's
        # __del__, a collector pass), so one signal can be lost, as a user's first Ctrl-C can.
        while not done.is_set():
            os.kill(os.getpid(), signal.SIGINT)
            done.wait(0.5)

    def handler(signum, frame) -> None:  # the default's KeyboardInterrupt, but only while the run is going
        if not done.is_set():
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    thread = threading.Thread(target=interrupt, daemon=True)
    thread.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_bench(_slow_config(marker, 4, 2.0), out=out, scheduler=address, progress=False)
    finally:
        done.set()
        thread.join(timeout=70)  # no signal may reach pytest's own handler after this
        signal.signal(signal.SIGINT, previous)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no partial folder left
    _wait_for(lambda: not any(client.processing().values()), 30, "the cancelled cells to leave the cluster")


# ------------------------------------------------------------------------------------------- training
TRAIN = ["--problem", "point-mass-wall", "--kw", "duration=0.25", "--seeds", "0-1", "--iterations", "2",
         "--batch-size", "8", "--option", "value_fit_iterations=0", "--eval-rollouts", "3", "--eval-phases", "1",
         "--no-progress"]  # fmt: skip


@pytest.mark.skipif("fbsde" not in ot.available_solvers(), reason="needs the fbsde backend")
def test_train_one_policy_per_seed_serially_and_on_the_cluster(cluster, tmp_path, capsys):
    from ocp_toolbox.lab.training import train_command

    address, _client = cluster
    assert train_command("fbsde", [*TRAIN, "--out", str(tmp_path / "serial")]) == 0
    assert train_command("fbsde", [*TRAIN, "--out", str(tmp_path / "cluster"), "--scheduler", address]) == 0
    printed = capsys.readouterr().out
    assert printed.count("best: seed") == 2
    summaries = [json.loads((tmp_path / n / "summary.json").read_text()) for n in ("serial", "cluster")]
    for summary, name in zip(summaries, ("serial", "cluster")):
        files = {p.name for p in (tmp_path / name).iterdir()}
        assert files == {"seed-0.npz", "seed-1.npz", "best.npz", "summary.json"}
        assert [p["seed"] for p in summary["policies"]] == [0, 1]
        assert summary["evaluation"]["seed"] not in (0, 1)  # held-out rollouts: not a training seed
        ranked = sorted(summary["policies"], key=lambda p: (-p["evaluation"]["success_rate"],
                                                            p["evaluation"]["cost_mean"]))  # fmt: skip
        assert summary["best"]["seed"] == ranked[0]["seed"]
        best = (tmp_path / name / "best.npz").read_bytes()
        assert best == (tmp_path / name / summary["best"]["file"]).read_bytes()
    assert summaries[1]["execution"]["mode"] == "scheduler"
    assert summaries[0]["best"] == summaries[1]["best"]
    for a, b in zip(summaries[0]["policies"], summaries[1]["policies"]):
        assert a["evaluation"]["cost_mean"] == pytest.approx(b["evaluation"]["cost_mean"], rel=SERIAL_CLUSTER)
    ocp = ot.make_problem("point-mass-wall", duration=0.25)
    policy = ot.make_solver("fbsde", ocp, checkpoint=tmp_path / "cluster" / "best.npz")
    assert policy.trained


@pytest.mark.parametrize(
    ("extra", "pattern"),
    [
        (["--seeds", "3-1"], "runs backwards"),
        (["--seeds", "a"], "non-negative integers and ranges"),
        (["--seeds", "0,0"], "more than once"),
        (["--seeds", "0-1", "--seed", "2"], "not both"),
        (["--seeds", "0-1", "--eval-seed", "1"], "one of the training seeds"),
        (["--workers", "2"], "give --seeds too"),
        (["--seeds", "0", "--workers", "0"], "positive integer"),
    ],
)
@pytest.mark.skipif("fbsde" not in ot.available_solvers(), reason="needs the fbsde backend")
def test_bad_training_sweeps_exit_2_with_the_reason(extra, pattern, capsys, tmp_path):
    from ocp_toolbox.lab.training import train_command

    assert train_command("fbsde", ["--problem", "point-mass-wall", "--out", str(tmp_path / "x"), *extra]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and re.search(pattern, err), err
