"""The one receding-horizon controller: every re-solving backend uses it, with one fallback rule and one plan length."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest
from conftest import double_integrator

import ocp_toolbox as ot
from problems import lipm, point_mass

BOX = (-1.0, 2.0)


class Scripted(ot.Solver):
    """A backend whose control plans follow a script: ``plans[k]`` is the plan at sample ``k`` (``None``: a failure)."""

    name = "scripted"

    def __init__(self, ocp: ot.OCP, plans: dict[int, np.ndarray | None], **options: Any) -> None:
        super().__init__(ocp, **options)
        self.plans = plans
        self.seen: list[Any] = []  # the warm start each call was handed

    def _solve_one(self, x0, start_sample, warm_start=None):  # pragma: no cover - only control_plan is used
        raise NotImplementedError

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ot.ControlPlan:
        self.seen.append(warm_start)
        u = self.plans.get(k)
        if u is None:
            return ot.ControlPlan(None, ot.Status.INFEASIBLE, {"violation": 0.0})
        return ot.ControlPlan(np.asarray(u, dtype=float), ot.Status.SOLVED, {"violation": 0.0}, f"warm {k}")


def tiny() -> ot.OCP:
    return double_integrator(dt=0.1, T=0.5, box=BOX)


@pytest.mark.parametrize("name", ["ipopt-ms", "osqp-mpc", "cvxpy-mpc"])
def test_every_re_solving_backend_uses_the_one_controller(name):
    if name not in ot.available_solvers():
        pytest.skip(f"{name} is not installed here")
    ctrl = ot.make_solver(name, lipm.walking_ocp()).controller()
    assert type(ctrl) is ot.RecedingHorizonController


def test_the_fallback_is_the_kept_plan_clipped_while_it_lasts_then_the_safe_control():
    ocp = tiny()
    plan = np.array([[0.5], [3.0], [-4.0]])  # the kept plan leaves the box at its second and third step
    ctrl = Scripted(ocp, {0: plan}).controller()
    x = np.array([1.0, 0.0])
    assert ctrl(x, 0)[0] == 0.5 and ctrl.last_status == (ot.Status.SOLVED,)
    assert ctrl(x, 1)[0] == 2.0 and ctrl.last_status == (ot.Status.SAFE_FALLBACK,)  # 3.0 clipped to the box
    assert ctrl(x, 2)[0] == -1.0  # -4.0 clipped
    np.testing.assert_array_equal(ctrl(x, 3), ot.safe_control(ocp))  # the plan has three steps: it is spent
    assert ctrl.last_status == (ot.Status.SAFE_FALLBACK,)
    assert [p.status for p in ctrl.last_plans] == [ot.Status.INFEASIBLE]


def test_each_row_gets_its_previous_warm_start_none_after_a_failure_or_when_off():
    ocp = tiny()
    plans = {0: np.zeros((5, 1)), 1: None, 2: np.zeros((5, 1)), 3: np.zeros((5, 1))}
    solver = Scripted(ocp, plans)
    ctrl = solver.controller()
    for k in range(4):
        ctrl(np.array([[1.0, 0.0], [0.0, 1.0]]), k)
    # Two rows per call: each row is handed its own previous plan's warm start, none after a failed call.
    assert solver.seen == [None, None, "warm 0", "warm 0", None, None, "warm 2", "warm 2"]
    cold = Scripted(ocp, plans, warm_start=False)
    ctrl = cold.controller()
    for k in range(4):
        ctrl(np.array([1.0, 0.0]), k)
    assert cold.seen == [None] * 4


def test_a_non_finite_state_gets_the_fallback_and_says_so():
    ocp = tiny()
    ctrl = Scripted(ocp, {0: np.full((5, 1), 0.5), 1: np.full((5, 1), 0.5)}).controller()
    ctrl(np.array([[1.0, 0.0], [1.0, 0.0]]), 0)
    u = ctrl(np.array([[np.nan, 0.0], [1.0, 0.0]]), 1)
    assert ctrl.last_status == (ot.Status.INVALID_INPUT, ot.Status.SOLVED)
    np.testing.assert_array_equal(u, [[0.5], [0.5]])  # row 0: the kept plan's next control


def test_prepare_is_timed_and_logged_once_on_the_backends_logger(caplog):
    solver = ot.make_solver("osqp-mpc", point_mass.wall_ocp())
    with caplog.at_level(logging.INFO, logger="ocp_toolbox"):
        spent = solver.prepare()
    prepared = [r for r in caplog.records if "prepared" in r.getMessage()]
    assert len(prepared) == 1 and prepared[0].name == "ocp_toolbox.solvers.osqp_mpc" and spent > 0
    assert f"{solver.ocp.n_offsets} phase offsets" in prepared[0].getMessage()


def test_fallbacks_are_logged_on_the_solvers_logger_with_the_violation(caplog):
    class Soft(Scripted):
        logger = logging.getLogger("ocp_toolbox.solvers.soft_probe")

        def control_plan(self, x, k, warm_start=None):
            return ot.ControlPlan(np.zeros((5, 1)), ot.Status.SOFT_FALLBACK, {"violation": 0.25})

    ctrl = Soft(tiny(), {}).controller()
    with caplog.at_level(logging.INFO, logger="ocp_toolbox"):
        ctrl(np.array([1.0, 0.0]), 0)
    assert ctrl.last_status == (ot.Status.SOFT_FALLBACK,)
    (record,) = [r for r in caplog.records if r.name == "ocp_toolbox.solvers.soft_probe"]
    assert record.levelno == logging.INFO and "violation 0.25" in record.getMessage()
