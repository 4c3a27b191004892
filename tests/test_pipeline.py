"""The plan pipeline: a toy backend of one method runs through the template, the harness and the bench.

The toy is what ``docs/design.md`` shows a newcomer: the Riccati plan of the problem's
linear-quadratic approximation with its controls clipped into the box, blind to every row. The
template gives it the rest: the acceptance (its plan is refused where it breaks a hard row),
the soft attempt (its "softened problem" ignores the rows, so its plan is the fallback), the
statuses, the safe plan, the controller's fallbacks. Checked against the ``lqr`` backend (the
same Riccati recursion of the core, another pipeline) and the LIPM's feasibility facts.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.solution import plan_violations
from ocp_toolbox.lq.riccati import LQApproximation
from problems import lipm


# ----------------------------------------------------------------------------- the toy backend (29 lines)
class ClippedRiccati(ot.PipelineSolver):
    """The Riccati plan of the problem's LQ approximation, each control clipped into the box; no rows."""

    name = "toy-clipped-riccati"
    box_tolerance = math.inf  # the plan is clipped by construction
    soften = True  # whether it offers a "softened problem" (the same plan, every row relaxed)

    def __init__(self, ocp: ot.OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        self.lq = LQApproximation(ocp, who=self.name, parameter_values=self.parameter_values)

    def attempt(self, kind, x0, start, guess, hard=None, sample=None) -> ot.Attempt:
        t0 = time_now()
        K, k, _ = self.lq.backward_pass(start, self.horizon)
        U = np.empty((self.horizon, self.ocp.nu))

        def control(j: int, x: np.ndarray) -> np.ndarray:
            U[j] = np.clip(K[j] @ x + k[j], self.ocp.u_lb, self.ocp.u_ub)
            return U[j]

        self.ocp.rollout(x0, control, start, self.horizon, self.parameter_values)
        return ot.Attempt(U, ot.Status.SOLVED, "riccati", 1, time_now() - t0)

    def has_soft_problem(self, hard: ot.Attempt) -> bool:
        return self.soften

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        self.lq.set_parameter_values(table)


class WithoutSoftProblem(ClippedRiccati):
    name = "toy-clipped-riccati-hard"
    soften = False


def time_now() -> float:
    import time

    return time.perf_counter()


@pytest.fixture()
def toys():
    for cls in (ClippedRiccati, WithoutSoftProblem):
        ot.register_solver(cls)
    yield
    for cls in (ClippedRiccati, WithoutSoftProblem):
        ot.unregister_solver(cls.name)


def start_with_velocity(ocp: ot.OCP, v: float) -> np.ndarray:
    x0 = ocp.initial_state.copy()
    x0[2:] = v
    return x0


# ----------------------------------------------------------------------------- the toy through the template
def test_the_toy_equals_lqr_where_the_box_does_not_bind(toys) -> None:
    """From the nominal start the LIPM's optimum lies inside the box: the toy's plan is the LQR's to round-off."""
    ocp = lipm.walking_ocp()
    toy = ot.make_solver("toy-clipped-riccati", ocp)
    sol, ref = toy.solve(ocp.initial_state), ot.make_solver("lqr", ocp).solve(ocp.initial_state)
    assert sol.status is ot.Status.SOLVED and sol.success
    assert np.abs(ref.u).max() < ocp.u_ub.min()  # the box does not bind here
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-12)
    assert sol.cost == pytest.approx(ref.cost, rel=1e-12)
    assert set(ot.contract.solution.STATS_KEYS) <= set(sol.stats) and sol.stats["iterations"] == 1
    assert sol.stats["violation"] == 0.0 and sol.stats["solver_status"] == "riccati"


def test_a_plan_that_breaks_a_row_takes_the_soft_attempt_or_the_safe_plan(toys) -> None:
    """With vx, vy >= 1 the one-step problem is infeasible from 1.368 m/s (DESIGN.md): the toy's plan breaks it."""
    ocp = lipm.walking_ocp(v_min=1.0)
    x0 = start_with_velocity(ocp, 1.368)
    soft = ot.make_solver("toy-clipped-riccati", ocp).solve(x0)
    assert soft.status is ot.Status.SOFT_FALLBACK and soft.success
    assert soft.stats["hard_status"] == ot.Status.NUMERICAL_ERROR.value
    assert soft.stats["violation"] > 1e-3 and soft.stats["iterations"] == 2
    hard = ot.make_solver("toy-clipped-riccati-hard", ocp).solve(x0)
    assert hard.status is ot.Status.NUMERICAL_ERROR and not hard.success
    assert "breaks a hard row" in hard.stats["note"] and "safe control" in hard.stats["note"]
    np.testing.assert_array_equal(hard.u, np.tile(ot.safe_control(ocp), (hard.u.shape[0], 1)))
    # Where the plan meets the rows (vx, vy >= 0.5: the nominal orbit dips to 0.944 m/s), it is accepted as it is.
    loose = lipm.walking_ocp(v_min=0.5)
    ok = ot.make_solver("toy-clipped-riccati-hard", loose).solve(loose.initial_state)
    assert ok.status is ot.Status.SOLVED and ok.stats["violation"] == 0.0


