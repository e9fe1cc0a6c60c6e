"""The synthetic ground-truth skills benchmark and the data CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import SYNTHETIC_SMALL
from tvirl.data import contract as C
from tvirl.data.cli import main as cli
from tvirl.data.sources import read_source
from tvirl.data.storage import load_dataset
from tvirl.data.synthetic import SKILLS, min_jerk


def test_skills_and_labels() -> None:
    source = read_source("synthetic", num_trajectories=200, seed=0)
    assert len(SKILLS) >= 6
    used = np.concatenate([t.skill_id for t in source.trajectories])
    assert set(used.tolist()) == set(range(len(SKILLS)))  # every skill type occurs
    for traj in source.trajectories:
        ids = traj.skill_id
        assert traj.observation.shape[1] == 8 and len(ids) == traj.num_states
        changes = np.flatnonzero(ids[1:] != ids[:-1]) + 1
        segments = np.split(ids, changes)
        assert 3 <= len(segments) <= 5
        # each segment but the last spans 12..24 transitions (its states), the last one extra state
        assert all(12 <= len(s) <= 24 for s in segments[:-1]) and 13 <= len(segments[-1]) <= 25
        assert np.all(np.abs(traj.observation[:, -1]) <= 1.0 + 1e-6)


def test_boundaries_where_the_skill_changes(data_root: Path) -> None:
    ds = load_dataset(SYNTHETIC_SMALL)
    ids, boundary, episode = (ds.data[k].numpy() for k in (C.SKILL_ID, C.SKILL_BOUNDARY, C.EPISODE))
    same_episode = episode[1:] == episode[:-1]
    np.testing.assert_array_equal(boundary[1:][same_episode], (ids[1:] != ids[:-1])[same_episode])
    assert not boundary[ds.data[C.IS_INIT].numpy()].any()


def test_skills_have_their_shapes() -> None:
    start, goal = np.zeros(2), np.array([1.0, -2.0])
    path = min_jerk(start, goal, 10)
    np.testing.assert_allclose(path[-1], goal)
    np.testing.assert_allclose(path[4], 0.5 * goal, atol=1e-12)  # symmetric profile: halfway at mid-time
    source = read_source("synthetic", num_trajectories=50, seed=1)
    checked = 0
    for traj in source.trajectories:
        rows = np.flatnonzero(traj.skill_id[:-1] == SKILLS.index("hold"))
        np.testing.assert_allclose(np.diff(traj.observation, axis=0)[rows], 0.0, atol=1e-6)
        checked += rows.size
    assert checked > 100  # the hold skill occurs, so the check above is not vacuous


def test_configurable_and_deterministic() -> None:
    a = read_source("synthetic", num_trajectories=5, state_dim=4, seed=3, observation_noise=0.01)
    b = read_source("synthetic", num_trajectories=8, state_dim=4, seed=3, observation_noise=0.01)
    assert a.trajectories[0].observation.shape[1] == 4
    for x, y in zip(a.trajectories, b.trajectories):  # trajectory i depends on (seed, i) only
        np.testing.assert_array_equal(x.observation, y.observation)
    with pytest.raises(ValueError, match="state_dim"):
        read_source("synthetic", state_dim=1)


def test_cli_summary_plot_and_errors(data_root: Path, tmp_path: Path, capsys) -> None:
    assert cli(["build", "synthetic", "params.num_trajectories=12"]) == 0
    out = capsys.readouterr().out
    assert "trajectories 12" in out and "reach=" in out and "joint_0" in out
    png = tmp_path / "t.png"
    assert cli(["plot", "synthetic", "--episode", "3", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli(["summary", "synthetic"]) == 0
    assert cli(["build", "synthetic", "params.num_trajectories=13"]) == 1
    assert "params.num_trajectories: stored 12, requested 13" in capsys.readouterr().err
    assert cli(["plot", "synthetic", "--episode", "99"]) == 1
    assert cli(["summary", "missing"]) == 1
    assert "no stored dataset 'missing'" in capsys.readouterr().err
