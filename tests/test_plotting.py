"""Figures of the harness: drawn from the data, labelled from the OCP."""

from __future__ import annotations

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox import plotting
from problems import lipm


@pytest.fixture(scope="module")
def setup():
    ocp = lipm.walking_ocp(v_min=1.0)
    ctrl = ot.make_solver("lqr", ocp).controller()
    traj = ot.simulate(ocp, ctrl, ocp.sample_initial_states(5, 0), n_phases=3, noise_scale=0.1, seed=0)
    return ocp, traj


def test_phase_map_draws_one_line_per_pair(setup):
    ocp, traj = setup
    fig = plotting.phase_map(ocp, {"a": traj, "b": traj}, max_pairs=64)
    ax = fig.axes[0]
    pairs = [line for line in ax.lines if list(line.get_xdata()) == [0, 1] and line.get_linestyle() == "-"]
    assert len(pairs) == 15  # 5 rollouts x 3 phases
    np.testing.assert_allclose(pairs[0].get_ydata(), [traj.phase_start[0, 0, 2], traj.phase_end[0, 0, 2]])
    assert ax.get_ylabel() == "CoM velocity x [m/s]" and len(fig.axes) == 2


def test_timeline_world_band_and_times(tmp_path, setup):
    ocp, traj = setup
    timeline = plotting.phase_timeline(ocp, traj, states=(0, 2), controls=(0,))
    assert [a.get_ylabel() for a in timeline.axes] == ["CoM x [m]", "CoM velocity x [m/s]", "CoP x [m]"]
    world = plotting.world_path(ocp, traj)
    ax = world.axes[0]
    assert len(ax.patches) == 3  # one footprint per phase
    np.testing.assert_allclose(ax.lines[0].get_xdata(), traj.world_states()[0, :, 0])
    band = plotting.constraint_band(ocp, {"lqr": traj})
    assert any(np.allclose(line.get_ydata(), 1.0) for line in band.axes[0].lines)  # the v_min line
    times = plotting.call_time_distribution({"lqr": traj.call_time}, budget=0.02)
    for i, fig in enumerate((timeline, world, band, times)):
        path = tmp_path / f"f{i}.png"
        fig.savefig(path)
        assert path.stat().st_size > 5000
