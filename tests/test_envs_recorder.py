"""Recorder layout and atomicity, parallel collection, and the recorder -> dataset round trip."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from tvirl.envs import (
    DemoRecorder,
    RobosuiteEnv,
    WaypointExpert,
    collect_demos,
    env_args,
    run_episode,
)
from tvirl.envs.rollout import to_trajectory


@pytest.fixture(scope="module")
def episodes():
    env = RobosuiteEnv("Lift", max_steps=200)
    expert = WaypointExpert(env)
    eps = [run_episode(env, expert, seed) for seed in (3, 4)]
    env.close()
    assert all(e.success for e in eps)
    return eps


def _write(path, episodes, **kwargs):
    with DemoRecorder(path, env_args("Lift"), **kwargs) as rec:
        for ep in episodes:
            rec.add(ep)


def test_robomimic_layout(tmp_path, episodes):
    path = tmp_path / "lift.hdf5"
    _write(path, episodes)
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1"]
        assert data.attrs["total"] == sum(e.num_steps for e in episodes)
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        assert data.attrs["task"] == 0
        for name, ep in zip(("demo_0", "demo_1"), episodes):
            g = data[name]
            t = ep.num_steps
            assert g.attrs["num_samples"] == t and g.attrs["task"] == 0 and g.attrs["seed"] == ep.seed
            assert g["obs/joint_pos"].shape == (t, 7) and g["obs/gripper"].shape == (t, 1)
            np.testing.assert_array_equal(g["next_obs/joint_pos"][:-1], g["obs/joint_pos"][1:])
            np.testing.assert_array_equal(g["obs/joint_pos"][:], ep.obs["joint_pos"][:-1])
            assert g["actions"].shape == (t, 8) and g["rewards"].shape == (t,)
            assert g["dones"][:].tolist() == [0] * (t - 1) + [1]
            assert g["skill_id"].dtype == np.int64 and g["skill_id"].shape == (t,)
            np.testing.assert_array_equal(g["skill_id"][:], ep.skill_id)
            assert g["states"].shape[0] == t


def test_refuses_existing_output_and_overwrites_on_request(tmp_path, episodes):
    path = tmp_path / "lift.hdf5"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="overwrite=true"):
        _write(path, episodes)
    assert path.read_bytes() == b"keep me"
    _write(path, episodes[:1], overwrite=True)
    with h5py.File(path, "r") as f:
        assert list(f["data"]) == ["demo_0"]


def test_interrupted_write_leaves_nothing(tmp_path, episodes):
    path = tmp_path / "lift.hdf5"
    with pytest.raises(KeyboardInterrupt), DemoRecorder(path, env_args("Lift")) as rec:
        rec.add(episodes[0])
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_collect_demos_keeps_successes_in_seed_order(tmp_path):
    out = tmp_path / "demos" / "lift.hdf5"
    summary = collect_demos("Lift", 2, str(out), seed=10, progress=False, env_kwargs={"max_steps": 200})
    assert summary.num_demos == 2 and summary.seeds == [10, 11] and summary.success_rate == 1.0
    with h5py.File(out, "r") as f:
        assert [f["data"][d].attrs["seed"] for d in ("demo_0", "demo_1")] == [10, 11]
    with pytest.raises(FileExistsError):
        collect_demos("Lift", 1, str(out), progress=False)
    with pytest.raises(ValueError, match="unknown task"):
        collect_demos("Lifts", 1, str(tmp_path / "x.hdf5"), progress=False)


def test_round_trip_to_dataset(tmp_path, episodes):
    pytest.importorskip("tvirl.data.readers.robomimic", reason="robosuite reader not merged yet")
    from tvirl.data.sources import read_source
    from tvirl.data.storage import DemonstrationDataset

    path = tmp_path / "lift.hdf5"
    _write(path, episodes)
    source = read_source("robosuite", path=str(path))
    assert len(source.trajectories) == 2
    for traj, ep in zip(source.trajectories, episodes):
        expected = to_trajectory(ep)
        np.testing.assert_allclose(traj.observation, expected.observation)
        np.testing.assert_allclose(traj.action, expected.action)
        np.testing.assert_array_equal(traj.skill_id, expected.skill_id)
        assert traj.task == 0
    request = {"source": "robosuite", "path": str(path), "params": {}, "preprocessing": [], "split": {}}
    ds = DemonstrationDataset.build("lift", request, root=tmp_path / "root")
    data = ds.data
    assert data.shape[0] == sum(e.num_steps for e in episodes)
    np.testing.assert_array_equal(
        data["skill", "id"].numpy(), np.concatenate([e.skill_id for e in episodes])
    )
    # boundaries exactly where the recorded phase changes (3 per Lift demo)
    assert int(data["skill", "boundary"].sum()) == sum(int((np.diff(e.skill_id) != 0).sum()) for e in episodes)


def test_collect_demos_recipe(tmp_path):
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "lift.hdf5"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(repo)}
    cmd = [sys.executable, str(repo / "recipes" / "collect_demos.py"), "task=Lift", "num_demos=1",
           f"out={out}", "progress=false", "seed=5"]
    done = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout[done.stdout.index("{"):])["num_demos"] == 1
    with h5py.File(out, "r") as f:
        assert f["data/demo_0"].attrs["seed"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5"]  # no temp or hydra files


def test_noise_injected_collection_keeps_the_experts_clean_commands(tmp_path, episodes):
    """DART-style collection: the executed arm commands are the expert's plus N(0, noise²), the
    gripper's untouched; the file and the stored dataset keep the clean commands as the label."""
    from tvirl.data.storage import DemonstrationDataset

    clean = episodes[0]
    np.testing.assert_array_equal(clean.expert_actions, clean.actions)  # no noise: label = executed
    env = RobosuiteEnv("Lift", max_steps=200)
    noisy = run_episode(env, WaypointExpert(env), 3, noise=0.2)
    again = run_episode(env, WaypointExpert(env), 3, noise=0.2)
    env.close()
    np.testing.assert_array_equal(noisy.actions, again.actions)  # the noise is seeded by the episode
    diff = noisy.actions - noisy.expert_actions
    inner = np.abs(noisy.expert_actions[:, :7]) < 0.5  # away from the clip at ±1
    assert 0.17 < diff[:, :7][inner].std() < 0.23
    np.testing.assert_array_equal(diff[:, 7], 0.0)
    assert not np.allclose(noisy.obs["joint_pos"][:20], clean.obs["joint_pos"][:20], atol=1e-3)
    path = tmp_path / "dart.hdf5"
    _write(path, [noisy], command_noise=0.2)
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["command_noise"] == 0.2
        np.testing.assert_array_equal(f["data/demo_0/expert_actions"][:], noisy.expert_actions)
    request = {"source": "robosuite", "path": str(path), "params": {},
               "preprocessing": [{"name": "normalize"}, {"name": "state_difference_actions"}], "split": {}}
    data = DemonstrationDataset.build("dart", request, root=tmp_path / "root").data
    np.testing.assert_allclose(data["expert", "action"].numpy(), noisy.expert_actions)
    assert not np.allclose(data["action"].numpy()[:, :7], noisy.expert_actions[:, :7])  # state differences
