"""Build/reopen round trip, byte-identical rebuilds, atomicity and bad input of the storage layer."""

from __future__ import annotations

import copy
import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import SYNTHETIC_SMALL
from tvirl.data import contract as C
from tvirl.data.contract import DataValidationError, SourceData, Trajectory
from tvirl.data.sources import UnknownDatasetError, read_source
from tvirl.data.storage import (
    DatasetMismatchError,
    DatasetNotFoundError,
    DemonstrationDataset,
    load_dataset,
)

REQUEST = {k: SYNTHETIC_SMALL[k] for k in ("source", "params", "preprocessing", "split")}


def tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_round_trip_matches_source(data_root: Path) -> None:
    ds = DemonstrationDataset.build("syn", REQUEST)
    again = DemonstrationDataset("syn")
    source = read_source("synthetic", **REQUEST["params"])
    assert again.metadata == ds.metadata
    assert again.metadata["num_trajectories"] == 40
    starts, lengths = again.episode_bounds
    assert lengths.tolist() == [t.num_states - 1 for t in source.trajectories]
    stats = again.metadata["preprocessing"][0]["stats"]["observation"]
    train = np.concatenate([source.trajectories[i].observation for i in again.metadata["split"]["train"]])
    np.testing.assert_allclose(stats["mean"], train.mean(0), atol=1e-5)
    # stored rows are the normalised states and their differences
    k = 7
    rows = again.data[int(starts[k]) : int(starts[k] + lengths[k])]
    expected = (source.trajectories[k].observation - np.array(stats["mean"])) / np.array(stats["std"])
    np.testing.assert_allclose(rows[C.OBSERVATION].numpy(), expected[:-1], atol=1e-5)
    np.testing.assert_allclose(rows[C.NEXT, C.OBSERVATION].numpy(), expected[1:], atol=1e-5)
    np.testing.assert_allclose(rows[C.ACTION].numpy(), np.diff(expected, axis=0), atol=1e-5)
    assert rows[C.IS_INIT].tolist() == [True] + [False] * (len(rows) - 1)
    assert rows[C.NEXT, C.DONE].squeeze(-1).tolist() == [False] * (len(rows) - 1) + [True]
    assert not rows[C.NEXT, C.TRUNCATED].any()
    assert (rows[C.EPISODE] == k).all()
    # it is a torchrl replay buffer over transitions
    assert again.sample(8)[C.OBSERVATION].shape == (8, 8)


def test_rebuild_is_byte_identical(data_root: Path) -> None:
    a = DemonstrationDataset.build("a", REQUEST)
    first = tree_digest(a.data_path)
    DemonstrationDataset.build("a", REQUEST, overwrite=True)
    assert tree_digest(a.data_path) == first
    other = copy.deepcopy(REQUEST)
    other["params"]["seed"] = 1
    b = DemonstrationDataset.build("a", other, overwrite=True)
    assert tree_digest(b.data_path) != first


def test_failed_build_keeps_previous_dataset(data_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    DemonstrationDataset.build("syn", REQUEST)
    before = tree_digest(data_root / "syn")
    import tvirl.data.storage as storage

    def broken(trajectories):
        raise RuntimeError("disk full")

    monkeypatch.setattr(storage, "trajectories_to_tensordict", broken)
    other = copy.deepcopy(REQUEST)
    other["params"]["seed"] = 3
    with pytest.raises(RuntimeError, match="disk full"):
        DemonstrationDataset.build("syn", other, overwrite=True)
    assert tree_digest(data_root / "syn") == before
    assert sorted(p.name for p in data_root.iterdir() if not p.name.startswith(".lock-")) == ["syn"]


KILL_SCRIPT = """
import json, sys, time
import tvirl.data.storage as storage
def slow_dump(*args, **kwargs):
    print("WRITING", flush=True)
    time.sleep(60)
storage.json.dump = slow_dump
storage.DemonstrationDataset.build("syn", json.loads(sys.argv[1]))
"""


def test_killed_build_leaves_nothing_readable(data_root: Path) -> None:
    import json

    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, json.dumps(REQUEST)],
        stdout=subprocess.PIPE, env={**os.environ, "TVIRL_DATA_ROOT": str(data_root)},
    )
    assert proc.stdout.readline().strip() == b"WRITING"  # memmaps written, metadata pending
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with pytest.raises(DatasetNotFoundError):
        DemonstrationDataset("syn")
    assert any(p.name.startswith(".building-syn") for p in data_root.iterdir())
    ds = DemonstrationDataset.build("syn", REQUEST)  # the next build succeeds and cleans up
    assert ds.metadata["num_trajectories"] == 40
    assert sorted(p.name for p in data_root.iterdir() if not p.name.startswith(".lock-")) == ["syn"]


SLOW_SCRIPT = """
import json, sys, time
import tvirl.data.storage as storage
real_dump = storage.json.dump
def slow_dump(*args, **kwargs):
    print("WRITING", flush=True)
    time.sleep(2)
    real_dump(*args, **kwargs)
storage.json.dump = slow_dump
storage.load_dataset(json.loads(sys.argv[1]))
print("BUILT", flush=True)
"""


