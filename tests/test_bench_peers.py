"""Smoke test of ``benchmarks/bench_peers.py --quick``: the table, the files, each peer's agreement, a missing peer.

``--quick`` runs the time-invariant LQ box problem (two masses on springs, horizon 30) for 5
samples from the nominal start, noiseless and noisy, for every toolbox backend that takes it and
every peer installed here. The script runs once, in a subprocess (it sets the BLAS thread variables
before numpy is imported, which must not leak into this process); the tests read what it wrote.

Tolerances on the controls of the noiseless rollout from the nominal start, against ``ipopt-ms``'s:

- do-mpc, rockit, CasADi Opti: 1e-4. Each solves the same convex QP with IPOPT at its default
  ``tol = 1e-8`` (as ``ipopt-ms`` does); interior-point answers at an active bound sit about
  ``mu / multiplier`` inside it, so they differ by ~1e-7 here (measured 5e-8 over these samples,
  3e-6 over 60).
- python-control: 1e-3. scipy's SLSQP stops at ``ftol = 1e-10`` on the cost with finite-difference
  gradients: a cost error ``e`` allows a control error of ``sqrt(2 e J / lambda_min)`` with ``J ~ 3``
  and the condensed Hessian's smallest eigenvalue ``~0.02`` (``2 dt R``), about 2e-4 (measured 7e-6).
- TinyMPC (both rows): 0.15, and the closed-loop cost within 1 %. It does not solve the OCP: its
  terminal weight is its own (the cost-to-go of ``Q + rho I``, ``R + rho I``) and its tolerance
  1e-3; its first controls differ by ~0.06 of a box of +-0.5 (the tightened row differs by as much,
  so the difference is the terminal weight, not the tolerance).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_benchmark

SCRIPT = ROOT / "benchmarks" / "bench_peers.py"

#: Peer row -> (module that must import, control tolerance against ipopt-ms; see the module docstring).
PEER_TOLERANCE = {
    "do-mpc": ("do_mpc", 1e-4),
    "rockit": ("rockit", 1e-4),
    "casadi-opti": ("casadi", 1e-4),
    "python-control": ("control", 1e-3),
    "tinympc": ("tinympc", 0.15),
    "tinympc tol=1e-7": ("tinympc", 0.15),
}
TOOLBOX_ROWS = {"osqp-mpc", "osqp-mpc qp_solver=daqp", "ipopt-ms", "lqr"}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, dict, Path]:
    """One ``--quick`` run of the script: its process, its peers.json and its output folder."""
    out = tmp_path_factory.mktemp("bench-peers")
    proc = run_benchmark("bench_peers.py", "--quick", "--out", str(out))
    data = json.loads((out / "peers.json").read_text()) if (out / "peers.json").exists() else {}
    return proc, data, out


def rows_of(data: dict) -> dict[str, dict]:
    (problem,) = data["problems"]
    return {r["label"]: r for r in problem["rows"]}


def test_quick_run_prints_the_table_and_writes_its_files(quick_run) -> None:
    proc, data, out = quick_run
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = proc.stdout
    assert "| controller | from | formulation | version | exact |" in text
    assert "median us" in text and "p99 us" in text and "rel. diff vs ipopt-ms" in text
    assert "versions: ocp-toolbox" in text
    assert (out / "peer_times.png").stat().st_size > 1000
    assert not list(out.glob(".*partial*")), "a temporary file was left behind"
    assert data["ok"] is True and data["flags"] == []
    assert [p["key"] for p in data["problems"]] == ["lq"]
    rows = rows_of(data)
    assert TOOLBOX_ROWS <= set(rows)
    for label, r in rows.items():
        assert r["error"] is None, (label, r["error"])
        assert r["calls_timed"] == 4  # 5 samples, the first (the warm-up) apart
        assert 0 < r["call_median_s"] <= r["call_p99_s"], label
        assert len(r["cost_noiseless"]) == len(r["cost_noisy"]) == 1
        assert all(s in ("solved", "solved-inaccurate") for s in r["statuses"]), (label, r["statuses"])
        assert f"| {label} |" in text
    assert rows["ipopt-ms"]["rel_diff_max"] == 0.0
    for label, r in rows.items():  # every exact MPC within the tolerance the run states
        if r["exact"]:
            assert r["rel_diff_max"] <= data["problems"][0]["tolerance"], label


@pytest.mark.parametrize("label", list(PEER_TOLERANCE))
def test_each_installed_peer_agrees_with_ipopt_ms(quick_run, label: str) -> None:
    module, tol = PEER_TOLERANCE[label]
    pytest.importorskip(module)
    proc, data, _ = quick_run
    assert data, proc.stderr[-3000:]
    rows = rows_of(data)
    assert label in rows, f"{label} is installed but did not run: {data['problems'][0]['notes']}"
    r, ref = rows[label], rows["ipopt-ms"]
    du = np.abs(np.array(r["u_nominal"]) - np.array(ref["u_nominal"])).max()
    assert du <= tol, (label, du)
    if label.startswith("tinympc"):
        assert not r["exact"]
        assert r["rel_diff_max"] < 1e-2, r["rel_diff_max"]
    else:
        assert r["exact"] and r["version"].split()[-1][0].isdigit()
        assert r["rel_diff_max"] <= 1e-6, r["rel_diff_max"]


def test_a_missing_peer_is_skipped_with_its_install_line(monkeypatch, capsys, tmp_path) -> None:
    """tinympc made unimportable: one printed line says how to install it (and why not through the extra)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # the script sets them if unset
        monkeypatch.setenv(var, os.environ.get(var, "1"))
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("bench_peers_under_test", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, bench)  # dataclasses look their module up there
    spec.loader.exec_module(bench)
    monkeypatch.setitem(sys.modules, "tinympc", None)  # import tinympc raises ImportError
    import peers

    ok, version = peers.installed(peers.peer_module("tinympc"))
    assert (ok, version) == (False, None)
    rc = bench.main(["--quick", "--peers", "tinympc", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    lines = [line for line in text.splitlines() if "tinympc: skipped" in line]
    assert len(lines) == 1, text
    assert "pip install --no-deps tinympc" in lines[0] and "scipy<1.12" in lines[0]
    assert rc == 0
    data = json.loads((tmp_path / "peers.json").read_text())
    assert not any(r["label"].startswith("tinympc") for r in data["problems"][0]["rows"])
