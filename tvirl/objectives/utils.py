"""Estimator pieces shared by the TVI losses: masked means, the REINFORCE term, baselines."""

from __future__ import annotations

import dataclasses
from typing import Iterable

import torch
from tensordict.utils import NestedKey
from torch import Tensor, nn

from tvirl.modules._common import external_in_keys  # noqa: F401  (re-exported for the losses)
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.low_level import LowLevelPolicy
from tvirl.modules.variational import VariationalNetwork


def _autocast(device: torch.device | None, dtype: torch.dtype | None) -> torch.autocast:
    """``torch.autocast`` for ``dtype`` on ``device`` (disabled when ``dtype`` is None)."""
    device_type = torch.device(device).type if device is not None else "cpu"
    return torch.autocast(device_type, dtype=dtype, enabled=dtype is not None)


def check_key_pairs(loss_name: str, pairs: Iterable[tuple[str, NestedKey, str, NestedKey]]) -> None:
    """Raise a KeyError naming both sides when a loss key differs from its module's key.

    ``pairs``: (loss key name, loss key, module attribute, module key).
    """
    for name, loss_key, module_attr, module_key in pairs:
        if loss_key != module_key:
            raise KeyError(
                f"{loss_name} key '{name}' is {loss_key!r} but {module_attr} is {module_key!r}; "
                f"call loss.set_keys({name}={module_key!r}) or build the modules with matching keys"
            )


class WritesModuleInputs:
    """Mixin of a ``LossModule`` that writes some of its modules' inputs (e.g. the shifted
    a_{t-1}, b_{t-1}, z_{t-1}): :meth:`_module_inputs` names them, ``loss key name ->
    (module attribute, the module's key)``. :meth:`_adopt_module_keys` sets those loss keys to
    the modules' keys; ``set_keys`` checks them once (a key the modules do not read is refused
    and the previous keys are kept), then calls :meth:`_rebuild`."""

    def _module_inputs(self) -> dict[str, tuple[str, NestedKey]]:
        raise NotImplementedError

    def _rebuild(self) -> None:
        """Rebuild what depends on the keys (e.g. the ``PreviousStepInputs`` module)."""

    def _adopt_module_keys(self, **own_keys: NestedKey) -> None:
        self.set_keys(**own_keys, **{name: key for name, (_, key) in self._module_inputs().items()})

    def set_keys(self, **kwargs) -> None:
        before = dataclasses.replace(self.tensor_keys)
        try:
            super().set_keys(**kwargs)
        except KeyError:
            self._tensor_keys = before
            raise

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        k = self.tensor_keys
        pairs = [(name, getattr(k, name), attr, key) for name, (attr, key) in self._module_inputs().items()]
        check_key_pairs(type(self).__name__, pairs)
        self._rebuild()


def check_module_keys(
    loss_name: str,
    variational: VariationalNetwork,
    low_level: LowLevelPolicy,
    high_level: HighLevelPolicy | None = None,
) -> None:
    """Raise a KeyError naming both sides when q, π (and η) disagree on a key one writes and
    another reads: q encodes the observation and π's action, η and π read q's samples."""
    q, pi, eta = variational, low_level, high_level
    pairs = [
        ("variational.encoder.input_keys[0]", q.encoder.input_keys[0], "low_level.observation_key", pi.observation_key),
        ("variational.encoder.input_keys[1]", q.encoder.input_keys[1], "low_level.action_key", pi.action_key),
        ("variational.option_z_key", q.option_z_key, "low_level.option_z_key", pi.option_z_key),
    ]
    if eta is not None:
        pairs += [
            ("variational.encoder.input_keys[0]", q.encoder.input_keys[0], "high_level.observation_key",
             eta.observation_key),
            ("variational.option_b_key", q.option_b_key, "high_level.option_b_key", eta.option_b_key),
            ("variational.option_z_key", q.option_z_key, "high_level.option_z_key", eta.option_z_key),
        ]
        if pi.use_phase:
            pairs += [
                ("variational.option_b_key", q.option_b_key, "low_level.option_b_key", pi.option_b_key),
                ("high_level.option_steps_key", eta.option_steps_key, "low_level.option_steps_key",
                 pi.option_steps_key),
            ]
    for left, left_key, right, right_key in pairs:
        if left_key != right_key:
            raise KeyError(f"{loss_name}: {left} is {left_key!r} but {right} is {right_key!r}; build the "
                           "modules with matching keys (make_tvi_modules renames each key in every module)")


