"""Trajectory reconstruction with a trained low-level policy, as in the paper's Table 1.

Options come from q (greedy b, mean z, held within options); π is rolled out open-loop from
the true start state, ``s_{t+1} = s_t + mean π(a_t | s_t, a_{t-1}, z_t)``, carrying its LSTM
state from step to step, so a trajectory of T steps costs T LSTM steps (the authors' code re-ran
the whole prefix at every step: O(T²)).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.data import contract as C
from tvirl.modules import LowLevelPolicy, OptionDecoder, SegmentalPosterior, VariationalNetwork
from tvirl.modules.low_level import open_loop_rollout
from tvirl.modules.segmental import segment_rollout
from tvirl.objectives.utils import masked_mean


@torch.no_grad()
def infer_options(variational: VariationalNetwork | SegmentalPosterior, batch: TensorDictBase) -> TensorDictBase:
    """q's deterministic segmentation of a [B, T] batch: greedy b (the exact estimator: the MAP
    segmentation) and mean z, held per option."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return variational(batch.copy())


def reconstruct_states(
    low_level: LowLevelPolicy | OptionDecoder, start: torch.Tensor, z: torch.Tensor,
    option_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """Open-loop states s_0..s_T [B, T+1, D] from start states [B, D] and options z [B, T, Dz]
    (with their starts ``option_b`` [B, T], which a π that reads the option phase, or draws
    each option from its start state, needs)."""
    if not isinstance(low_level, LowLevelPolicy):
        if option_b is None:
            raise ValueError("reconstruct_states: a segment decoder needs option_b (the option starts)")
        return segment_rollout(low_level, start, option_b, z)
    rollout = open_loop_rollout(low_level, start, z, option_b=option_b)
    states, actions = rollout.get(low_level.observation_key), rollout.get(low_level.action_key)
    return torch.cat([states, states[:, -1:] + actions[:, -1:]], 1)


def reconstruction_errors(predicted: torch.Tensor, batch: TensorDictBase) -> torch.Tensor:
    """Per-trajectory MSE over the predicted states s_1..s_L and all dims (start state excluded)."""
    mask = batch.get(C.MASK)
    target = batch.get((C.NEXT, C.OBSERVATION))
    squared = ((predicted[:, 1:] - target) ** 2).mean(-1)
    return masked_mean(squared, mask, dim=1)
