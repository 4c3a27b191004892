"""`ocp-toolbox reproduce` end to end (shipped checkpoints): every figure and claim row is written.

The paper's experiments live beside its problem (``problems/lipm/reproduce.py``) and reach the
core's command only through the ``ocp_toolbox.reproductions`` entry point.
"""

from __future__ import annotations

import json
import re
from importlib.metadata import entry_points

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.lab import reproduce as core

pytestmark = pytest.mark.skipif(
    not {"fbsde", "osqp-mpc"} <= set(ot.available_solvers()), reason="needs the fbsde and osqp-mpc backends"
)
# Fig. 2's one-step optimum (the reproduction's QP solve) against the independent condensed QP here (CLARABEL).
ONE_STEP_END, ONE_STEP_COST = 1e-5, 1e-6
ONE_DECIMAL = 0.051  # the summary prints times and ratios to one decimal: half a unit of it, and a margin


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
    # The exact one-step optimum beside Fig. 2 (box +-0.075) against an independent condensed QP.
    fig2 = numbers["fig2_box0.075"]
    end_v, cost = one_step_optimum(box=0.075)
    assert fig2["optimum_end_std"] == pytest.approx(np.std(end_v), abs=ONE_STEP_END)
    assert fig2["optimum_end_mean"] == pytest.approx(np.mean(end_v), abs=ONE_STEP_END)
    assert fig2["optimum_cost_mean"] == pytest.approx(np.mean(cost), rel=ONE_STEP_COST)
    summary = (out / "summary.md").read_text()
    assert summary.count("| Fig. 2") == 4 and summary.count("| Fig. 5") == 4
    # Each Fig. 6 row reports the times of numbers.json and their measured ratio.
    fig6 = numbers["fig6"]
    policy = fig6["fbsde (policy)"]
    rows = re.findall(r"\| Fig\. 6: policy vs (.+?), 420 control computations \|[^|]*\| (.+?) \|", summary)
    assert {key for key, _ in rows} == set(fig6) - {"fbsde (policy)"} and rows
    for key, measured in rows:
        other = fig6[key]
        found = re.match(r"mean ([\d.]+) us vs ([\d.]+) us: ([\d.]+)x faster \(median ratio ([\d.]+)x\)", measured)
        assert found, measured
        mean_other, mean_policy, ratio, median_ratio = map(float, found.groups())
        assert mean_other == pytest.approx(other["mean"] * 1e6, abs=ONE_DECIMAL)
        assert mean_policy == pytest.approx(policy["mean"] * 1e6, abs=ONE_DECIMAL)
        assert ratio == pytest.approx(other["mean"] / policy["mean"], abs=ONE_DECIMAL)
        assert median_ratio == pytest.approx(other["median"] / policy["median"], abs=ONE_DECIMAL)
    assert "could not be made" not in summary and "failed" not in summary


def one_step_optimum(box: float, n: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """End velocities (x axis) and costs of the exact one-step optimum from Fig. 2's starts, by a condensed QP.

    Built here from the LIPM's physics, not from the toolbox: per axis the state is ``(c, v)``
    with ``c'' = w^2 (c - p)``, Euler-discretised over 35 samples of 0.02 s; the cost is
    ``sum_k dt (|x_k - r_k|^2 + 100 p_k^2) + 100 |x_N - r_N|^2`` with ``r`` the nominal orbit, and
    the CoP ``p`` is boxed at ``+-box``. The two axes are independent (and identical here).
    Fig. 2's starts: the nominal start with both velocities spread evenly over ``v0 +- 0.3``.
    """
    import qpsolvers
    import scipy.sparse as sp

    from problems import lipm

    g, dt, N = 9.81, 0.02, 35
    orbit = lipm.nominal_orbit()
    A = np.array([[1.0, dt], [dt * g, 1.0]])
    B = np.array([[0.0], [-dt * g]])
    # x_k = Phi_k x0 + Gam_k U
    Phi, Gam = [np.eye(2)], [np.zeros((2, N))]
    for k in range(N):
        G = A @ Gam[-1]
        G[:, k] += B[:, 0]
        Phi.append(A @ Phi[-1])
        Gam.append(G)
    weights = [dt] * N + [100.0]  # state-error weight of x_0..x_{N-1} (times dt) and of x_N
    end_v, cost = np.zeros(n), np.zeros(n)
    starts = orbit.v0[0] + 0.3 * np.linspace(-1.0, 1.0, n)
    for i, v in enumerate(starts):
        x0 = np.array([orbit.c0[0], v])
        P, q, const = 2 * dt * 100.0 * np.eye(N), np.zeros(N), 0.0
        for k, wk in enumerate(weights):
            d = Phi[k] @ x0 - orbit.states[k, [0, 2]]
            P += 2 * wk * Gam[k].T @ Gam[k]
            q += 2 * wk * Gam[k].T @ d
            const += wk * d @ d
        U = qpsolvers.solve_qp(
            sp.csc_matrix(P), q, lb=np.full(N, -box), ub=np.full(N, box), solver="clarabel", tol_gap_abs=1e-12
        )
        assert U is not None
        end_v[i] = (Phi[N] @ x0 + Gam[N] @ U)[1]
        cost[i] = 2 * (0.5 * U @ P @ U + q @ U + const)  # both axes
    return end_v, cost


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
