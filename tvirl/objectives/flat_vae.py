"""FlatVAELoss: the flat VAE baseline's objective, a segment VAE with one segment per trajectory."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from tvirl.modules.low_level import LowLevelPolicy
from tvirl.modules.variational import VariationalNetwork
from tvirl.objectives.skill_vae import SkillVAELoss


class FlatVAELoss(SkillVAELoss):
    """−Σ_t log π(a_t | s, a_<t, z) + β KL(q(z | τ) ‖ N(0, I)) with **one** z per row.

    The flat VAE of the paper's Table 1 is "TVI with a single option": q's bidirectional
    encoder reads the whole row (trajectory) and its z head at the first step gives one
    Normal z (the backward LSTM pass at step 0 has read every step); π decodes the whole row
    with that z held constant. This is :class:`SkillVAELoss` with the segmentation fixed to a
    single segment starting at step 0, so both baselines share one tested implementation.
    Feed it whole trajectories (``TrajectoryBatcher(max_length=None)``): a window would get
    its own z. q's termination head is not used.
    """

    def __init__(self, variational: VariationalNetwork, low_level: LowLevelPolicy, *, kl_weight: float = 0.01) -> None:
        super().__init__(variational, low_level, kl_weight=kl_weight, segment_length=(1, 1))

    @property
    def in_keys(self) -> list:
        return [*self.variational.encoder.input_keys, self.tensor_keys.mask]

    def _starts(self, td: TensorDictBase) -> torch.Tensor:
        starts = torch.zeros(td.shape, dtype=torch.bool, device=td.device)
        starts[..., 0] = True
        return starts
