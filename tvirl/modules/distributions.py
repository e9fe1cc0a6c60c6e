"""Distributions of the option variables (b, z) and of actions, usable by
:class:`~tensordict.nn.ProbabilisticTensorDictModule`.

Each has a ``deterministic_sample`` (greedy b, mean z / action), so torchrl's
``set_exploration_type(ExplorationType.DETERMINISTIC)`` gives the greedy interaction mode.

Exploration (ε): a Bernoulli with probability p is explored as the ε-greedy mixture
``(1 - ε) p + ε / 2``, and a Normal with scale σ as ``N(μ, sqrt(σ² + ε²))`` (ε-scaled noise).
Log-probabilities are those of the distribution actually sampled from; ε does not change the
greedy / mean value.

Per-step log-probs of the sequence distributions are the chain-rule factors
``log p(x_t | x_<t)``: their sum over time is the joint log-probability. Forced steps
(option-length constraints) and non-start steps of a held z contribute exactly 0.
"""

from __future__ import annotations

import math

import torch
import torch.distributions as D
import torch.nn.functional as F
from torch import Tensor

from tvirl.modules.options import (
    FREE,
    constrained_starts,
    hold,
    steps_in_option,
    termination_force,
)


def _bernoulli_log_prob(logits: Tensor, value: Tensor, epsilon: float) -> Tensor:
    """log of the ε-mixed Bernoulli probability of ``value`` (stable in logit space)."""
    sign = torch.where(value.bool(), logits, -logits)
    log_p = F.logsigmoid(sign)
    if epsilon > 0:
        log_p = torch.logaddexp(log_p + math.log1p(-epsilon), torch.full_like(log_p, math.log(epsilon / 2)))
    return log_p


def _mixed_probs(logits: Tensor, epsilon: float) -> Tensor:
    return (1 - epsilon) * torch.sigmoid(logits) + epsilon / 2


class ConstrainedBernoulli(D.Distribution):
    """Per-step termination b_t given the counter ``steps`` (η in rollouts and training).

    Forced steps (see :mod:`tvirl.modules.options`) take their forced value with log-prob 0.
    """

    arg_constraints = {}
    support = D.constraints.boolean
    has_rsample = False

    def __init__(
        self,
        logits: Tensor,
        steps: Tensor,
        min_length: int = 1,
        max_length: int | None = None,
        epsilon: float = 0.0,
    ) -> None:
        self.logits, self.epsilon = logits, float(epsilon)
        self.force = termination_force(steps.reshape(logits.shape), min_length, max_length)
        super().__init__(batch_shape=logits.shape, validate_args=False)

    def _apply_force(self, free_value: Tensor) -> Tensor:
        return torch.where(self.force == FREE, free_value, self.force == 1)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        with torch.no_grad():
            probs = _mixed_probs(self.logits, self.epsilon)
            draw = torch.rand(self._extended_shape(sample_shape), device=probs.device) < probs
            return self._apply_force(draw)

    @property
    def deterministic_sample(self) -> Tensor:
        return self._apply_force(self.logits > 0)

    mode = deterministic_sample

    def log_prob(self, value: Tensor) -> Tensor:
        log_p = _bernoulli_log_prob(self.logits, value, self.epsilon)
        return torch.where(self.force == FREE, log_p, torch.zeros_like(log_p))


class OptionTermination(D.Distribution):
    """The whole termination sequence b_{0:T-1} of q, with option-length constraints.

    ``logits`` is ``[..., T]`` (time last). Sampling draws every free decision at once and
    applies the constraints with :func:`~tvirl.modules.options.constrained_starts`;
    ``log_prob`` returns per-step conditional log-probs (free steps only).
    """

    arg_constraints = {}
    support = D.constraints.boolean
    has_rsample = False

    def __init__(
        self,
        logits: Tensor,
        min_length: int = 1,
        max_length: int | None = None,
        epsilon: float = 0.0,
    ) -> None:
        self.logits, self.epsilon = logits, float(epsilon)
        self.min_length, self.max_length = min_length, max_length
        super().__init__(batch_shape=logits.shape, validate_args=False)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        with torch.no_grad():
            probs = _mixed_probs(self.logits, self.epsilon)
            draw = torch.rand(self._extended_shape(sample_shape), device=probs.device) < probs
            return constrained_starts(draw, self.min_length, self.max_length)

    @property
    def deterministic_sample(self) -> Tensor:
        return constrained_starts(self.logits > 0, self.min_length, self.max_length)

    mode = deterministic_sample

    def log_prob(self, value: Tensor) -> Tensor:
        force = termination_force(steps_in_option(value), self.min_length, self.max_length)
        log_p = _bernoulli_log_prob(self.logits, value, self.epsilon)
        return torch.where(force == FREE, log_p, torch.zeros_like(log_p))


class OptionNormal(D.Distribution):
    """Diagonal Normal option z_t, held constant within options (event dim: the last).

    ``start`` (b, ``[..., T]`` or ``[...]``) marks option starts. Without ``previous`` (sequence
    mode, q) a sample draws z at every step and holds the value of each option's first step;
    with ``previous`` (step mode, rollouts) it draws a new z where ``start`` and keeps
    ``previous`` elsewhere. ``log_prob`` counts only start steps (0 elsewhere).
    """

    arg_constraints = {}
    support = D.constraints.real_vector
    has_rsample = True

    def __init__(
        self,
        loc: Tensor,
        scale: Tensor,
        start: Tensor,
        previous: Tensor | None = None,
        epsilon: float = 0.0,
    ) -> None:
        if epsilon > 0:
            scale = torch.sqrt(scale.pow(2) + epsilon**2)
        self.base = D.Normal(loc, scale, validate_args=False)
        self.start = start.reshape(loc.shape[:-1]).bool()
        self.previous = previous
        super().__init__(batch_shape=loc.shape[:-1], event_shape=loc.shape[-1:], validate_args=False)

    def _hold(self, value: Tensor) -> Tensor:
        start = self.start.expand(value.shape[:-1])
        if self.previous is None:
            return hold(value, start)
        return torch.where(start.unsqueeze(-1), value, self.previous)

    def rsample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        return self._hold(self.base.rsample(sample_shape))

    def sample(self, sample_shape: torch.Size = torch.Size()) -> Tensor:
        with torch.no_grad():
            return self.rsample(sample_shape)

    @property
    def deterministic_sample(self) -> Tensor:
        return self._hold(self.base.loc)

    mode = mean = deterministic_sample

    def log_prob(self, value: Tensor) -> Tensor:
        return self.base.log_prob(value).sum(-1) * self.start


class DiagonalNormal(D.Independent):
    """Normal with diagonal covariance over the last dim (actions); deterministic = mean."""

    def __init__(self, loc: Tensor, scale: Tensor) -> None:
        super().__init__(D.Normal(loc, scale, validate_args=False), 1, validate_args=False)

    @property
    def deterministic_sample(self) -> Tensor:
        return self.base_dist.loc
