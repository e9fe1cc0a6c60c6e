"""Trajectory reconstruction with a trained low-level policy, as in the paper's Table 1.

Options come from q (greedy b, mean z, held within options); π is rolled out open-loop from
the true start state, ``s_{t+1} = s_t + mean π(a_t | s_t, a_{t-1}, z_t)``, carrying its LSTM
state from step to step, so a trajectory of T steps costs T LSTM steps (the authors' code re-ran
the whole prefix at every step: O(T²)).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.data import contract as C
from tvirl.modules import LowLevelPolicy, VariationalNetwork


@torch.no_grad()
def infer_options(variational: VariationalNetwork, batch: TensorDictBase) -> TensorDictBase:
    """q's deterministic segmentation of a [B, T] batch: greedy b and mean z, held per option."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return variational(batch.copy())


@torch.no_grad()
def open_loop_rollout(low_level: LowLevelPolicy, start: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """States [B, T+1, D] from start states [B, D] and per-step options z [B, T, Dz]."""
    observation_key, prev_action_key, option_z_key = low_level.core.input_keys
    hidden_keys = low_level.core.hidden_keys
    batch, steps = z.shape[:2]
    state = start
    td = TensorDict(
        {prev_action_key: torch.zeros(batch, low_level.action_dim, device=start.device),
         C.IS_INIT: torch.ones(batch, dtype=torch.bool, device=start.device)},
        batch_size=[batch], device=start.device,
    )
    states = [state]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(steps):
            td.set(observation_key, state)
            td.set(option_z_key, z[:, t])
            td = low_level(td)
            action = td.get(low_level.action_key)
            state = state + action
            states.append(state)
            for key in hidden_keys:
                td.set(key, td.get(("next", *((key,) if isinstance(key, str) else key))))
            td.set(prev_action_key, action)
            td.set(C.IS_INIT, torch.zeros(batch, dtype=torch.bool, device=start.device))
    return torch.stack(states, 1)


def reconstruction_errors(predicted: torch.Tensor, batch: TensorDictBase) -> torch.Tensor:
    """Per-trajectory MSE over the predicted states s_1..s_L and all dims (start state excluded)."""
    mask = batch.get(C.MASK)
    target = batch.get((C.NEXT, C.OBSERVATION))
    squared = ((predicted[:, 1:] - target) ** 2).mean(-1)
    return (squared * mask).sum(1) / mask.sum(1)
