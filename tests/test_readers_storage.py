"""Every reader's source builds a stored DemonstrationDataset with its recipes/conf/data config."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA
from omegaconf import OmegaConf
from test_readers_mime import write_demo
from test_readers_mocap import BVH, _write
from test_readers_robomimic import write_robomimic
from test_readers_roboturk import write_v14

from tvirl.data import contract as C
from tvirl.data.storage import load_dataset

CONF = Path(__file__).resolve().parents[1] / "recipes" / "conf" / "data"


def config(name: str, path: Path, factor: int | None = None) -> dict:
    """The recipe's data config for ``name`` with ``path`` set (downsampling eased for tiny fixtures)."""
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / f"{name}.yaml"))
    assert cfg["source"] == name and cfg["path"] == "???"
    cfg["path"] = str(path)
    for step in cfg["preprocessing"]:
        if step["name"] == "downsample" and factor is not None:
            step["factor"] = factor
    return cfg


def test_roboturk_dataset(tmp_path, data_root):
    write_v14(tmp_path / "a" / "demo.hdf5", demos=(1, 2, 3, 4), n=8)
    ds = load_dataset(config("roboturk", tmp_path / "a", factor=2))
    assert (
        ds.metadata["observation_dim"] == 8 and ds.metadata["context_dim"] == 14
    )  # gripper pose + cube pose
    assert ds.metadata["source_info"]["observation_names"][0] == "robot0_right_j0"
    assert (ds.data[C.TASK] == 8).all()


@pytest.mark.skipif(not (SHARED_DATA / "robosuite_v0.1_SawyerLift").is_dir(), reason="shared data absent")
def test_roboturk_real_file_dataset(data_root):
    ds = load_dataset(config("roboturk", SHARED_DATA / "robosuite_v0.1_SawyerLift"))
    # 1058 and 837 states, every 20th kept: 53 + 42 states, 52 + 41 transitions
    assert ds.metadata["num_transitions"] == 93 and ds.metadata["context_dim"] == 14


def test_robomimic_dataset_uses_file_split(tmp_path, data_root):
    write_robomimic(tmp_path / "low_dim.hdf5")
    ds = load_dataset(config("robomimic", tmp_path / "low_dim.hdf5"))
    assert ds.metadata["split"] == {"train": [0, 2, 3], "test": [1]}
    assert ds.metadata["observation_dim"] == 9
    obs = ds.data[C.OBSERVATION]
    assert torch.isfinite(obs).all()


def test_robosuite_recording_dataset(tmp_path, data_root):
    write_robomimic(tmp_path / "rec.hdf5", skill=True)
    ds = load_dataset(config("robosuite", tmp_path / "rec.hdf5"))
    assert ds.metadata["has_skills"] and ds.metadata["observation_dim"] == 8
    first = ds.data[ds.data[C.EPISODE] == 0]
    assert first["skill", "id"].tolist() == [0, 0, 1, 1, 2]
    assert first["skill", "boundary"].tolist() == [False, False, True, False, True]


def test_mime_dataset(tmp_path, data_root):
    rng = np.random.default_rng(0)
    for k in range(4):
        write_demo(
            tmp_path / "3_Lifting" / f"demo{k}",
            rng.normal(size=(41, 14)),
            rng.uniform(0, 100, 41),
            rng.uniform(0, 100, 41),
        )
    ds = load_dataset(config("mime", tmp_path))
    assert ds.metadata["observation_dim"] == 16 and ds.metadata["num_transitions"] == 4 * 2
    assert (ds.data[C.TASK] == 3).all()


def test_mocap_dataset(tmp_path, data_root):
    _write(tmp_path)
    (tmp_path / "walk.bvh").write_text(BVH)
    cfg = config("mocap", tmp_path / "07.asf", factor=1)
    cfg["params"]["all_joints"] = True
    ds = load_dataset(cfg)
    assert ds.metadata["observation_dim"] == 6 and ds.metadata["num_transitions"] == 3
    bvh = config("mocap", tmp_path / "walk.bvh", factor=1)
    bvh["name"] = "walk"
    assert load_dataset(bvh).metadata["observation_dim"] == 6  # Chest and Leg


