"""The state-action critic Q(s, a) shared by every method."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, ValueOperator

from tvirl.modules import keys as K


class _ConcatMLP(nn.Module):
    def __init__(self, in_features: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.mlp = MLP(in_features=in_features, out_features=1, num_cells=[hidden] * layers,
                       activation_class=nn.ReLU)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat(inputs, -1))


def make_critic(
    input_dims: Sequence[int],
    action_dim: int,
    *,
    hidden: int = 256,
    layers: int = 2,
    in_keys: Sequence[NestedKey] = (K.OBSERVATION, K.PREV_ACTION, K.CONTEXT),
    action_key: NestedKey = K.ACTION,
) -> ValueOperator:
    """An MLP Q over ``concat(in_keys, action)`` writing ``state_action_value``.

    The critic sees the Markov env state (normalised joints, their last change, robot and
    object state) rather than the actor's LSTM history: DDPG's target then needs no recurrent
    state, and one critic serves flat and hierarchical actors alike.
    """
    if len(input_dims) != len(in_keys):
        raise ValueError(f"input_dims {list(input_dims)} do not match in_keys {list(in_keys)}")
    return ValueOperator(
        _ConcatMLP(sum(input_dims) + action_dim, hidden, layers),
        in_keys=[*in_keys, action_key],
        out_keys=["state_action_value"],
    )
