"""Smoke test of ``benchmarks/bench_rti.py --quick``: it runs, and what it reports is finite, with the right statuses.

The script runs in a subprocess (it sets the BLAS thread variables before numpy is imported, which
must not leak into this process). ``--quick`` has short horizons and no JIT: the figures mean
nothing, so only their kind is checked, plus the agreement of the SQP optimum with ipopt-ms's
where both are well posed at those horizons (cart-pole stabilisation, quadrotor).
"""

from __future__ import annotations

import json
import math

from conftest import run_benchmark

USABLE = {"solved", "solved-inaccurate", "soft-constraint fallback", "real-time iterate"}
CONTROLLERS = {"RTI DAQP", "RTI OSQP", "SQP/call<=20 DAQP", "ipopt-ms", "fatrop-ms"}
PEERS = {"nlpsol ipopt", "nlpsol fatrop", "sqpmethod RTI"}  # built from CasADi's parts; not on problems with rows


def finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def test_quick_run_reports_finite_figures_and_statuses(tmp_path):
    out = tmp_path / "rti.json"
    proc = run_benchmark("bench_rti.py", "--quick", "--json", str(out), timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = proc.stdout
    assert "machine:" in text and "cpu_count" in text
    for header in ("call med", "prep med", "fb med", "cost mean", "stands up", "max|du0|", "KKT res"):
        assert header in text
    data = json.loads(out.read_text())
    assert data["machine"]["blas_threads"]["OPENBLAS_NUM_THREADS"] is not None
    assert [p["problem"] for p in data["problems"]] == ["cartpole-stabilization", "pendulum", "planar-quadrotor"]
    assert [p["problem"] for p in data["solve_only"]] == ["cartpole-swing-up"]
    sweep = data["horizon_sweep"]  # --quick: the two horizons <= 50 of part 5
    assert "horizon sweep (part 5)" in text and "per-call time ~ H^" in text
    assert [row["horizon"] for row in sweep["rows"]] == [25, 50]
    for row in sweep["rows"]:
        for label in ("RTI DAQP", "ipopt-ms"):
            assert finite(row[label]["call_median"]) and row[label]["call_median"] > 0

    for p in data["problems"]:
        ctrls = p["controllers"]
        has_rows = p["problem"] == "planar-quadrotor"  # its path row: the peers refuse it
        assert set(ctrls) == (CONTROLLERS if has_rows else CONTROLLERS | PEERS), p["problem"]
        for label, c in ctrls.items():
            t = c["timing"]
            assert t["finite"], (p["problem"], label, t["notes"])
            assert t["calls"] == 11  # --quick: one loop of 12 samples, the first call apart
            for key in ("call_median", "call_p99", "feedback_median", "feedback_p99", "first_call_median"):
                assert finite(t[key]) and t[key] > 0, (p["problem"], label, key)
            assert finite(t["prep_median"]) and t["prep_median"] >= 0
            assert t["call_p99"] >= t["call_median"]
            assert set(t["statuses"]) <= USABLE, (p["problem"], label, t["statuses"])
            cl = c["closed_loop"]
            assert 0.0 <= cl["success_rate"] <= 1.0
            assert set(cl["statuses"]) <= USABLE | {"safe fallback"}
            if c["backend"] == "osqp-mpc":
                # ctrl.prepare(k) ran before every timed call: the call must not prepare again.
                assert t["prepared_in_call_count"] == 0, (p["problem"], label)
                assert finite(t["stats_preparation_time_median"]) and finite(t["stats_feedback_time_median"])
        ip = ctrls["ipopt-ms"]
        assert set(ip["timing"]["statuses"]) == {"solved"}
        assert ip["closed_loop"]["cost_mean_ratio"] == 1.0
        if p["problem"] == "pendulum":
            for c in ctrls.values():
                assert 0.0 <= c["closed_loop"]["stand_up_rate"] <= 1.0
                assert c["closed_loop"]["hold_rate"] <= c["closed_loop"]["stand_up_rate"]
                assert all(-math.pi <= a < math.pi for a in c["closed_loop"]["final_angle"])
        else:
            for label, c in ctrls.items():
                t, cl = c["timing"], c["closed_loop"]
                assert t["first_call_statuses"] == {"solved": 1}, (p["problem"], label)
                if label.startswith("RTI"):
                    assert set(t["statuses"]) == {"real-time iterate"}, (p["problem"], label)
                assert cl["success_rate"] == 1.0, (p["problem"], label)
                assert finite(cl["cost_mean"]) and 0.9 < cl["cost_mean_ratio"] < 1.2, (p["problem"], label)
            opt = p["optimum"]
            assert opt["ipopt"]["status"] == "solved"
            for label, s in opt["sqp"].items():
                assert s["status"] == "solved", (p["problem"], label)
                assert s["kkt_residual"] <= 1e-6
                assert abs(s["cost_rel_diff"]) < 1e-5, (p["problem"], label, s["cost_rel_diff"])
                assert s["du0_max"] < 1e-4, (p["problem"], label, s["du0_max"])
    for p in data["solve_only"]:
        assert p["optimum"]["ipopt"]["status"] == "solved"
        for s in p["optimum"]["sqp"].values():
            assert finite(s["cost"]) and finite(s["du0_max"])