@pytest.mark.parametrize("bad", [np.inf, np.nan])
def test_a_non_finite_answer_is_never_clipped_into_the_box(bad: float) -> None:
    """Even with no box tolerance (the toy clips), an infinite or NaN control is a failed solve, not a box corner."""

    class Diverging(ClippedRiccati):
        def attempt(self, *args: Any, **kwargs: Any) -> ot.Attempt:
            answer = super().attempt(*args, **kwargs)
            answer.U[3] = bad
            return answer

    ocp = lipm.walking_ocp()
    sol = Diverging(ocp).solve(ocp.initial_state)
    assert sol.status is ot.Status.NUMERICAL_ERROR and "not finite" in sol.stats["note"]
    assert np.isfinite(sol.u).all() and np.isfinite(sol.cost)


def test_the_toy_in_closed_loop_matches_receding_lqr_and_reports_its_fallbacks(toys) -> None:
    ocp = lipm.walking_ocp()
    starts = ocp.sample_initial_states(3, 0)
    toy = ot.make_solver("toy-clipped-riccati", ocp)
    traj = ot.simulate(ocp, toy.controller(), starts, n_phases=2, noise_scale=0.1, seed=0)
    ref = ot.simulate(ocp, ot.make_solver("lqr", ocp, mode="receding").controller(), starts, 2, 0.1, 0)
    m = ot.evaluate(ocp, traj)
    assert m["statuses"] == {"solved": traj.u.shape[0] * traj.u.shape[1]}
    assert np.isfinite(traj.x).all() and m["max_control_violation"] == 0.0
    # Receding LQR applies the first control of the same Riccati plan, clipped: the same closed loop.
    np.testing.assert_allclose(traj.u, ref.u, rtol=0, atol=1e-9)
    # On the constrained problem the hard-only toy's plans break the row from slow starts: the controller
    # falls back (the last good plan's next control, else the safe control) and says so, never a NaN.
    vmin = lipm.walking_ocp(v_min=1.0)
    slow = np.stack([start_with_velocity(vmin, 1.368), start_with_velocity(vmin, 1.668)])
    hard = ot.make_solver("toy-clipped-riccati-hard", vmin)
    run = ot.simulate(vmin, hard.controller(), slow, n_phases=1, noise_scale=0.0, seed=0)
    statuses = ot.evaluate(vmin, run)["statuses"]
    assert statuses.get("safe fallback", 0) > 0 and np.isfinite(run.u).all()


def test_an_attempt_that_measures_its_rows_is_judged_as_the_priced_one(toys) -> None:
    """The controller takes an attempt with its own ``violations`` without pricing it: the same judgement.

    A toy that measures its rows (as the condensed QP does) and the one priced by the template run
    the same closed loops on the constrained LIPM, slow starts included (its plans break the row
    there: soft attempts, and a row broken by less than the tolerance accepted): same controls,
    statuses and reported violations, and a measured violation over the tolerance is never taken.
    """

    class MeasuresItsRows(ClippedRiccati):
        name = "toy-measures-rows"

        def attempt(self, *args: Any, **kwargs: Any) -> ot.Attempt:
            answer = super().attempt(*args, **kwargs)
            x0, start = args[1], args[2]
            X, _ = self.ocp.plan_cost(x0, answer.U, start, self.parameter_values)
            answer.in_box = True
            answer.violations = plan_violations(self.ocp, X, answer.U, start, self.parameter_values)
            return answer

    vmin = lipm.walking_ocp(v_min=0.9)  # the nominal orbit dips to 0.944 m/s: met from the nominal start
    starts = np.stack([vmin.initial_state, start_with_velocity(vmin, 0.7), start_with_velocity(vmin, 1.5)])
    measured, priced = MeasuresItsRows(vmin), ClippedRiccati(vmin)
    runs = [ot.simulate(vmin, s.controller(), starts, n_phases=2, noise_scale=0.1, seed=3) for s in (measured, priced)]
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    statuses = [ot.evaluate(vmin, run)["statuses"] for run in runs]
    assert statuses[0] == statuses[1]
    assert statuses[0].get("solved", 0) > 0 and statuses[0].get("soft-constraint fallback", 0) > 0  # both seen
    # One call whose measured violation is over the tolerance: refused as the priced plan is, never taken.
    ctrl = measured.controller()
    ctrl(start_with_velocity(vmin, 0.7), 0)
    (plan,) = ctrl.last_plans
    assert plan.status is ot.Status.SOFT_FALLBACK and plan.stats["hard_status"] == ot.Status.NUMERICAL_ERROR.value


