"""``fatrop-ms``: the multiple-shooting NLP of ``ipopt-ms`` solved by fatrop, checked against IPOPT.

Two independent interior-point codes on one NLP: IPOPT (sparse LDL^T by MUMPS) and fatrop
(a Riccati recursion over the stages CasADi detects) must find the same optimum, so every
figure here is ``ipopt-ms``'s answer on the same problem, from the same default options and cold
start. The stage order handed to fatrop is checked on a hand-written NLP; the mixed, terminal
and soft rows against ``Opti`` references run in ``test_ipopt_ms_constraints.py`` for both
backends.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ocp_toolbox as ot
from problems import lipm
from solvers.fatrop_ms.stages import StageError, stage_order
from solvers.fatrop_ms.status import FATROP_STATUS, fatrop_status

COST = 1e-6  # relative: the two solvers' optima, each to its default tolerance (1e-8)
PLAN = 1e-4  # the first controls of the two optima (flat directions of a cost let them differ more than the cost)


@pytest.mark.parametrize("name", ["cartpole-stabilization", "pendulum", "planar-quadrotor", "point-mass-wall", "lipm"])
def test_the_optimum_is_ipopts(name: str) -> None:
    """Registered problems with nonlinear dynamics, a state row, phases and resets: the same plan as ipopt-ms."""
    ocp = ot.make_problem(name)
    sol = ot.make_solver("fatrop-ms", ocp).solve(ocp.initial_state)
    ref = ot.make_solver("ipopt-ms", ocp).solve(ocp.initial_state)
    assert sol.status is ot.Status.SOLVED and ref.status is ot.Status.SOLVED, (sol.stats, ref.stats)
    assert sol.cost == pytest.approx(ref.cost, rel=COST)
    np.testing.assert_allclose(sol.u[0], ref.u[0], rtol=0, atol=PLAN)
    assert sol.stats["violation"] <= 1e-6 and sol.stats["solver_status"] == "0"


def test_a_binding_non_convex_row_on_a_time_invariant_problem() -> None:
    """A unicycle past a disc (held out: not a problem fatrop-ms was tuned on): the obstacle row binds."""
    from test_sqp_curved_rows import unicycle_past_a_larger_disc

    ocp = unicycle_past_a_larger_disc()
    sol, ref = (ot.make_solver(name, ocp).solve(ocp.initial_state) for name in ("fatrop-ms", "ipopt-ms"))
    assert sol.status is ot.Status.SOLVED and ref.status is ot.Status.SOLVED
    assert sol.cost == pytest.approx(ref.cost, rel=COST)
    h = np.array(
        [np.array(ocp.path_constraints(x, u, ocp.parameter_values[0])).ravel() for x, u in zip(sol.x[1:], sol.u)]
    )
    assert np.abs(h - ocp.h_lb).min() < 1e-6  # on the disc's edge somewhere: the row shapes the plan
    assert sol.stats["violation"] <= 1e-6


def test_a_closed_loop_across_resets_and_an_infeasible_start_fall_back_as_ipopts() -> None:
    """The constrained LIPM (vx, vy >= 1): warm-started loops over two phases, and the soft fallback."""
    ocp = lipm.walking_ocp(v_min=1.0)
    starts = ocp.sample_initial_states(2, 0)
    runs = {
        name: ot.simulate(ocp, ot.make_solver(name, ocp).controller(), starts, n_phases=2, noise_scale=0.1, seed=1)
        for name in ("fatrop-ms", "ipopt-ms")
    }
    for traj in runs.values():
        assert np.isfinite(traj.x).all() and set(traj.statuses()) <= {"solved", "soft-constraint fallback"}
    np.testing.assert_allclose(runs["fatrop-ms"].u, runs["ipopt-ms"].u, rtol=0, atol=1e-5)
    # From 1.368 m/s the one-step problem is infeasible (DESIGN.md): the softened NLP answers, in fatrop's stages.
    x0 = ocp.initial_state.copy()
    x0[2:] = 1.368
    soft, ref = (ot.make_solver(name, ocp).solve(x0) for name in ("fatrop-ms", "ipopt-ms"))
    assert soft.status is ot.Status.SOFT_FALLBACK and ref.status is ot.Status.SOFT_FALLBACK
    assert soft.stats["violation"] == pytest.approx(ref.stats["violation"], rel=1e-4)
    assert soft.cost == pytest.approx(ref.cost, rel=1e-5)


def test_the_iteration_limit_is_told_from_other_failures() -> None:
    ocp = ot.make_problem("cartpole-swing-up")
    sol = ot.make_solver("fatrop-ms", ocp, solver_options={"max_iter": 3}, soft_fallback=False).solve(ocp.initial_state)
    assert sol.status is ot.Status.ITERATION_LIMIT and not sol.success
    np.testing.assert_array_equal(sol.u, np.tile(ot.safe_control(ocp), (sol.u.shape[0], 1)))  # the safe plan
    # Each solve against its own limit: the soft solve has soft_max_iter (500 here), not the hard solve's 3.
    starved = ot.make_solver("fatrop-ms", ocp, solver_options={"max_iter": 3})
    assert starved.status_of("1", 10, soft=False) is ot.Status.ITERATION_LIMIT
    assert starved.status_of("1", 10, soft=True) is ot.Status.NUMERICAL_ERROR
    assert starved.status_of("1", 500, soft=True) is ot.Status.ITERATION_LIMIT
    assert fatrop_status("1", 3, 500) is ot.Status.NUMERICAL_ERROR  # stopped early: not the limit
    assert fatrop_status("0", 9, 500) is ot.Status.SOLVED and fatrop_status("?", 0, 500) is ot.Status.NOT_SOLVED
    assert set(FATROP_STATUS) == {"0", "1", "exception"}


def test_options_are_checked_when_built_and_say_where_fatrops_go() -> None:
    ocp = ot.make_problem("cartpole-stabilization")
    with pytest.raises(ot.SolverOptionError, match=r"solver_options=\{'tol': 1e-09\}"):
        ot.make_solver("fatrop-ms", ocp, tol=1e-9)
    with pytest.raises(ot.SolverOptionError, match="fatrop has no option 'warm_start_init_point'"):
        ot.make_solver("fatrop-ms", ocp, solver_options={"warm_start_init_point": True})
    with pytest.raises(ot.SolverOptionError, match="Did you mean 'max_iter'"):
        ot.make_solver("fatrop-ms", ocp, solver_options={"max_iters": 10})
    tight = ot.make_solver("fatrop-ms", ocp, solver_options={"fatrop.tol": 1e-10})
    assert tight.fatrop_options_cold["tol"] == 1e-10 and tight.solve(ocp.initial_state).success


# ---------------------------------------------------------------------- the stage order
def _two_step_nlp(coupling: bool) -> dict:
    """Blocks [u_j, x_{j+1}, s_j] (nx = 1, nu = 1, one slack) and rows [gap_j; x_{j+1} <= 1; u_j + s_j >= 0]."""
    u, x, s = (ca.SX.sym(n, 2) for n in ("u", "x", "s"))
    p = ca.SX.sym("p")
    xs = [p, x[0], x[1]]
    g = []
    for j in range(2):
        g += [xs[j + 1] - (xs[j] + u[j]), xs[j + 1], u[j] + s[j] + (x[1] if coupling and j == 0 else 0)]
    w = ca.vertcat(*[ca.vertcat(u[j], x[j], s[j]) for j in range(2)])
    return {"x": w, "p": p, "f": ca.sumsqr(w), "g": ca.vertcat(*g)}


def test_stage_order_puts_each_stage_after_its_gap() -> None:
    cols, rows = stage_order(_two_step_nlp(False), horizon=2, nu=1, nx=1)
    # Decisions u0 x1 s0 | u1 x2 s1 -> stage 0: u0 s0; stage 1: x1 u1 s1; stage 2: x2.
    assert cols.tolist() == [0, 2, 1, 3, 5, 4]
    # Rows gap0 h(x1) m0 | gap1 h(x2) m1 -> gap0, m0 (stage 0); gap1, h(x1), m1 (stage 1); h(x2) (stage 2).
    assert rows.tolist() == [0, 2, 3, 1, 5, 4]
    with pytest.raises(StageError, match="row 2 of step 0 reads the variables of stages"):
        stage_order(_two_step_nlp(True), horizon=2, nu=1, nx=1)


def test_fatrop_solves_the_permuted_nlp_to_ipopts_answer() -> None:
    """The hand-written NLP in fatrop's order (structure detected) and as written (IPOPT): one optimum."""
    nlp = _two_step_nlp(False)
    cols, rows = stage_order(nlp, horizon=2, nu=1, nx=1)
    lbg, ubg = np.array([0, -np.inf, 0, 0, -np.inf, 0.0]), np.array([0, 1, np.inf, 0, 1, np.inf])
    ref = ca.nlpsol("r", "ipopt", nlp, {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}})(
        x0=0, p=2.0, lbg=lbg, ubg=ubg
    )
    permuted = {**nlp, "x": nlp["x"][cols.tolist()], "g": nlp["g"][rows.tolist()]}
    eq = (lbg == ubg)[rows].tolist()
    opts = {"print_time": False, "structure_detection": "auto", "equality": eq, "fatrop": {"print_level": 0}}
    out = ca.nlpsol("f", "fatrop", permuted, opts)(x0=0, p=2.0, lbg=lbg[rows], ubg=ubg[rows])
    back = np.empty(6)
    back[cols] = np.array(out["x"]).ravel()
    np.testing.assert_allclose(back, np.array(ref["x"]).ravel(), rtol=0, atol=1e-7)