def test_two_processes_opening_a_dataset_not_yet_built_both_get_one_build(data_root: Path) -> None:
    """Two seeds launched at once: the second waits for the first's build and opens it, rather than
    deleting its temporary folder or failing because the dataset appeared meanwhile."""
    import json

    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_SCRIPT, json.dumps(SYNTHETIC_SMALL)],
        stdout=subprocess.PIPE, env={**os.environ, "TVIRL_DATA_ROOT": str(data_root)},
    )
    assert proc.stdout.readline().strip() == b"WRITING"  # the first build holds the lock, half written
    ds = load_dataset(dict(SYNTHETIC_SMALL))  # waits for it, then opens it
    assert proc.stdout.readline().strip() == b"BUILT" and proc.wait() == 0
    assert ds.metadata["num_trajectories"] == 40
    name = SYNTHETIC_SMALL["name"]
    assert ds.metadata == DemonstrationDataset(name).metadata
    assert [p.name for p in data_root.iterdir() if not p.name.startswith(".lock-")] == [name]


def test_open_or_build_checks_the_request(data_root: Path) -> None:
    config = dict(SYNTHETIC_SMALL)
    ds = load_dataset(config)
    assert load_dataset(config).metadata == ds.metadata
    changed = copy.deepcopy(config)
    changed["preprocessing"] = [{"name": "state_difference_actions"}]
    with pytest.raises(DatasetMismatchError, match="preprocessing: stored .*normalize"):
        load_dataset(changed)
    changed["rebuild"] = True
    assert load_dataset(changed).metadata["preprocessing"] == [{"name": "state_difference_actions"}]


def test_missing_path_and_unknown_source(data_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="does-not-exist"):
        DemonstrationDataset.build("x", {"source": "synthetic", "path": str(tmp_path / "does-not-exist")})
    with pytest.raises(UnknownDatasetError, match="unknown dataset source 'nope'.*synthetic"):
        DemonstrationDataset.build("x", {"source": "nope"})
    with pytest.raises(DatasetNotFoundError, match="no stored dataset 'absent'"):
        DemonstrationDataset("absent")


def _store(trajectories: list[Trajectory], preprocessing=()) -> DemonstrationDataset:
    return DemonstrationDataset.from_source_data(
        "bad", SourceData(trajectories), {"source": "memory", "preprocessing": list(preprocessing)}
    )


def _traj(n: int = 5, d: int = 3, **kw) -> Trajectory:
    obs = np.arange(n * d, dtype=np.float32).reshape(n, d)
    return Trajectory(observation=obs, action=np.diff(obs, axis=0), source=kw.pop("source", "demo_7"), **kw)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: _traj(n=1), r"demo_7: trajectory has 1 step\(s\); expected at least 2"),
        (lambda: _traj().replace(observation=np.where(np.eye(5, 3) > 0, np.nan, 1.0)),
         r"demo_7: field 'observation' has a non-finite value .* at index \(0, 0\)"),
        (lambda: _traj().replace(action=np.full((4, 3), np.inf)), r"demo_7: field 'action' has a non-finite"),
        (lambda: _traj().replace(action=np.zeros((5, 3))), r"demo_7: field 'action' has shape \(5, 3\); expected \[4, D\]"),
        (lambda: _traj(skill_id=np.zeros(3, dtype=np.int64)), r"demo_7: field 'skill_id' has 3 rows; expected 5"),
        (lambda: _traj(reward=np.zeros(5)), r"demo_7: field 'reward' has 5 rows; expected 4"),
        (lambda: _traj().replace(action=None), r"demo_7: field 'action' is missing; add StateDifferenceActions"),
    ],
)
def test_bad_trajectories_are_named(data_root: Path, make, message: str) -> None:
    with pytest.raises(DataValidationError, match=message):
        _store([_traj(source="demo_1"), make()])
    assert not (data_root / "bad").exists()


def test_failed_build_never_overwrites(data_root: Path) -> None:
    good = _store([_traj(), _traj(n=6)])
    before = tree_digest(good.data_path)
    with pytest.raises(DataValidationError):
        DemonstrationDataset.from_source_data(
            "bad", SourceData([_traj(n=1)]), {"source": "memory"}, overwrite=True
        )
    assert tree_digest(good.data_path) == before
    with pytest.raises(FileExistsError, match="overwrite=True"):
        DemonstrationDataset.from_source_data("bad", SourceData([_traj()]), {"source": "memory"})


def test_skill_boundaries_and_context_are_stored(data_root: Path) -> None:
    obs = np.random.default_rng(0).normal(size=(6, 2)).astype(np.float32)
    traj = Trajectory(observation=obs, action=np.diff(obs, axis=0), context=obs * 2,
                      skill_id=np.array([0, 0, 2, 2, 1, 1]), task=3, reward=np.arange(5.0))
    ds = _store([traj, traj])
    rows = ds.data[:5]
    assert rows[C.SKILL_ID].tolist() == [0, 0, 2, 2, 1]
    assert rows[C.SKILL_BOUNDARY].tolist() == [False, False, True, False, True]
    assert torch.equal(rows[C.NEXT, C.CONTEXT], torch.as_tensor(obs[1:] * 2))
    assert rows[C.TASK].tolist() == [3] * 5
    assert rows[C.NEXT, C.REWARD].squeeze(-1).tolist() == [0, 1, 2, 3, 4]
    assert ds.metadata["num_tasks"] == 4 and ds.metadata["context_dim"] == 2
