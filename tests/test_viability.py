"""The viability check: which starts any control in the box keeps within the constraints over the loop.

Closed-form cases on both sides of their boundary (a drifting integrator with a state row and a reset,
an unstable scalar system held by the divergence bound, a terminal row, the noise known in advance),
the LIPM's capture bound and its default-bench starts, a nonlinear problem through the NLP, bad input,
and the bench's tidy table and report.
"""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.harness import viability as viability_module
from ocp_toolbox.harness.evaluation import VIOLATION_TOLERANCE
from ocp_toolbox.lab.bench import load_config, run_bench, run_cell, tidy_table

MARGIN = 0.01  # how far from a boundary the starts of the both-sides checks lie


def scalar_ocp(step, dt=0.1, N=10, *, box=1.0, path=None, terminal=None, reset=None, diffusion=None) -> ot.OCP:
    """A scalar discrete OCP ``x+ = step(x, u)`` with ``|u| <= box``; rows as ``(expr_of_x_u, lb, ub)``."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    kw = {}
    if path is not None:
        expr, lb, ub = path(x, u)
        kw.update(path_constraints=expr, path_bounds=([lb], [ub]))
    if terminal is not None:
        expr, lb, ub = terminal(x)
        kw.update(terminal_constraints=expr, terminal_bounds=([lb], [ub]))
    return ot.OCP(
        states=x, controls=u, dynamics=step(x, u), dt=dt, phase_duration=N * dt, running_cost=u**2,
        discretization="discrete", control_bounds=([-box], [box]), reset=reset, diffusion=diffusion, **kw,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------- closed-form cases
def test_a_drifting_integrator_with_a_state_row_and_a_reset_is_viable_exactly_above_its_threshold():
    """``x+ = x + dt (u - d)``, ``|u| <= 1``, ``x >= 0``, reset ``x -> x + r``: x0 >= K dt (d - 1) - (P - 1) r.

    With ``u = 1`` throughout the state falls by ``dt (d - 1)`` a sample and rises by ``r`` at each reset;
    its lowest value is the last phase end (before its reset), so the least worst violation is
    ``max(0, threshold - x0)``.
    """
    dt, N, d, r, P = 0.1, 10, 3.0, 0.5, 3
    ocp = scalar_ocp(lambda x, u: x + dt * (u - d), dt, N, path=lambda x, u: (x, 0.0, np.inf), reset=(np.eye(1), [r]))
    threshold = P * N * dt * (d - 1) - (P - 1) * r  # 6 - 1 = 5
    starts = np.array([[threshold + MARGIN], [threshold - MARGIN], [threshold - 1.0]])
    v = ot.viability(ocp, starts, P)
    assert v.method == "lp" and v.exact and v.n_samples == P * N
    assert v.recoverable == [True, False, False]
    assert v.min_violation == pytest.approx([0.0, MARGIN, 1.0], abs=1e-7)
    assert v.tolerance == VIOLATION_TOLERANCE and v.n_recoverable == 1 and v.n_unrecoverable == 2
    assert np.all(np.abs(v.plan) <= 1.0)


def test_an_unstable_scalar_system_is_viable_within_the_divergence_bound_it_can_be_held_to():
    """``x+ = 2 x + u``, ``|u| <= 1``: the excess ``|x| - 1`` doubles a sample at best, so over ``K`` samples
    ``|x_k| <= bound`` holds exactly for ``|x0| <= 1 + (bound - 1) / 2**K``; without a bound every start is."""
    K, bound = 6, 10.0
    ocp = scalar_ocp(lambda x, u: 2 * x + u, 1.0, K)
    threshold = 1 + (bound - 1) / 2**K
    starts = np.array([[threshold - MARGIN], [threshold + MARGIN], [-threshold + MARGIN], [-threshold - MARGIN]])
    v = ot.viability(ocp, starts, 1, divergence_bound=bound)
    assert v.recoverable == [True, False, True, False]
    assert v.min_violation[1] == pytest.approx(2**K * MARGIN, rel=1e-6)  # the last state's excess over the bound
    assert ot.viability(ocp, starts, 1, divergence_bound=math.inf).recoverable == [True] * 4


def test_a_terminal_row_is_judged_at_every_phase_end():
    """``x+ = x + dt u``, ``|x_N| <= eps`` at the phase end: reachable exactly from ``|x0| <= N dt + eps``."""
    dt, N, eps = 0.1, 10, 0.05
    ocp = scalar_ocp(lambda x, u: x + dt * u, dt, N, terminal=lambda x: (x, -eps, eps))
    threshold = N * dt + eps
    v = ot.viability(ocp, [[threshold - MARGIN], [threshold + MARGIN], [-threshold - MARGIN]], 1)
    assert v.recoverable == [True, False, False]
    assert v.min_violation[1:] == pytest.approx([MARGIN, MARGIN], abs=1e-7)


def test_the_noise_is_the_rollouts_own_known_in_advance():
    """Noisy ``x+ = x + dt (u - d) + w``, ``x >= 0``: the threshold is ``max_k (k dt (d - 1) - W_k)``, ``W_k``
    the sum of the first ``k`` increments of ``simulate``'s draws for the seed."""
    dt, N, d, scale, seed = 0.1, 20, 2.0, 0.5, 3
    ocp = scalar_ocp(lambda x, u: x + dt * (u - d), dt, N, path=lambda x, u: (x, 0.0, np.inf), diffusion=[[1.0]])
    draws = ot.draw_noise(seed, 2, N, 1)
    W = np.cumsum(draws[..., 0] * scale * math.sqrt(dt), axis=1)  # (B, K): W_k after k samples
    need = (np.arange(1, N + 1) * dt * (d - 1) - W).max(axis=1)
    starts = np.array([[need[0] + MARGIN], [need[1] - MARGIN]])
    v = ot.viability(ocp, starts, 1, scale, seed)
    assert v.recoverable == [True, False]
    assert v.min_violation[1] == pytest.approx(MARGIN, abs=1e-7)
    assert ot.viability(ocp, starts, 1, noise=draws, noise_scale=scale).recoverable == [True, False]
    # Without the noise the second start is judged on another loop: nearer or farther from its threshold.
    quiet = (np.arange(1, N + 1) * dt * (d - 1)).max()
    assert ot.viability(ocp, starts, 1).recoverable == [bool(s >= quiet) for s in starts[:, 0]]