def masked_sum(value: Tensor, mask: Tensor, dim: int | None = None) -> Tensor:
    """Sum of ``value`` over valid steps (``mask`` True; trailing dims of ``value`` broadcast),
    all of them or along ``dim``. ``torch.where``, not a product: a NaN or inf in a masked
    step (padding) stays out."""
    mask = mask.reshape(*mask.shape, *[1] * (value.dim() - mask.dim()))
    kept = torch.where(mask, value, torch.zeros_like(value))
    return kept.sum() if dim is None else kept.sum(dim)


def masked_mean(value: Tensor, mask: Tensor, dim: int | None = None) -> Tensor:
    """:func:`masked_sum` divided by the number of valid steps (at least 1): the per-step mean
    every tvirl loss reports."""
    if dim is None:
        count = mask.sum()
    else:  # ``dim`` counts in ``value``'s dims: align the mask first
        count = mask.reshape(*mask.shape, *[1] * (value.dim() - mask.dim())).sum(dim)
    return masked_sum(value, mask, dim) / count.clamp(min=1)


def reinforce_loss(log_prob: Tensor, advantage: Tensor, normaliser: Tensor | float) -> Tensor:
    """Score-function surrogate ``-Σ_i A_i log q(b_i) / normaliser`` (A detached): its gradient
    is the REINFORCE estimate of ∇ E_q[R] (scaled like the rest of the objective)."""
    return -(advantage.detach() * log_prob).sum() / normaliser


class RunningBaseline(nn.Module):
    """Exponential running mean of the per-step return. A trajectory's baseline is that mean
    times its number of valid steps (returns are sums over steps, so they scale with length)."""

    def __init__(self, decay: float = 0.9) -> None:
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"baseline decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def forward(self, total_return: Tensor, num_steps: Tensor) -> Tensor:
        """The per-step baseline from past batches (the first batch initialises it), then
        update the mean with this batch (in training mode)."""
        per_step = total_return.detach() / num_steps.clamp(min=1)
        if not bool(self.initialised):
            self.mean.copy_(per_step)
            self.initialised.fill_(True)
        baseline = self.mean.clone()
        if self.training:
            self.mean.mul_(self.decay).add_((1 - self.decay) * per_step)
        return baseline


class LearnedBaseline(nn.Module):
    """A per-trajectory baseline: an MLP on the mean-pooled (detached) q features predicts the
    per-step return; trained by squared error (``loss_baseline``)."""

    def __init__(self, in_features: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_features, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, features: Tensor, mask: Tensor) -> Tensor:
        """Predicted per-step return of each trajectory (``[B]``) from ``features`` [B, T, F]."""
        return self.net(masked_mean(features.detach(), mask, dim=-2)).squeeze(-1)


class LeaveOneOutBaseline(nn.Module):
    """The leave-one-out (RLOO) baseline of K segmentations sampled for every trajectory.

    Rows are stacked as K copies of the batch (``[K * B, ...]``); a sample's baseline is the mean
    return of the other K − 1 samples of the same trajectory. It is unbiased (independent of the
    sample it scores) and removes what makes one trajectory easier than another, leaving in the
    advantage only what the sampled terminations changed.
    """

    def __init__(self, num_samples: int) -> None:
        super().__init__()
        if num_samples < 2:
            raise ValueError(f"a leave-one-out baseline needs num_samples >= 2, got {num_samples}")
        self.num_samples = num_samples

    def forward(self, returns: Tensor) -> Tensor:
        shaped = returns.reshape(self.num_samples, -1, *returns.shape[1:])
        others = (shaped.sum(0, keepdim=True) - shaped) / (self.num_samples - 1)
        return others.reshape(returns.shape)
