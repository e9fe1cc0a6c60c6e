"""DDPG on slices of recorded rollouts, for recurrent actors (R2D2's stored state + burn-in)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import DDPGLoss

from tvirl.data.contract import MASK


class SequenceDDPGLoss(DDPGLoss):
    """:class:`~torchrl.objectives.DDPGLoss` over ``[N, sequence_length]`` slices of rollouts.

    The input is what a :class:`~torchrl.data.SliceSampler` returns: ``N * sequence_length``
    transitions, slice after slice, each slice within one episode. Actor and target actor run
    over every slice in recurrent mode (one LSTM call, BPTT through the slice) from the
    recurrent state stored at its first step, i.e. the state the collecting policy acted from;
    the first ``burn_in`` steps only refresh that stale state and are left out of the actor loss.
    The critic's TD(0) loss covers every step. ``sequence_length=1`` is DDPG on single
    transitions from their stored states.
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        *,
        sequence_length: int,
        burn_in: int = 0,
        **kwargs,
    ) -> None:
        if sequence_length < 1 or not 0 <= burn_in < sequence_length:
            raise ValueError(f"need sequence_length >= 1 and 0 <= burn_in < sequence_length, got "
                             f"{sequence_length} and {burn_in}")
        super().__init__(actor_network, value_network, **kwargs)
        self.sequence_length, self.burn_in = sequence_length, burn_in
        self.loss_mask_key = MASK

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.ndim != 1 or tensordict.numel() % self.sequence_length:
            raise ValueError(f"expected a flat batch of slices of {self.sequence_length} steps, got a batch of "
                             f"shape {tuple(tensordict.shape)}")
        sequences = tensordict.reshape(-1, self.sequence_length)
        if MASK in sequences.keys(True):
            sequences = sequences.exclude(MASK)
        with set_recurrent_mode(True):
            loss_value, metadata = self.loss_value(sequences)
            trained = torch.arange(self.sequence_length, device=sequences.device) >= self.burn_in
            masked = sequences.clone(False)
            masked.set(MASK, trained.expand(sequences.shape))
            loss_actor, metadata_actor = self.loss_actor(masked)
        metadata.update(metadata_actor)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **metadata}, batch_size=[])