# ------------------------------------------------------------------------------------------- the LIPM
def euler_capture_interval(ocp: ot.OCP, a: float) -> tuple[float, float]:
    """The start velocities (one axis) whose error the CoP box ``|p| <= a`` can hold, in the Euler model.

    Per step from ``c = -L/2`` the end velocity is ``alpha v + gamma (-L/2) + sum_j beta_j p_j``; the
    reset keeps it. Holdable: ``|v - v*| <= a sum|beta| / (alpha - 1)`` about the fixed point ``v*``.
    """
    dt, N, w2 = ocp.dt, ocp.N, 9.81
    A = np.array([[1.0, dt], [w2 * dt, 1.0]])
    B = np.array([0.0, -w2 * dt])
    gamma, alpha = np.linalg.matrix_power(A, N)[1]
    beta = np.array([(np.linalg.matrix_power(A, N - 1 - j) @ B)[1] for j in range(N)])
    c0 = ocp.initial_state[1]
    centre = gamma * c0 / (1 - alpha)  # the fixed point with p = 0: v = alpha v + gamma c0
    half = a * np.abs(beta).sum() / (alpha - 1)
    return centre - half, centre + half


def test_the_lipm_capture_bound_decides_which_start_velocities_are_recoverable():
    ocp = ot.make_problem("lipm")
    low, high = euler_capture_interval(ocp, 0.075)
    assert (low, high) == pytest.approx((1.2990, 1.8986), abs=1e-4)  # the numbers on docs/paper.md
    starts = np.tile(ocp.initial_state, (4, 1))
    starts[:, 3] = [low - MARGIN, low + MARGIN, high - MARGIN, high + MARGIN]
    # Over 12 steps an excess of 0.01 m/s grows past the divergence bound (by alpha**12 ~ 3e7).
    assert ot.viability(ocp, starts, 12).recoverable == [False, True, True, False]
    # Over the bench's 8 steps the boundary lies just outside: [1.2981, 1.8995] (docs/paper.md).
    starts[:, 3] = [1.2976, 1.2986, 1.8990, 1.9000]
    assert ot.viability(ocp, starts, 8).recoverable == [False, True, True, False]


