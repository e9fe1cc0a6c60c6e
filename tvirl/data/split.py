"""Deterministic train/test split by trajectory, so held-out trajectories are never trained on."""

from __future__ import annotations

import numpy as np


def split_trajectories(
    num_trajectories: int, test_fraction: float = 0.1, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Split trajectory indices into sorted (train, test) lists with a seeded permutation.

    At least one trajectory lands in each split whenever ``0 < test_fraction < 1`` and there
    are two or more trajectories.
    """
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    if num_trajectories < 1:
        raise ValueError("cannot split an empty set of trajectories")
    num_test = int(round(test_fraction * num_trajectories))
    if test_fraction > 0 and num_trajectories >= 2:
        num_test = min(max(num_test, 1), num_trajectories - 1)
    order = np.random.default_rng(seed).permutation(num_trajectories)
    return sorted(order[num_test:].tolist()), sorted(order[:num_test].tolist())
