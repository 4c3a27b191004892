"""Smoke test of ``benchmarks/bench_mpc.py --osqp-profile``: the table, then OSQP's own timers of every solve.

The figures mean nothing at 10 steps; what is checked is that the profile accounts for every solve
and that its parts are consistent (ADMM and polishing inside OSQP's run time, iterations counted).
"""

from __future__ import annotations

import ast
import re

from conftest import run_benchmark


def test_osqp_profile_accounts_for_every_solve():
    proc = run_benchmark("bench_mpc.py", "--steps", "10", "--repeats", "1", "--solvers", "osqp", "--osqp-profile")
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = proc.stdout
    assert "| osqp-mpc qp_solver=osqp (direct)" in text and "| solved" in text
    head = re.search(r"where the default OSQP's calls go \((\d+) solves in (\d+) calls", text)
    assert head is not None, text[-2000:]
    solves, calls = int(head.group(1)), int(head.group(2))
    assert calls == 10 and solves >= calls  # one QP a call at least (a fallback would add one)

    def us(label: str) -> float:
        return float(re.search(rf"{label}\s+(-?[\d.]+) us", text).group(1))

    run_time, admm, polish = us("OSQP run_time"), us(r"ADMM \(solve_time\)"), us("polishing")
    assert 0 < admm <= run_time and 0 <= polish <= run_time
    statuses = ast.literal_eval(re.search(r"polishing\s+[\d.]+ us\s+\((\{.*\})\)", text).group(1))
    assert sum(statuses.values()) == solves
    iterations = re.search(r"iterations\s+median (\d+) \(min (\d+), max (\d+)\)", text)
    assert 1 <= int(iterations.group(2)) <= int(iterations.group(1)) <= int(iterations.group(3))
