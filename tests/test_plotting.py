"""Figures of the harness: drawn from the data, labelled from the OCP, titled; for any problem, open or closed loop."""

from __future__ import annotations

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems import lipm, point_mass


def title_of(fig) -> str:
    """The figure's title: its suptitle, else the first axes' title."""
    return fig.get_suptitle() or fig.axes[0].get_title()


def label(ocp: ot.OCP, i: int, control: bool = False) -> str:
    names, units = (ocp.control_names, ocp.control_units) if control else (ocp.state_names, ocp.state_units)
    return f"{names[i]} [{units[i]}]"


@pytest.fixture(scope="module")
def setup():
    ocp = lipm.walking_ocp(v_min=1.0)
    ctrl = ot.make_solver("lqr", ocp).controller()
    traj = ot.simulate(ocp, ctrl, ocp.sample_initial_states(5, 0), n_phases=3, noise_scale=0.1, seed=0)
    return ocp, traj


@pytest.fixture(scope="module")
def wall():
    """A non-LIPM problem: the point mass against a wall, as a plan and as rollouts."""
    ocp = point_mass.wall_ocp()
    solver = ot.make_solver("lqr", ocp)
    sol = solver.solve(ocp.initial_state)
    traj = ot.simulate(ocp, solver.controller(), ocp.sample_initial_states(3, 0), n_phases=1, noise_scale=0.1, seed=0)
    return ocp, sol, traj


def test_phase_map_draws_one_line_per_pair(setup):
    ocp, traj = setup
    fig = plotting.phase_map(ocp, {"a": traj, "b": traj}, states=2, max_pairs=64)
    ax = fig.axes[0]
    pairs = [line for line in ax.lines if list(line.get_xdata()) == [0, 1] and line.get_linestyle() == "-"]
    assert len(pairs) == traj.batch_size * traj.n_phases
    np.testing.assert_allclose(pairs[0].get_ydata(), [traj.phase_start[0, 0, 2], traj.phase_end[0, 0, 2]])
    assert ax.get_ylabel() == label(ocp, 2) and len(fig.axes) == 2
    assert ocp.state_names[2] in title_of(fig)


def test_timeline_world_band_and_times(tmp_path, setup):
    ocp, traj = setup
    timeline = plotting.phase_timeline(ocp, traj, states=(0, 2), controls=(0,))
    assert [a.get_ylabel() for a in timeline.axes] == [label(ocp, 0), label(ocp, 2), label(ocp, 0, control=True)]
    world = plotting.world_path(ocp, traj, controls=(0, 1))
    ax = world.axes[0]
    assert len(ax.patches) == traj.n_phases  # one footprint (the control box) per phase
    box = ax.patches[0]
    assert box.get_width() == pytest.approx(ocp.u_ub[0] - ocp.u_lb[0])
    assert box.get_height() == pytest.approx(ocp.u_ub[1] - ocp.u_lb[1])
    np.testing.assert_allclose(ax.lines[0].get_xdata(), traj.world_states()[0, :, 0])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["CoM", "CoP"]  # the words the names share
    band = plotting.constraint_band(ocp, {"lqr": traj})
    # By default one panel per state a path constraint bounds: both velocities, each with its v_min line.
    assert [a.get_ylabel() for a in band.axes] == [label(ocp, 2), label(ocp, 3)]
    assert all(any(np.allclose(line.get_ydata(), ocp.h_lb[0]) for line in a.lines) for a in band.axes)
    times = plotting.call_time_distribution({"lqr": traj.call_time}, budget=ocp.dt)
    for i, fig in enumerate((timeline, world, band, times)):
        assert title_of(fig)
        path = tmp_path / f"f{i}.png"
        fig.savefig(path)
        assert path.stat().st_size > 5000