@pytest.mark.skipif(not (SHARED_DATA / "cmu_subject01").is_dir(), reason="shared data absent")
def test_mocap_real_file_dataset(data_root):
    ds = load_dataset(config("mocap", SHARED_DATA / "cmu_subject01"))
    assert ds.metadata["observation_dim"] == 66 and ds.metadata["num_transitions"] == 9
    assert ds.metadata["source_info"]["frame_rate_hz"] == 120.0


def test_one_long_mocap_take_is_clipped(tmp_path, data_root):
    """One 2,751-frame take (a CMU trial's length) with the recipe's mocap config: the reader
    cuts it into 10 clips, warns naming clip_frames and records it, so a held-out split exists."""
    from test_readers_mocap import FRAMES, _amc

    _write(tmp_path, amc=_amc([FRAMES[i % len(FRAMES)] for i in range(2751)]))
    cfg = config("mocap", tmp_path / "07_01.amc")
    cfg["params"]["all_joints"] = True
    with pytest.warns(UserWarning, match=r"1 trial\(s\), fewer than min_trajectories=10; cut into clips of 275 frames"):
        ds = load_dataset(cfg)
    info = ds.metadata["source_info"]
    assert info["clip_frames"] == 275 and info["clip_frames_auto"] is True
    assert ds.metadata["num_trajectories"] == 10
    assert len(ds.metadata["split"]["train"]) == 9 and len(ds.metadata["split"]["test"]) == 1
    # an explicit clip length wins; min_trajectories=0 keeps the whole take
    cfg["params"].update(clip_frames=1000, min_trajectories=10)
    assert load_dataset({**cfg, "name": "fixed"}).metadata["num_trajectories"] == 2
    cfg["params"].update(clip_frames=None, min_trajectories=0)
    whole = load_dataset({**cfg, "name": "whole"})
    assert whole.metadata["num_trajectories"] == 1 and whole.metadata["source_info"]["clip_frames_auto"] is False


@pytest.mark.skipif(not (SHARED_DATA / "cmu_subject01").is_dir(), reason="shared data absent")
def test_real_mocap_take_auto_clip(data_root):
    cfg = config("mocap", SHARED_DATA / "cmu_subject01" / "01_09_trimmed.amc", factor=2)
    cfg["params"]["min_clip_frames"] = 20  # the shared trial is trimmed to 200 frames
    with pytest.warns(UserWarning, match="clip_frames"):
        ds = load_dataset(cfg)
    assert ds.metadata["num_trajectories"] == 10 and ds.metadata["num_transitions"] == 10 * 9
    assert ds.metadata["split"]["test"] and ds.metadata["source_info"]["clip_frames"] == 20


def test_default_names_of_two_files_of_one_source(tmp_path, data_root):
    """Two files of one format get two stored datasets (named from source, stem and path hash);
    an explicit data.name still wins."""
    a, b = tmp_path / "a" / "low_dim.hdf5", tmp_path / "b" / "low_dim.hdf5"
    a.parent.mkdir(), b.parent.mkdir()
    write_robomimic(a)
    write_robomimic(b, lengths=(6, 6, 6, 6))
    first = load_dataset(config("robomimic", a))
    second = load_dataset(config("robomimic", b))
    assert first.dataset_id != second.dataset_id
    assert first.dataset_id.startswith("robomimic-low_dim-") and len(first.dataset_id.split("-")[-1]) == 8
    assert first.metadata["num_transitions"] == 22 and second.metadata["num_transitions"] == 24
    assert load_dataset(config("robomimic", a)).dataset_id == first.dataset_id  # reopened, same name
    named = load_dataset({**config("robomimic", a), "name": "mine"})
    assert named.dataset_id == "mine" and (data_root / "mine" / "metadata.json").is_file()
    stored = sorted(p.name for p in data_root.iterdir() if not p.name.startswith(".lock-"))  # not the build locks
    assert stored == sorted([first.dataset_id, second.dataset_id, "mine"])
