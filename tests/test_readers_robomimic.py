"""The robomimic reader and tvirl's own robosuite recordings (robomimic layout)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.tasks import TASK_IDS
from tvirl.data.sources import read_source


def write_robomimic(path: Path, lengths=(5, 7, 4, 6), skill: bool = False) -> dict:
    """A robomimic file: obs/next_obs keys, actions, rewards, dones, env_args, mask filters."""
    rng = np.random.default_rng(0)
    truth = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {
            "env_name": "PickPlaceCan",
            "type": 1,
            "env_version": "1.4.1",
            "env_kwargs": {"control_freq": 20, "robots": ["Panda"]},
        }
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = sum(lengths)
        for k, n in enumerate(lengths):
            g = data.create_group(f"demo_{k}")
            g.attrs["num_samples"] = n
            joints = rng.normal(size=(n + 1, 7))
            grip = rng.normal(size=(n + 1, 2))
            eef = rng.normal(size=(n + 1, 3))
            for sub, rows in (("obs", slice(0, n)), ("next_obs", slice(1, n + 1))):
                g[f"{sub}/robot0_joint_pos"] = joints[rows]
                g[f"{sub}/robot0_gripper_qpos"] = grip[rows]
                g[f"{sub}/robot0_eef_pos"] = eef[rows]
                g[f"{sub}/joint_pos"] = joints[rows]
                g[f"{sub}/gripper"] = grip[rows, :1]
                if skill:
                    g[f"{sub}/robot_state"] = eef[rows]
            g["actions"] = rng.normal(size=(n, 7))
            g["rewards"] = np.arange(n, dtype=np.float64)
            g["dones"] = np.r_[np.zeros(n - 1), 1]
            if skill:
                g["skill_id"] = np.arange(n, dtype=np.int64) // 2
                g.attrs["task"] = 3
            truth[f"demo_{k}"] = (joints, grip, eef, g["actions"][()])
        if skill:
            data.attrs["skills"] = json.dumps(["reach", "grasp", "lift"])
        f["mask/train"] = np.array([b"demo_0", b"demo_2", b"demo_3"])
        f["mask/valid"] = np.array([b"demo_1"])
    return truth


def test_robomimic_values_and_filter_split(tmp_path):
    truth = write_robomimic(tmp_path / "low_dim.hdf5")
    out = read_source("robomimic", path=str(tmp_path / "low_dim.hdf5"))
    assert out.info["split"] == {"train": [0, 2, 3], "test": [1]}
    assert out.info["env"] == "PickPlaceCan" and out.info["env_version"] == "1.4.1"
    assert out.info["observation_names"][:2] == ["robot0_joint_pos[0]", "robot0_joint_pos[1]"]
    assert len(out.info["observation_names"]) == 9 and out.info["frame_rate_hz"] == 20
    joints, grip, eef, actions = truth["demo_1"]
    traj = out.trajectories[1]
    # 7 observations + the last next_obs: 8 states, 7 actions, 7 rewards.
    np.testing.assert_allclose(traj.observation, np.concatenate([joints, grip], 1), rtol=1e-6)
    np.testing.assert_allclose(traj.action, actions, rtol=1e-6)
    np.testing.assert_allclose(traj.reward, np.arange(7))
    np.testing.assert_allclose(traj.context, eef, rtol=1e-6)
    assert traj.task == TASK_IDS["PickPlaceCan"] and traj.skill_id is None
    only = read_source(
        "robomimic",
        path=str(tmp_path / "low_dim.hdf5"),
        filter_key="train",
        obs_keys=["robot0_eef_pos"],
        use_actions=False,
    )
    assert len(only.trajectories) == 3 and only.trajectories[0].action is None
    assert only.info["split"] == {"train": [0, 1, 2], "test": []}


def test_robosuite_recording_skill_ids(tmp_path):
    truth = write_robomimic(tmp_path / "rec.hdf5", skill=True)
    out = read_source("robosuite", path=str(tmp_path / "rec.hdf5"))
    traj = out.trajectories[0]
    joints, grip, eef, _ = truth["demo_0"]
    np.testing.assert_allclose(traj.observation, np.concatenate([joints, grip[:, :1]], 1), rtol=1e-6)
    assert traj.observation.shape == (6, 8) and traj.task == 3
    # per-step phases of the 5 observations, the appended final state keeps the last phase
    assert traj.skill_id.tolist() == [0, 0, 1, 1, 2, 2]
    assert out.info["has_skill_id"] and out.info["source"] == "robosuite"
    assert out.info["skills"] == ["reach", "grasp", "lift"]
    np.testing.assert_allclose(traj.context, eef, rtol=1e-6)  # obs/robot_state (+ last next_obs)


def test_robomimic_bad_inputs(tmp_path):
    file = tmp_path / "bad.hdf5"
    write_robomimic(file)
    with h5py.File(file, "a") as f:
        del f["data/demo_2/actions"]
        f["data/demo_2/actions"] = np.zeros((3, 7))
        del f["data/demo_3/obs/robot0_gripper_qpos"]
    with pytest.raises(DataValidationError, match=r"data/demo_2: dataset 'actions' has 3 rows; expected 4"):
        read_source("robomimic", path=str(file))
    with pytest.warns(UserWarning):
        out = read_source("robomimic", path=str(file), strict=False)
    assert len(out.trajectories) == 2 and len(out.skipped) == 2
    assert "demo_3/obs: missing dataset 'robot0_gripper_qpos'" in out.skipped[1]
    # the split refers to the trajectories actually read: demo_0 -> 0, demo_1 -> 1
    assert out.info["split"] == {"train": [0], "test": [1]}
    (tmp_path / "junk.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    with pytest.raises(DataValidationError, match="junk.hdf5: cannot open as hdf5"):
        read_source("robomimic", path=str(tmp_path / "junk.hdf5"))


def test_robomimic_unknown_environment_builds_a_dataset(tmp_path):
    """A robomimic-layout file of an env outside robosuite's table (MimicGen, RoboCasa, a user's
    own) builds a dataset; its task id is the first after the fixed ones, kept in the metadata,
    and the same on a rebuild."""
    from tvirl.data.storage import load_dataset

    file = tmp_path / "coffee.hdf5"
    write_robomimic(file)
    with h5py.File(file, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Coffee_D0", "type": 1, "env_kwargs": {}})
    config = {"source": "robomimic", "path": str(file), "root": str(tmp_path / "cache"),
              "params": {"context_keys": []}, "preprocessing": [{"name": "normalize"}]}
    dataset = load_dataset(config)
    assert dataset.metadata["source_info"]["task_ids"] == {"Coffee_D0": len(TASK_IDS)}
    assert dataset.metadata["num_tasks"] == len(TASK_IDS) + 1
    assert set(np.unique(np.asarray(dataset.data["task"]))) == {len(TASK_IDS)}
    rebuilt = load_dataset({**config, "rebuild": True, "split": {"test_fraction": 0.5}})
    assert set(np.unique(np.asarray(rebuilt.data["task"]))) == {len(TASK_IDS)}
    with h5py.File(file, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"type": 1})
    with pytest.raises(DataValidationError, match="coffee.hdf5: no environment name in the file"):
        read_source("robomimic", path=str(file))
