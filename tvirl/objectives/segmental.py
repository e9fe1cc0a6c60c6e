"""SegmentalTVILoss: the TVI objective with option boundaries marginalised exactly.

Instead of sampling b from q and scoring it with REINFORCE, the loss sums over *every*
segmentation of each trajectory with a semi-Markov forward recursion
(:func:`tvirl.modules.semi_markov.log_partition`)::

    log Z(τ) = log Σ_segmentations Π_options exp(ELBO(option))  ≤  log p(τ)

Each option's ELBO is scored by :class:`~tvirl.modules.segmental.SegmentalPosterior` (π's
log-likelihood with z ~ q(z | option) reparameterised, minus β KL, plus the duration prior and
the option cost). The gradient of log Z is the posterior-weighted gradient of the options'
ELBOs: exact in b, no score-function variance. η, when given, is behaviour-cloned on the MAP
segmentation (b, and each option's mean z), detached from q, as the authors' code trains it.

A ``temperature`` T > 1 maximises T·log Σ_ζ exp(ELBO/T) instead (deterministic annealing, Ueda &
Nakano 1998): the gradient is the ELBOs' gradient under the posterior flattened by T, so early
in training every segmentation keeps a share and the option model cannot lock onto the first
segmentation it happens to fit (docs/method.md). T = 1 is the exact objective.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule

from tvirl.modules import keys as K
from tvirl.modules.hierarchical import PreviousStepInputs
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.options import hold
from tvirl.modules.segmental import SegmentalPosterior
from tvirl.modules.semi_markov import NEG, first_bad_step, log_partition, viterbi
from tvirl.objectives.utils import external_in_keys, masked_mean


class SegmentalTVILoss(LossModule):
    """Maximises log Σ_ζ exp(ELBO) over segmentations, per step, on ``[B, T]`` batches.

    Outputs: ``loss_segmental`` (−log Z per valid step), ``loss_high_level`` (η's behaviour
    cloning on the MAP options, when η is given), and detached diagnostics: the MAP number of
    steps per option, the posterior's entropy proxy ``map_log_prob`` (log of the
    MAP segmentation's posterior probability, per trajectory), π's log-likelihood (with
    primitives: the options' exact evidence) and, with the amortised encoder, the KL per option of
    the MAP segmentation, and π's action scale. ``log_partition`` is the objective's value,
    T·log Z_T, at ``temperature`` T (log Z itself at T = 1).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads or writes itself (the modules own theirs).

        Attributes:
            mask: valid steps, [B, T] bool. Defaults to ``("collector", "mask")``.
        """

        mask: NestedKey = K.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_segmental",
        "loss_high_level",
        "log_partition",
        "map_option_length",
        "map_log_prob",
        "log_likelihood_per_step",
        "kl_per_option",
        "action_scale",
        "temperature",
    ]

    def __init__(self, posterior: SegmentalPosterior, high_level: HighLevelPolicy | None = None,
                 temperature: float = 1.0) -> None:
        super().__init__()
        if not temperature > 0:
            raise ValueError(f"SegmentalTVILoss: temperature must be > 0 (1: the exact objective), got {temperature}")
        self.posterior, self.high_level = posterior, high_level
        self.temperature = float(temperature)  # a schedule may lower it to 1 (SetCoefficient)
        if high_level is not None:
            self._previous = PreviousStepInputs(
                posterior.action_key, high_level.option_b_key, high_level.option_z_key,
                prev_action_key=high_level.core.input_keys[1], prev_b_key=high_level.prev_b_key,
                prev_z_key=high_level.prev_z_key, option_steps_key=high_level.option_steps_key,
            )
        if posterior.mask_key != self.tensor_keys.mask:
            self.set_keys(mask=posterior.mask_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        """Batch keys the loss needs: the posterior's, the mask, and η's external inputs."""
        keys = [*self.posterior.in_keys, self.tensor_keys.mask]
        if self.high_level is not None:
            hidden = list(self.high_level.core.hidden_keys)
            keys += external_in_keys([self.high_level], [*self._previous.out_keys, *hidden])
        return list(dict.fromkeys(keys))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Score every candidate option, marginalise the boundaries, return the losses."""
        mask = tensordict.get(self.tensor_keys.mask)
        parts = self.posterior.segment_scores(tensordict, sample=True)
        score, rows = parts["score"], parts["rows"]
        temperature = float(self.temperature)
        log_z = temperature * log_partition(score / temperature, rows, self.posterior.min_length)
        if not bool(torch.isfinite(log_z).all()) or bool((log_z < NEG / 2).any()):
            raise FloatingPointError(f"SegmentalTVILoss: {first_bad_step(score, rows, self.posterior.min_length)}")
        n = mask.sum().clamp_min(1)
        loss_segmental = -log_z.sum() / n
        starts, length = viterbi(score, rows, self.posterior.min_length)
        map_score = self._path_sum(score.detach(), length)
        num_map = starts.sum().clamp_min(1)
        out = {
            "loss_segmental": loss_segmental,
            "log_partition": (log_z.sum() / n).detach(),
            "map_option_length": (n / num_map).detach().float(),
            "map_log_prob": (map_score - log_z.detach()).mean(),
            "log_likelihood_per_step": (self._path_sum(parts["log_likelihood"].detach(), length).sum() / n),
            "action_scale": self.posterior.decoder.scale.detach(),
            "temperature": torch.tensor(temperature),
        }
        if "kl" in parts:  # the amortised encoder's code cost (primitives integrate z out exactly)
            out["kl_per_option"] = self._path_sum(parts["kl"].detach(), length).sum() / num_map
        if self.high_level is not None:
            chosen = (length - self.posterior.min_length).clamp_min(0)
            z = self.posterior.option_codes(parts, chosen)  # each MAP option's mean code, as rollouts use
            out["loss_high_level"] = self._high_level_loss(tensordict, starts, hold(z, starts), mask)
        else:
            out["loss_high_level"] = loss_segmental.new_zeros(())
        return TensorDict(out, batch_size=[])

    def _path_sum(self, values: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
        """Per-row sum of ``values [B, T, num_lengths]`` over the options of a segmentation
        (``length``: each option's length at its start, 0 elsewhere)."""
        index = (length - self.posterior.min_length).clamp_min(0).unsqueeze(-1)
        picked = values.gather(-1, index).squeeze(-1)
        return torch.where(length > 0, picked, 0.0).sum(-1)

    def _high_level_loss(self, tensordict: TensorDictBase, starts: torch.Tensor, z: torch.Tensor,
                         mask: torch.Tensor) -> torch.Tensor:
        """−log η(b, z) of the MAP options per valid step (η's behaviour cloning; q detached)."""
        eta = self.high_level
        td = tensordict.copy()
        td.set(eta.option_b_key, starts)
        td.set(eta.option_z_key, z)
        td = self._previous(td)
        with set_recurrent_mode(True):
            lp_b, lp_z = eta.log_probs(td)
        return -masked_mean(lp_b + lp_z, mask)