def test_the_toy_runs_in_the_bench(toys, tmp_path) -> None:
    from ocp_toolbox.lab.bench import run_bench

    config = """
[run]
seeds = [0]
rollouts = 2
n_phases = 1
latency_phases = 1

[problems.lipm]
factory = "lipm"

[problems.vmin]
factory = "lipm"
options = { v_min = 1.0 }

[solvers]
names = ["toy-clipped-riccati", "lqr"]

[[scenarios]]
name = "noisy"
noise_scale = 0.1
"""
    rows = run_bench(config, out=tmp_path / "run", progress=False)
    assert len(rows) == 4 and all(r["error"] is None for r in rows)
    toy = {r["problem"]: r for r in rows if r["solver"] == "toy-clipped-riccati"}
    assert toy["lipm"]["statuses"] == {"solved": 2 * ocp_samples()}
    assert set(toy["vmin"]["statuses"]) - {"solved"}  # the row binds: soft fallbacks reported
    assert (tmp_path / "run" / "report.md").read_text().count("toy-clipped-riccati") >= 2


def ocp_samples() -> int:
    return lipm.walking_ocp().N


# ----------------------------------------------------------------------------- no backend state on the problem
def _backend_objects(root: Any) -> list[str]:
    """Paths to objects of a backend's module (``solvers.*``) reachable from ``root`` by attributes and containers."""
    found, seen, todo = [], set(), [(root, "ocp")]
    while todo:
        obj, path = todo.pop()
        if id(obj) in seen or isinstance(obj, (str, bytes, int, float, np.ndarray, np.generic)):
            continue
        seen.add(id(obj))
        if type(obj).__module__.startswith("solvers"):
            found.append(f"{path}: {type(obj).__module__}.{type(obj).__qualname__}")
            continue
        if isinstance(obj, dict):
            todo += [(v, f"{path}[{k!r}]") for k, v in obj.items()] + [(k, f"{path} key") for k in obj]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            todo += [(v, f"{path}[{i}]") for i, v in enumerate(obj)]
        elif type(obj).__module__.startswith(("ocp_toolbox", "problems")) and hasattr(obj, "__dict__"):
            todo += [(v, f"{path}.{k}") for k, v in vars(obj).items()]
    return found


@pytest.mark.parametrize("problem", ["lipm-vmin", "cartpole-stabilization"], ids=["linear-quadratic", "nonlinear"])
def test_every_backend_leaves_no_state_on_the_problem(problem: str) -> None:
    ocp = lipm.walking_ocp(v_min=1.0) if problem == "lipm-vmin" else ot.make_problem(problem)
    built = []
    for name in ot.available_solvers(ocp):
        options = {"iterations": 2, "batch_size": 8} if name == "fbsde" else {}
        solver = ot.make_solver(name, ocp, **options)
        if name == "fbsde":
            with warnings.catch_warnings():  # two iterations: its report warns that the policy is poor, rightly
                warnings.simplefilter("ignore", ot.TrainingWarning)
                solver.train(seed=0, progress=False)
        solver.prepare([0])
        sol = solver.solve(ocp.initial_state)
        assert sol.u.shape == (solver.horizon, ocp.nu) and np.isfinite(sol.u).all()
        ot.simulate(ocp, solver.controller(), ocp.initial_state, n_phases=1, noise_scale=0.0, seed=0)
        built.append(name)
    assert {"lqr", "ipopt-ms", "osqp-mpc"} <= set(built)
    assert _backend_objects(ocp) == []
    ocp.cached(("model", "probe"), lambda: solver)  # the walk does find a backend's object where one is kept
    assert _backend_objects(ocp)
    with pytest.raises(ValueError, match="backend keeps its compilations itself"):
        ocp.cached(("osqp-mpc", "horizon model"), object)
