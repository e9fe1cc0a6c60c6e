"""Whole-trajectory batches: [B, T] TensorDicts with a validity mask, for TVI training.

Each trajectory of the chosen split is cut into windows of at most ``max_length``
transitions (a long trajectory into ``ceil(L / max_length)`` windows of near-equal length,
so no tiny remainder is left). One epoch visits every window once, in a seeded random
order (without replacement). Rows are right-padded; padding is zero and
``("collector", "mask")`` is False there, torchrl's convention for padded trajectories.

Under data-parallel training (``num_shards`` > 1) every rank builds the same batcher with its
own ``shard``: all ranks draw the same seeded order of global batches, and each takes its
contiguous, disjoint part of every batch, so the global batches do not depend on the number of
ranks (a run resumed with another world size sees the same data, re-sharded).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import torch
from tensordict import TensorDict

from tvirl.data import contract as C
from tvirl.data.storage import DemonstrationDataset


def window_index(
    starts: torch.Tensor, lengths: torch.Tensor, max_length: int | None, min_length: int = 1
) -> torch.Tensor:
    """Row indices [num_windows, max_length] of every window (-1 on padding)."""
    pieces = []
    for start, length in zip(starts.tolist(), lengths.tolist()):
        count = 1 if max_length is None else math.ceil(length / max_length)
        bounds = [start + (length * k) // count for k in range(count + 1)]
        pieces += [(a, b - a) for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= min_length]
    width = max(n for _, n in pieces) if max_length is None else max_length
    index = torch.full((len(pieces), width), -1, dtype=torch.long)
    for row, (start, n) in enumerate(pieces):
        index[row, :n] = torch.arange(start, start + n)
    return index


class TrajectoryBatcher:
    """Iterate over [B, T] batches of whole trajectories (or windows) of one split.

    Args:
        dataset: a stored :class:`DemonstrationDataset`.
        split: ``"train"``, ``"test"`` or ``"all"``.
        batch_size: trajectories (windows) per batch.
        max_length: longest window in transitions; ``None`` keeps trajectories whole.
        shuffle: a new seeded permutation every epoch (else dataset order).
        drop_last: drop the last, smaller batch of an epoch.
        seed: seed of the permutations (epoch ``k`` uses ``seed + k``).
        device: where batches are put (the whole split is held there once).
        num_shards, shard: this batcher yields part ``shard`` of ``num_shards`` of every
            ``batch_size`` global batch (data-parallel ranks); a last global batch with fewer
            windows than shards is dropped, so every shard has at least one window.
    """

    def __init__(
        self,
        dataset: DemonstrationDataset,
        split: str = "train",
        batch_size: int = 32,
        max_length: int | None = 100,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        seed: int = 0,
        device: torch.device | str | None = None,
        num_shards: int = 1,
        shard: int = 0,
    ) -> None:
        if not 0 <= shard < num_shards:
            raise ValueError(f"shard {shard} is not one of the {num_shards} shards (0 to {num_shards - 1})")
        if batch_size < num_shards:
            raise ValueError(f"batch_size {batch_size} is smaller than num_shards {num_shards}: "
                             "every rank needs at least one trajectory per batch")
        ids = torch.as_tensor(dataset.split_ids(split), dtype=torch.long)
        if ids.numel() == 0:
            raise ValueError(f"split {split!r} of dataset {dataset.dataset_id!r} is empty")
        starts, lengths = dataset.episode_bounds
        index = window_index(starts[ids], lengths[ids], max_length)
        # Gather the split's rows once into a contiguous block on the target device.
        rows = index[index >= 0]
        self._data = dataset.data[rows].to(device) if device is not None else dataset.data[rows].clone()
        local = torch.full_like(index, -1)
        local[index >= 0] = torch.arange(rows.numel())
        self._index = local.to(self._data.device)
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.seed = seed
        self.num_shards, self.shard = num_shards, shard
        self.epoch = 0

    @property
    def num_windows(self) -> int:
        return self._index.shape[0]

    def __len__(self) -> int:
        full, rest = divmod(self.num_windows, self.batch_size)
        return full if (self.drop_last or rest < max(self.num_shards, 1)) else full + 1

    def batch(self, windows: torch.Tensor) -> TensorDict:
        """The [B, T] batch of the given window numbers, trimmed to its longest row."""
        index = self._index[windows.to(self._index.device)]
        mask = index >= 0
        width = int(mask.sum(1).max())
        index, mask = index[:, :width], mask[:, :width]
        batch = self._data[index.clamp_min(0)]
        batch = batch.apply(lambda x: x * mask.view(*mask.shape, *([1] * (x.ndim - 2))).to(x.dtype))
        batch[C.IS_INIT][:, 0] = True  # every window starts a sequence
        batch.set(C.MASK, mask)
        return batch

    def __iter__(self) -> Iterator[TensorDict]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed + self.epoch)
            order = torch.randperm(self.num_windows, generator=generator)
        else:
            order = torch.arange(self.num_windows)
        self.epoch += 1
        for k in range(len(self)):
            windows = order[k * self.batch_size : (k + 1) * self.batch_size]
            if self.num_shards > 1:
                windows = windows.tensor_split(self.num_shards)[self.shard]
            yield self.batch(windows)
