"""The seeded trajectory split and the [B, T] whole-trajectory batches with their mask."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from conftest import SYNTHETIC_SMALL
from tvirl.data import contract as C
from tvirl.data.sampler import TrajectoryBatcher, window_index
from tvirl.data.split import split_trajectories
from tvirl.data.storage import load_dataset


def test_split_is_disjoint_complete_and_deterministic() -> None:
    train, test = split_trajectories(100, 0.1, seed=4)
    assert len(test) == 10 and len(train) == 90
    assert not set(train) & set(test) and sorted(train + test) == list(range(100))
    assert (train, test) == split_trajectories(100, 0.1, seed=4)
    assert test != split_trajectories(100, 0.1, seed=5)[1]
    assert split_trajectories(2, 0.01, seed=0)[1] != []  # never an empty test split
    with pytest.raises(ValueError, match="test_fraction"):
        split_trajectories(10, 1.0)


def test_stored_split_holds_out_test_trajectories(data_root: Path) -> None:
    ds = load_dataset(SYNTHETIC_SMALL)
    train = TrajectoryBatcher(ds, "train", batch_size=8, max_length=None)
    test = TrajectoryBatcher(ds, "test", batch_size=8, max_length=None)
    seen_train = {int(e) for b in train for e in b[C.EPISODE][b[C.MASK]].unique()}
    seen_test = {int(e) for b in test for e in b[C.EPISODE][b[C.MASK]].unique()}
    assert seen_train == set(ds.metadata["split"]["train"])
    assert seen_test == set(ds.metadata["split"]["test"]) and len(seen_test) == 8


def test_window_index_cuts_evenly() -> None:
    index = window_index(torch.tensor([0, 250]), torch.tensor([250, 30]), max_length=100)
    lengths = (index >= 0).sum(1).tolist()
    assert lengths == [83, 83, 84, 30]
    assert index[0, 0] == 0 and index[2, 83] == 249 and index[3, 0] == 250
    assert index.shape == (4, 100)


def test_batches_mask_and_padding(data_root: Path) -> None:
    ds = load_dataset(SYNTHETIC_SMALL)
    batcher = TrajectoryBatcher(ds, "all", batch_size=5, max_length=None, shuffle=False)
    starts, lengths = ds.episode_bounds
    batch = next(iter(batcher))
    mask = batch[C.MASK]
    assert batch.batch_size == (5, int(lengths[:5].max()))
    assert mask.sum(1).tolist() == lengths[:5].tolist()
    assert mask[:, 0].all() and (mask[:, 1:] <= mask[:, :-1]).all()  # right-padded
    for row in range(5):
        n = int(lengths[row])
        stored = ds.data[int(starts[row]) : int(starts[row]) + n]
        assert torch.equal(batch[C.OBSERVATION][row, :n], stored[C.OBSERVATION])
        assert torch.equal(batch[C.ACTION][row, :n], stored[C.ACTION])
        assert torch.equal(batch[C.SKILL_ID][row, :n], stored[C.SKILL_ID])
        assert (batch[C.OBSERVATION][row, n:] == 0).all() and not batch[C.IS_INIT][row, n:].any()
    assert batch[C.IS_INIT][:, 0].all()


def test_epochs_visit_every_window_once(data_root: Path) -> None:
    ds = load_dataset(SYNTHETIC_SMALL)
    batcher = TrajectoryBatcher(ds, "train", batch_size=7, max_length=30, seed=1)
    _, lengths = ds.episode_bounds
    train_steps = int(lengths[ds.metadata["split"]["train"]].sum())
    epochs = []
    for _ in range(2):
        batches = list(batcher)
        assert len(batches) == len(batcher) and all(b.batch_size[1] <= 30 for b in batches)
        episodes = torch.cat([b[C.EPISODE][b[C.MASK]] for b in batches])
        assert episodes.numel() == train_steps  # every transition exactly once
        counts = torch.bincount(episodes, minlength=len(lengths))
        assert torch.equal(counts[ds.metadata["split"]["train"]], lengths[ds.metadata["split"]["train"]])
        epochs.append(torch.cat([b[C.EPISODE][:, 0] for b in batches]))
    assert not torch.equal(epochs[0], epochs[1])  # reshuffled each epoch
    again = TrajectoryBatcher(ds, "train", batch_size=7, max_length=30, seed=1)
    assert torch.equal(torch.cat([b[C.EPISODE][:, 0] for b in again]), epochs[0])
    assert len(TrajectoryBatcher(ds, "train", batch_size=7, max_length=30, drop_last=True)) == batcher.num_windows // 7