def test_a_solution_of_another_problem_is_plotted_with_its_names(wall):
    ocp, sol, _ = wall
    fig = plotting.phase_timeline(ocp, sol)
    expected = [label(ocp, i) for i in range(ocp.nx)] + [label(ocp, i, control=True) for i in range(ocp.nu)]
    assert [a.get_ylabel() for a in fig.axes] == expected
    assert ocp.name in title_of(fig) and str(sol.status) in title_of(fig)
    # The drawn plan is the Solution's, over the OCP's sample times.
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), sol.x[:, 0])
    np.testing.assert_allclose(fig.axes[0].lines[0].get_xdata(), np.arange(sol.x.shape[0]) * ocp.dt)
    # Bounds come from the OCP: the wall (a path constraint on x) and the control box, dashed.
    assert [line.get_ydata()[0] for line in fig.axes[0].lines if line.get_linestyle() == "--"] == [ocp.h_ub[0]]
    dashed = sorted(line.get_ydata()[0] for line in fig.axes[ocp.nx].lines if line.get_linestyle() == "--")
    assert dashed == pytest.approx([ocp.u_lb[0], ocp.u_ub[0]])
    world = plotting.world_path(ocp, sol)
    assert world.axes[0].get_xlabel() == f"world {label(ocp, 0)}" and title_of(world)
    np.testing.assert_allclose(world.axes[0].lines[0].get_ydata(), sol.x[:, 1])  # one phase: the frame is the world
    band = plotting.constraint_band(ocp, {"plan": sol})
    assert band.axes[0].get_ylabel() == label(ocp, 0)  # the wall bounds the x position
    assert any(np.allclose(line.get_ydata(), ocp.h_ub[0]) for line in band.axes[0].lines)
    pmap = plotting.phase_map(ocp, sol, states=(0, 1))
    assert [a.get_ylabel() for a in pmap.axes] == [label(ocp, 0), label(ocp, 1)] and title_of(pmap)


def test_a_trajectory_of_another_problem_is_plotted_with_its_names(wall):
    ocp, _, traj = wall
    figures = {
        "timeline": plotting.phase_timeline(ocp, traj, states=(0, 2), controls=1, rollouts=(0, 1)),
        "world": plotting.world_path(ocp, traj, position=(0, 1)),
        "band": plotting.constraint_band(ocp, traj),
        "map": plotting.phase_map(ocp, traj, states=3),
        "times": plotting.call_time_distribution({"lqr": traj.call_time}),
    }
    assert [a.get_ylabel() for a in figures["timeline"].axes] == [label(ocp, 0), label(ocp, 2), label(ocp, 1, True)]
    solid = [line for line in figures["timeline"].axes[0].lines if line.get_linestyle() == "-"]
    assert len(solid) == 2  # one line per rollout asked for (beside the dashed wall)
    np.testing.assert_allclose(solid[1].get_ydata(), traj.x[1, :, 0])
    assert figures["world"].axes[0].get_ylabel() == f"world {label(ocp, 1)}"
    assert not figures["world"].axes[0].patches  # no control box is a footprint unless the caller says so
    assert figures["band"].axes[0].get_ylabel() == label(ocp, 0)
    assert figures["map"].axes[0].get_ylabel() == label(ocp, 3)
    for name, fig in figures.items():
        assert title_of(fig), name
    assert ocp.name in title_of(figures["timeline"]) and ocp.name in title_of(figures["band"])


def test_a_plan_over_several_phases_is_drawn_in_the_world_frame():
    ocp = lipm.walking_ocp(cop_limit=0.15)
    sol = ot.make_solver("lqr", ocp, horizon=2 * ocp.N).solve(ocp.initial_state)
    fig = plotting.world_path(ocp, sol, controls=(0, 1))
    ax = fig.axes[0]
    assert len(ax.patches) == 2  # a footprint per phase of the plan
    # The second foot is where the reset moved the frame: the state before it, stepped by the model, minus after it.
    before = np.asarray(ocp.step(sol.x[ocp.N - 1], sol.u[ocp.N - 1], ocp.parameter(ocp.N - 1))).reshape(-1)
    origin = before[0] - sol.x[ocp.N, 0]
    assert ax.patches[1].get_x() == pytest.approx(origin + ocp.u_lb[0])
    np.testing.assert_allclose(ax.lines[0].get_xdata()[ocp.N :], sol.x[ocp.N :, 0] + origin)
    pmap = plotting.phase_map(ocp, sol, states=2)
    pairs = [line for line in pmap.axes[0].lines if list(line.get_xdata()) == [0, 1] and line.get_linestyle() == "-"]
    assert len(pairs) == 2
    np.testing.assert_allclose(pairs[0].get_ydata(), [sol.x[0, 2], before[2]])


def test_bad_indices_and_inputs_are_typed_errors(wall):
    ocp, sol, _ = wall
    with pytest.raises(ot.InvalidInputError, match="velocity x"):
        plotting.phase_timeline(ocp, sol, states=(7,))
    with pytest.raises(ot.InvalidInputError, match="Trajectory"):
        plotting.phase_map(ocp, np.zeros((3, 4)))