def test_the_default_bench_lipm_starts_0_and_2_are_unrecoverable_and_the_others_recoverable():
    """The default bench's spread starts (6, seed 0, 8 steps): two lie below the capture interval.

    Start 0 has ``vy`` 1.278 (and ``vx`` 1.292), start 2 ``vy`` 1.269: below 1.299 m/s, the slowest
    velocity the +-0.075 CoP box can hold; the others lie inside the interval.
    """
    ocp = ot.make_problem("lipm")
    starts = ocp.sample_initial_states(6, 0)
    low, high = euler_capture_interval(ocp, 0.075)
    assert [bool(((starts[:, 2:] >= low) & (starts[:, 2:] <= high)).all(axis=1)[i]) for i in range(6)] == [
        False, True, False, True, True, True,
    ]  # fmt: skip
    for scale in (0.0, 0.1):
        v = ot.viability(ocp, starts, 8, scale, 0)
        assert v.recoverable == [False, True, False, True, True, True]
        assert v.min_violation[[0, 2]].min() > 100  # far past the divergence bound: no borderline verdict
    json.dumps(v.as_dict())  # plain data


def test_the_velocity_constraint_is_judged_too():
    """``v >= v_min``: with ``v_min`` above the capture interval's top no start can be held (noiseless)."""
    ocp = ot.make_problem("lipm", v_min=1.0)
    assert ot.viability(ocp, ocp.initial_state, 2).recoverable == [True]
    fast = ot.make_problem("lipm", v_min=2.0)  # the nominal orbit runs at about 1.6 m/s
    v = ot.viability(fast, fast.initial_state, 2)
    assert v.recoverable == [False] and v.min_violation[0] > 0.1


# ------------------------------------------------------------------------------------------- nonlinear problems
def test_a_nonlinear_problem_goes_through_the_nlp_and_certifies_a_viable_start():
    ocp = ot.make_problem("pendulum")
    v = ot.viability(ocp, ocp.initial_state, 1)
    assert v.method == "nlp" and not v.exact
    assert v.recoverable == [True] and v.min_violation[0] <= VIOLATION_TOLERANCE
    assert v.status == ["Solve_Succeeded"]


def test_a_local_nlp_optimum_above_the_tolerance_is_unknown_not_unrecoverable():
    """``x+ = x + dt (x^2 + u)``, ``|u| <= 1``, ``x <= 1``: from 0.5 the control pulls it down; from 1.2 the
    state rises whatever the control, but an NLP's optimum is only local: unknown, not guessed."""
    dt = 0.1
    ocp = scalar_ocp(lambda x, u: x + dt * (x**2 + u), dt, 10, path=lambda x, u: (x, -np.inf, 1.0))
    v = ot.viability(ocp, [[0.5], [1.2]], 1)
    assert v.method == "nlp"
    assert v.recoverable == [True, None]
    assert v.min_violation[1] > 0.2  # the first step alone leaves x >= 1.2 + dt (1.44 - 1) > 1


def test_a_solver_failure_is_unknown(monkeypatch):
    class Failing:
        def __call__(self, **kwargs):
            return {"x": ca.DM.nan(kwargs["lbx"].size)}

        def stats(self):
            return {"success": False, "return_status": "numerical trouble"}

    real = viability_module._transcribe

    def broken(*args, **kwargs):
        tr = real(*args, **kwargs)
        tr.solver = Failing()
        return tr

    monkeypatch.setattr(viability_module, "_transcribe", broken)
    ocp = scalar_ocp(lambda x, u: x + 0.1 * u, path=lambda x, u: (x, 0.0, np.inf))  # a fresh problem: not cached
    v = ot.viability(ocp, [[1.0], [-1.0]], 1)
    assert v.recoverable == [None, None] and np.isnan(v.min_violation).all()
    assert v.status == ["numerical trouble"] * 2
    assert v.as_dict()["min_violation"] == [None, None]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ocp": "lipm"}, "expects an ocp_toolbox.OCP"),
        ({"x0": [1.0, 2.0]}, "x0"),
        ({"x0": [[math.nan]]}, "finite"),
        ({"n_phases": 0}, "n_phases must be a positive integer"),
        ({"n_phases": 1.5}, "n_phases must be a positive integer"),
        ({"noise_scale": -1.0}, "noise_scale must be a non-negative number"),
        ({"divergence_bound": 0.0}, "divergence_bound must be a positive number"),
        ({"noise": np.zeros((1, 3, 1))}, r"noise must have shape \(B, K, nw\) = \(1, 10, 1\)"),
    ],
)
def test_bad_input_is_refused_with_a_typed_error(kwargs, match):
    args = {"ocp": scalar_ocp(lambda x, u: x + 0.1 * u), "x0": [[0.0]], **kwargs}
    with pytest.raises(ot.InvalidInputError, match=match):
        ot.viability(args.pop("ocp"), args.pop("x0"), **args)


