"""SkillVAELoss: pretraining π as the decoder of a segment VAE (the paper's π pre-training)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributions as D
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule

from tvirl.modules import keys as K
from tvirl.modules.hierarchical import PreviousStepInputs
from tvirl.modules.low_level import LowLevelPolicy
from tvirl.modules.variational import VariationalNetwork
from tvirl.objectives.utils import WritesModuleInputs, _autocast, check_module_keys, masked_mean


def random_segment_starts(
    shape: torch.Size, min_length: int, max_length: int, device: torch.device | None = None
) -> torch.Tensor:
    """Start flags ``[B, T]`` of back-to-back segments with lengths uniform in
    ``[min_length, max_length]`` (vectorised: cumulative sums of sampled lengths)."""
    B, T = shape
    count = -(-T // min_length) + 1
    lengths = torch.randint(min_length, max_length + 1, (B, count), device=device)
    starts_at = lengths.cumsum(-1) - lengths
    flags = torch.zeros(B, T + 1, dtype=torch.bool, device=device)
    flags.scatter_(-1, starts_at.clamp(max=T), True)
    return flags[:, :T]


class SkillVAELoss(WritesModuleInputs, LossModule):
    """−Σ log π(a_t | s, a_<t, z_seg(t)) + β Σ_segments KL(q(z | segment) ‖ N(0, I)), per valid step.

    Each trajectory is cut into back-to-back segments — random lengths in ``segment_length``
    or, when ``segmentation`` names a key, the starts stored there (e.g. ground truth). Each
    segment is encoded **on its own** by q's encoder and z head (q sees only that segment; the
    segment's z is q's z distribution at its first step, as in TVI's z-hold), z is drawn with
    ``rsample``, and π decodes the whole trajectory with z held per segment (π's LSTM runs
    across segments, as in joint training). Trains π plus q's encoder and z head.
    ``autocast_dtype`` as in :class:`~tvirl.objectives.TVILoss`.

    ``prior`` replaces N(0, I) by a learned prior over each segment's z, the role η plays in TVI:
    ``prior(observation, previous_z)`` gets every segment's first observation ``[N, D_s]`` and the
    z drawn for the segment before it in the same row (zeros for a row's first) ``[N, Z]``, and
    returns a ``torch.distributions.Normal``; its parameters are trained by the KL term.
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the loss owns (``.set_keys``): ``mask`` (default: q's) and ``segmentation``
        (given segment starts) are read from the batch; ``option_z``, ``prev_action``,
        ``option_b`` and ``option_steps`` are written for π (default: π's in_keys; a key π does
        not read is refused when set). The observation and action are q's and π's own keys."""

        mask: NestedKey = K.MASK
        option_z: NestedKey = K.OPTION_Z
        prev_action: NestedKey = K.PREV_ACTION
        option_b: NestedKey = K.OPTION_B
        option_steps: NestedKey = K.OPTION_STEPS
        segmentation: NestedKey = ("skill", "boundary")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM
    out_keys = ["loss_low_level", "loss_kl", "log_prob_low_level", "kl", "mean_segment_length", "action_mse"]

    def __init__(
        self,
        variational: VariationalNetwork,
        low_level: LowLevelPolicy,
        *,
        kl_weight: float = 0.01,
        segment_length: tuple[int, int] | None = None,
        use_segmentation: bool = False,
        prior: Callable[[torch.Tensor, torch.Tensor], D.Normal] | None = None,
        autocast_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.autocast_dtype = autocast_dtype
        self.prior = prior
        self.variational, self.low_level = variational, low_level
        self.kl_weight = float(kl_weight)
        if segment_length is None:  # q's option-length bounds (the model config's)
            segment_length = (variational.option_lengths.min, variational.option_lengths.upper)
        if not 1 <= segment_length[0] <= segment_length[1]:
            raise ValueError(f"segment_length must satisfy 1 <= min <= max, got {segment_length}")
        self.segment_length = tuple(segment_length)
        self.use_segmentation = use_segmentation
        check_module_keys("SkillVAELoss", variational, low_level)
        self._adopt_module_keys(mask=variational.encoder.mask_key or K.MASK)

    def _module_inputs(self) -> dict[str, tuple[str, NestedKey]]:
        """What the loss writes for π (b and the counter only where π reads the option phase)."""
        pi = self.low_level
        inputs = {
            "option_z": ("low_level.option_z_key", pi.option_z_key),
            "prev_action": ("low_level.prev_action_key", pi.prev_action_key),
        }
        if pi.use_phase:
            inputs["option_b"] = ("low_level.option_b_key", pi.option_b_key)
            inputs["option_steps"] = ("low_level.option_steps_key", pi.option_steps_key)
        return inputs

    def _rebuild(self) -> None:
        k = self.tensor_keys
        self._previous = PreviousStepInputs(
            self.low_level.action_key, k.option_b, k.option_z, k.prev_action, None, None, k.option_steps
        )

    @property
    def in_keys(self) -> list:
        """Batch keys the loss needs: observation, action, mask (and the segmentation if used)."""
        k = self.tensor_keys
        keys = [*self.variational.encoder.input_keys, k.mask]
        return keys + ([k.segmentation] if self.use_segmentation else [])

    def _starts(self, td: TensorDictBase) -> torch.Tensor:
        if self.use_segmentation:
            key = self.tensor_keys.segmentation
            if key not in td.keys(True):
                raise KeyError(f"SkillVAELoss(use_segmentation=True) needs the key {key!r} in the batch")
            starts = td.get(key).bool().clone()
            starts[..., 0] = True
            return starts
        return random_segment_starts(td.shape, *self.segment_length, device=td.device)

    def _prior(self, td: TensorDictBase, rows: torch.Tensor, first: torch.Tensor, z_seg: torch.Tensor) -> D.Normal:
        """N(0, I), or the learned prior given each segment's first state and the z before it."""
        if self.prior is None:
            return D.Normal(torch.zeros_like(z_seg), torch.ones_like(z_seg))
        observation = td.get(self.low_level.observation_key)[rows, first]
        continues = torch.cat([rows.new_zeros(1, dtype=torch.bool), rows[1:] == rows[:-1]])  # same row as the one before
        previous = torch.cat([z_seg.new_zeros(1, z_seg.shape[-1]), z_seg[:-1]]) * continues.unsqueeze(-1)
        return self.prior(observation, previous)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k, q = self.tensor_keys, self.variational
        if tensordict.batch_dims != 2:
            raise ValueError(f"SkillVAELoss expects a [B, T] batch, got batch_size {tuple(tensordict.shape)}")
        td = tensordict.copy()
        B, T = td.shape
        mask = td.get(k.mask, None)
        if mask is None:
            mask = torch.ones(B, T, dtype=torch.bool, device=td.device)
        starts = self._starts(td) & mask
        seg_id = (starts.flatten().cumsum(0) - 1).view(B, T)  # global segment index per step
        rows, first = starts.nonzero(as_tuple=True)
        lengths = torch.bincount(seg_id[mask], minlength=rows.numel())
        width = int(lengths.max())
        offsets = torch.arange(width, device=td.device)
        cols = (first.unsqueeze(-1) + offsets).clamp(max=T - 1)
        seg_mask = offsets < lengths.unsqueeze(-1)
        enc = q.encoder
        segments = TensorDict(
            {key: td.get(key)[rows.unsqueeze(-1), cols] for key in enc.input_keys},
            batch_size=[rows.numel(), width],
        )
        if enc.mask_key is not None:
            segments.set(enc.mask_key, seg_mask)
        with _autocast(td.device, self.autocast_dtype):
            segments = q.params_module(segments)
        loc = segments.get(q.z_loc_key)[:, 0]
        scale = segments.get(q.z_scale_key)[:, 0]
        posterior = D.Normal(loc, scale)
        z_seg = posterior.rsample()
        kl = D.kl_divergence(posterior, self._prior(td, rows, first, z_seg)).sum(-1)

        td.set(k.option_z, z_seg[seg_id.clamp(min=0)])
        td.set(k.option_b, starts)
        td = self._previous(td)  # a_{t-1} and the option counter (π's phase reads b and the counter)
        action = td.get(self.low_level.action_key)
        with set_recurrent_mode(True), _autocast(td.device, self.autocast_dtype):
            dist = self.low_level.get_dist(td)
            lp_pi = dist.log_prob(action)
        n = mask.sum().clamp(min=1)
        loss_low_level = -masked_mean(lp_pi, mask)
        loss_kl = self.kl_weight * kl.sum() / n
        return TensorDict(
            {
                "loss_low_level": loss_low_level,
                "loss_kl": loss_kl,
                "log_prob_low_level": (-loss_low_level).detach(),
                "kl": kl.mean().detach(),
                "mean_segment_length": (n / rows.numel()).detach().float(),
                "action_mse": masked_mean((dist.mean.detach().float() - action).pow(2).mean(-1), mask),
            },
            batch_size=[],
        )
