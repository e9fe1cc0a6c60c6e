"""TVILoss: the Temporal Variational Inference objective (Shankar & Gupta 2020, eq. 3)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule

from tvirl.modules import keys as K
from tvirl.modules.hierarchical import PreviousStepInputs
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.low_level import LowLevelPolicy
from tvirl.modules.variational import VariationalNetwork
from tvirl.objectives.utils import (
    LearnedBaseline,
    LeaveOneOutBaseline,
    RunningBaseline,
    _autocast,
    WritesModuleInputs,
    check_module_keys,
    external_in_keys,
    masked_mean,
    masked_sum,
    reinforce_loss,
)


class TVILoss(WritesModuleInputs, LossModule):
    """Maximises E_{ζ~q}[Σ_t log π(a_t|·) + w Σ_t log η(ζ_t|·) − β log q(ζ|τ)] on ``[B, T]`` batches.

    Per step, ``log η(ζ_t) = log η(b_t) + b_t log η(z_t)`` and ``log q(ζ_t)`` likewise (forced
    b steps count 0). Every term is summed over valid steps (``mask``) and divided by their
    number. Gradients: z is reparameterised, so ``loss_low_level``, ``loss_high_level`` and
    ``loss_kl`` reach q's z path; b is discrete, so q's termination head learns from
    ``loss_reinforce`` = −Σ_i (R_i − baseline_i) log q(b_i) / N, with R_i the detached
    objective of trajectory i. ``loss_kl``'s value is β·log q(ζ), but only its z part carries
    gradient (the b part's pathwise gradient has zero mean; its real effect is through R).

    Args:
        variational, low_level, high_level: q, π and η (see :func:`tvirl.modules.make_tvi_modules`).
        kl_weight: β, the weight of the −log q term (paper: 0.01).
        option_weight: w, the weight of the η terms (paper: 0.01 early, then 1; set
            ``loss.option_weight`` from a :class:`~tvirl.modules.WarmupSchedule`).
        baseline: ``"running"`` (EMA of the per-step return × length), ``"learned"``
            (an MLP on q's pooled features, trained by ``loss_baseline``) or
            ``"leave_one_out"`` (with ``num_samples`` > 1: each sample's baseline is the mean
            return of the trajectory's other samples — far lower variance, since it removes
            how hard the trajectory itself is).
        baseline_decay: EMA decay of the running baseline.
        normalize_advantage: divide advantages by their batch std (lower variance, rescales
            the termination head's step size).
        credit: ``"trajectory"`` — every b_t's score is weighted by its trajectory's advantage
            R_i − baseline_i; ``"reward_to_go"`` — b_t's score by the return from step t on
            (Σ_{s≥t} r_s − baseline × remaining steps): still unbiased (earlier terms do not
            depend on b_t) and lower variance; ``"immediate"`` — b_t's score by its own step's
            value alone (biased: the authors' code's per-step reward).
        num_samples: K segmentations ζ ~ q drawn per trajectory (the batch is stacked K times);
            every loss term averages over them.
        option_cost: c ≥ 0 nats charged to the REINFORCE return per option start (a geometric
            prior on option durations, ``log p(b_t = 1) − log p(b_t = 0) = −c``, on top of η's
            learned one): η adapts to whatever q does, so without it an extra option costs only
            what the z it carries is worth. 0 (default) is the paper's objective.
        detach_high_level: η only behaviour-clones q's samples: its inputs are detached and its
            likelihood is no part of q's return (the authors' code); ``False`` is the paper's eq. 3.
        autocast_dtype: e.g. ``torch.bfloat16``: run the LSTMs under ``torch.autocast`` (heads,
            log-probs and parameters stay float32). About 2-3x faster on CPUs with AMX/AVX512-BF16
            and on GPUs; ``None`` (default) is full float32.

    Sampling: ``deterministic_sampling_mode`` is RANDOM — the loss always samples ζ from q
    (ε exploration as set on q, ``q.epsilon``).
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the loss itself owns (``.set_keys(name=key)``); everything else — the
        observation, the demonstrated action (π's ``action_key``), q's samples and their
        log-probs — is read from the modules, as torchrl's ``DDPGLoss`` reads its actor's keys.

        Attributes:
            mask: valid steps, [B, T] bool. Defaults to q's mask key (``("collector", "mask")``).
            prev_action, prev_b, prev_z, option_steps: the shifted inputs the loss writes for π
                and η (:class:`~tvirl.modules.PreviousStepInputs`). Default to π's and η's in_keys;
                a key the modules do not read is refused when it is set.
        """

        mask: NestedKey = K.MASK
        prev_action: NestedKey = K.PREV_ACTION
        prev_b: NestedKey = K.PREV_B
        prev_z: NestedKey = K.PREV_Z
        option_steps: NestedKey = K.OPTION_STEPS

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM
    out_keys = [
        "loss_low_level",
        "loss_high_level",
        "loss_kl",
        "loss_reinforce",
        "mean_option_length",
        "termination_rate",
        "log_prob_low_level",
        "log_prob_high_level",
        "log_prob_variational",
        "objective",
        "baseline",
        "advantage_std",
    ]

    def __init__(
        self,
        variational: VariationalNetwork,
        low_level: LowLevelPolicy,
        high_level: HighLevelPolicy,
        *,
        kl_weight: float = 0.01,
        option_weight: float = 1.0,
        baseline: str = "running",
        baseline_decay: float = 0.9,
        normalize_advantage: bool = False,
        credit: str = "trajectory",
        num_samples: int = 1,
        option_cost: float = 0.0,
        detach_high_level: bool = False,
        autocast_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.detach_high_level = bool(detach_high_level)
        if option_cost < 0:
            raise ValueError(f"option_cost must be >= 0, got {option_cost}")
        self.option_cost = float(option_cost)
        if credit not in ("trajectory", "reward_to_go", "immediate"):
            raise ValueError(f"credit must be 'trajectory', 'reward_to_go' or 'immediate', got {credit!r}")
        self.credit = credit
        self.autocast_dtype = autocast_dtype
        self.variational, self.low_level, self.high_level = variational, low_level, high_level
        self.kl_weight, self.option_weight = float(kl_weight), float(option_weight)
        self.normalize_advantage = normalize_advantage
        if num_samples < 1 or (baseline == "leave_one_out") != (num_samples > 1):
            raise ValueError(
                f"baseline='leave_one_out' needs num_samples > 1 and is the only baseline for it; "
                f"got baseline={baseline!r}, num_samples={num_samples}"
            )
        self.num_samples = int(num_samples)
        if baseline == "leave_one_out":
            self.baseline = LeaveOneOutBaseline(num_samples)
        elif baseline == "running":
            self.baseline = RunningBaseline(baseline_decay)
        elif baseline == "learned":
            self.baseline = LearnedBaseline(variational.encoder.hidden_size * 2)
            self.out_keys = [*self.out_keys, "loss_baseline"]
        else:
            raise ValueError(f"baseline must be 'running', 'learned' or 'leave_one_out', got {baseline!r}")
        check_module_keys("TVILoss", variational, low_level, high_level)
        self._adopt_module_keys(mask=variational.encoder.mask_key or K.MASK)

    def _module_inputs(self) -> dict[str, tuple[str, NestedKey]]:
        """The shifted inputs the loss writes, and the π/η keys that read them."""
        pi, eta = self.low_level, self.high_level
        return {
            "prev_action": ("low_level.prev_action_key", pi.prev_action_key),
            "prev_b": ("high_level.prev_b_key", eta.prev_b_key),
            "prev_z": ("high_level.prev_z_key", eta.prev_z_key),
            "option_steps": ("high_level.option_steps_key", eta.option_steps_key),
        }

    def _rebuild(self) -> None:
        k, q = self.tensor_keys, self.variational
        self._previous = PreviousStepInputs(
            self.low_level.action_key, q.option_b_key, q.option_z_key, k.prev_action, k.prev_b, k.prev_z,
            k.option_steps,
        )

    @property
    def in_keys(self) -> list:
        """Batch keys the loss needs (observation, action, mask, task/context if η uses them)."""
        k = self.tensor_keys
        hidden = [*self.low_level.core.hidden_keys, *self.high_level.core.hidden_keys]
        produced = [*self._previous.out_keys, *hidden]
        keys = external_in_keys([self.variational, self.low_level, self.high_level], produced)
        extra = [key for key in (self.low_level.action_key, k.mask) if key not in keys]
        return keys + extra

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Sample ζ ~ q on the ``[B, T]`` batch, score it under π and η; return the losses."""
        k, q = self.tensor_keys, self.variational
        td = tensordict.copy()
        mask = td.get(k.mask, None)
        if mask is None:
            mask = torch.ones(td.shape, dtype=torch.bool, device=td.device)
        if self.num_samples > 1:  # K segmentations of every trajectory, stacked along the batch
            td = torch.cat([td] * self.num_samples, 0)
            mask = mask.repeat(self.num_samples, 1)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            set_recurrent_mode(True),
            _autocast(td.device, self.autocast_dtype),
        ):
            td = self.variational(td)
            td = self._previous(td)
            lp_pi = self.low_level.get_dist(td).log_prob(td.get(self.low_level.action_key))
            lp_eta_b, lp_eta_z = self.high_level.log_probs(td.detach() if self.detach_high_level else td)
        lp_q_b, lp_q_z = (td.get(m.log_prob_key) for m in q.probabilistic_modules)
        lp_eta = lp_eta_b + lp_eta_z
        n = mask.sum().clamp(min=1)
        w, beta = self.option_weight, self.kl_weight

        loss_low_level = -masked_mean(lp_pi, mask)
        loss_high_level = -w * masked_sum(lp_eta, mask) / n
        loss_kl = beta * masked_sum(lp_q_z + lp_q_b.detach(), mask) / n

        # detach_high_level: η is only behaviour-cloned on q's samples, its likelihood is no reward for q
        step_value = lp_pi + (0.0 if self.detach_high_level else w) * lp_eta - beta * (lp_q_b + lp_q_z)
        if self.option_cost:
            step_value = step_value - self.option_cost * td.get(q.option_b_key).float()
        step_return = torch.where(mask, step_value.detach(), 0.0)
        returns, lengths = step_return.sum(-1), mask.sum(-1)
        out = {}
        if isinstance(self.baseline, LeaveOneOutBaseline):
            per_step_baseline = returns.new_zeros(())  # reported as 0; the baseline is per sample
        elif isinstance(self.baseline, LearnedBaseline):
            predicted = self.baseline(td.get(self.variational.encoder.out_keys[0]), mask)
            per_step_baseline = predicted.detach().unsqueeze(-1)
            out["loss_baseline"] = (predicted - returns / lengths.clamp(min=1)).pow(2).mean()
        else:
            per_step_baseline = self.baseline(returns.sum(), lengths.sum())
        if self.credit == "reward_to_go":
            to_go = step_return.flip(-1).cumsum(-1).flip(-1)
            remaining = mask.flip(-1).cumsum(-1).flip(-1)
        elif self.credit == "immediate":  # b_t scored by its own step's value alone (biased)
            to_go, remaining = step_return, mask.to(step_return.dtype)
        else:
            to_go, remaining = returns.unsqueeze(-1).expand_as(step_return), lengths.unsqueeze(-1)
        if isinstance(self.baseline, LeaveOneOutBaseline):
            baseline = self.baseline(to_go.expand_as(step_return))
        else:
            baseline = per_step_baseline * remaining
        advantage = torch.where(mask, to_go - baseline, 0.0)
        if self.normalize_advantage and n > 1:
            advantage = advantage / advantage[mask].std().clamp(min=1e-6)
        loss_reinforce = reinforce_loss(torch.where(mask, lp_q_b, 0.0), advantage, n)

        b = td.get(q.option_b_key).bool() & mask
        starts = b.sum().clamp(min=1)
        out.update(
            loss_low_level=loss_low_level,
            loss_high_level=loss_high_level,
            loss_kl=loss_kl,
            loss_reinforce=loss_reinforce,
            mean_option_length=(n / starts).detach().float(),
            termination_rate=(starts / n).detach().float(),
            log_prob_low_level=(-loss_low_level).detach(),
            log_prob_high_level=masked_mean(lp_eta, mask).detach(),
            log_prob_variational=masked_mean(lp_q_b + lp_q_z, mask).detach(),
            objective=(returns.sum() / n).detach(),
            baseline=(per_step_baseline * lengths.unsqueeze(-1)).sum().div(n).detach(),
            advantage_std=advantage.detach()[mask].std() if n > 1 else advantage.detach().abs().sum(),
        )
        return TensorDict(out, batch_size=[])
