"""q's MAP options of a split's demonstrations, in one batch: what the run-time option models
(:class:`~tvirl.rl.OptionGoals`, :class:`~tvirl.rl.NearestCodes`) are fitted on."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.data.sampler import TrajectoryBatcher
from tvirl.modules import keys as K
from tvirl.modules.segmental import SegmentalPosterior


def demo_map_options(posterior: SegmentalPosterior, dataset, split: str, *, needs: str,
                     context_key=K.CONTEXT) -> TensorDictBase:
    """Every ``split`` demo, whole, with q's MAP option starts and mean codes written (evaluation
    mode, no gradient). ``needs`` names the caller in the error for a dataset without a task context."""
    batch = next(iter(TrajectoryBatcher(dataset, split, 100_000, None, shuffle=False)))
    if context_key not in batch.keys():
        raise ValueError(f"{needs} needs the demos' task context ('{context_key}'); the dataset has none")
    if posterior.action_key not in batch.keys(True):  # q rebuilt for the env reads π's state difference key
        batch.set(posterior.action_key, batch.get(K.ACTION))
    posterior.eval()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        posterior(batch)
    return batch