# ------------------------------------------------------------------------------------------- the bench
LONG = """
[run]
seeds = [0]
rollouts = 3
n_phases = 8
latency_phases = 1

[problems.lipm]
factory = "lipm"

[solvers]
names = ["lqr"]

[[scenarios]]
name = "noiseless"
noise_scale = 0.0
"""


def test_the_tidy_table_and_the_report_say_which_starts_are_recoverable(tmp_path):
    """Three of the default's starts over its 8 steps: starts 0 and 2 are lost for every controller."""
    out = tmp_path / "run"
    (row,) = run_bench(LONG, out=out, progress=False)
    assert row["recoverable"] == [False, True, False]
    assert row["recoverable_starts"] == 1 and row["unrecoverable_starts"] == 2 and row["recoverable_method"] == "lp"
    assert row["success_rate_recoverable"] == float(row["rollout_success"][1])
    assert not any(s for s, f in zip(row["rollout_success"], row["recoverable"]) if f is False)  # none beats the bound
    (record,) = tidy_table([row])
    for column in ("recoverable", "recoverable_starts", "unrecoverable_starts", "success_rate_recoverable"):
        assert record[column] == row[column]
    header = (out / "cells.csv").read_text().splitlines()[0].split(",")
    assert {"recoverable", "recoverable_starts", "success_rate_recoverable"} <= set(header)
    data = json.loads((out / "metrics.json").read_text())
    assert data["cells"][0]["recoverable"] == [False, True, False]
    report = (out / "report.md").read_text()
    assert "Recoverable: a start that some control sequence in the box keeps" in report
    assert "Recoverable starts: 1 of 3; no controller keeps starts 0, 2 within the constraints." in report
    assert "| success | recoverable | success (recov.) |" in report
    assert f"| {row['success_rate']:.0%} | 1/3 | {row['success_rate_recoverable']:.0%} |" in report
    # The cell run alone gets the same verdicts.
    alone = run_cell(load_config(LONG).cells[0])
    assert {k: alone[k] for k in ("recoverable", "success_rate_recoverable")} == {
        k: row[k] for k in ("recoverable", "success_rate_recoverable")
    }


def test_a_loop_in_seconds_is_checked_over_the_samples_simulate_runs() -> None:
    """``duration=`` as ``simulate`` takes it: a 3 s loop of a problem whose default horizon is 2 s, one block."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    ocp = ot.OCP(
        states=x,
        controls=u,
        dynamics=x + 0.1 * u,  # x+ = x + 0.1 u, |u| <= 1: the state moves at most 0.1 a sample
        dt=0.1,
        phase_duration=None,
        horizon=2.0,
        running_cost=u**2,
        control_bounds=([-1.0], [1.0]),
        path_constraints=x,
        path_bounds=([-np.inf], [0.0]),
        discretization="discrete",
    )
    # From x0 = 2.5 the row x <= 0 holds from sample 25 on at best: broken on x_1..x_25 in any 3 s loop.
    v = ot.viability(ocp, [[2.5], [-0.1]], duration=3.0)
    assert v.n_samples == 30 and v.recoverable == [False, True]
    np.testing.assert_allclose(v.min_violation[0], 2.4, atol=1e-9)  # x_1 = 2.5 - 0.1 at best
    with pytest.raises(ot.OCPToolboxError, match="not both"):
        ot.viability(ocp, [0.0], n_phases=1, duration=2.0)
