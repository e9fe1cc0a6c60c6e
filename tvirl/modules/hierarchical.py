"""The hierarchical policy of the paper's Alg. 1 for rollouts, and its training-time twin.

At every step η picks (b_t, z_t) — respecting the option-length bounds through the counter —
and π picks a_t given z_t. The recurrence (η's and π's LSTM states, z_{t-1}, b_{t-1}, a_{t-1},
the counter) lives in the tensordict: :class:`CarryOptionState` writes it under ``"next"``
each step and :meth:`HierarchicalPolicy.make_tensordict_primer` registers it with the env, so
``env.append_transform(policy.make_tensordict_primer())`` then ``env.rollout(n, policy)`` or a
torchrl Collector works. On a ``[B, T]`` batch, :class:`PreviousStepInputs` computes the same
inputs by shifting along time, so a recurrent-mode pass reproduces the step-by-step rollout.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer

from tvirl.modules import keys as K
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.low_level import LowLevelPolicy
from tvirl.modules.options import OptionLengths, steps_in_option


def shift_in_time(value: torch.Tensor, time_dim: int) -> torch.Tensor:
    """``out[t] = value[t - 1]``, ``out[0] = 0`` along ``time_dim``."""
    first = torch.zeros_like(value.narrow(time_dim, 0, 1))
    return torch.cat([first, value.narrow(time_dim, 0, value.shape[time_dim] - 1)], time_dim)


class PreviousStepInputs(TensorDictModuleBase):
    """Sequence mode: writes a_{t-1}, b_{t-1}, z_{t-1} and the option counter from a ``[..., T]``
    tensordict holding a_t, b_t (e.g. q's samples) and z_t. ``prev_b_key`` / ``prev_z_key``
    ``None``: not written (π alone reads neither)."""

    def __init__(
        self,
        action_key: NestedKey = K.ACTION,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
        prev_action_key: NestedKey = K.PREV_ACTION,
        prev_b_key: NestedKey | None = K.PREV_B,
        prev_z_key: NestedKey | None = K.PREV_Z,
        option_steps_key: NestedKey = K.OPTION_STEPS,
    ) -> None:
        super().__init__()
        self.in_keys = [action_key, option_b_key, option_z_key]
        self.prev_action_key, self.prev_b_key, self.prev_z_key = prev_action_key, prev_b_key, prev_z_key
        self.option_steps_key = option_steps_key
        self.out_keys = [k for k in (prev_action_key, prev_b_key, prev_z_key, option_steps_key) if k is not None]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        time_dim = tensordict.batch_dims - 1
        action, b, z = (tensordict.get(k) for k in self.in_keys)
        b = b.bool()
        tensordict.set(self.prev_action_key, shift_in_time(action, time_dim))
        if self.prev_b_key is not None:
            tensordict.set(self.prev_b_key, shift_in_time(b, time_dim))
        if self.prev_z_key is not None:
            tensordict.set(self.prev_z_key, shift_in_time(z, time_dim))
        tensordict.set(self.option_steps_key, steps_in_option(b))
        return tensordict


class CarryOptionState(TensorDictModuleBase):
    """Step mode: writes the next step's a_{t-1}, b_{t-1}, z_{t-1} and counter under ``"next"``."""

    def __init__(
        self,
        action_key: NestedKey = K.ACTION,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
        option_steps_key: NestedKey = K.OPTION_STEPS,
        prev_action_key: NestedKey = K.PREV_ACTION,
        prev_b_key: NestedKey = K.PREV_B,
        prev_z_key: NestedKey = K.PREV_Z,
    ) -> None:
        super().__init__()
        self.in_keys = [action_key, option_b_key, option_z_key, option_steps_key]
        self.out_keys = [
            _next(prev_action_key),
            _next(prev_b_key),
            _next(prev_z_key),
            _next(option_steps_key),
        ]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, b, z, steps = (tensordict.get(k) for k in self.in_keys)
        b = b.bool()
        new_steps = torch.where(b, torch.ones_like(steps), steps + 1)
        for key, value in zip(self.out_keys, (action, b, z, new_steps)):
            tensordict.set(key, value)
        return tensordict


def carry_option_state(high_level: HighLevelPolicy, low_level: LowLevelPolicy) -> CarryOptionState:
    """The :class:`CarryOptionState` that matches η's and π's keys."""
    return CarryOptionState(
        action_key=low_level.action_key,
        option_b_key=high_level.option_b_key,
        option_z_key=high_level.option_z_key,
        option_steps_key=high_level.option_steps_key,
        prev_action_key=low_level.prev_action_key,
        prev_b_key=high_level.prev_b_key,
        prev_z_key=high_level.prev_z_key,
    )


def recurrent_state_specs(
    high_level: HighLevelPolicy, low_level: LowLevelPolicy, prev_action: bool = True
) -> dict:
    """Specs of everything a hierarchical rollout carries: η's and π's LSTM states, z_{t-1},
    b_{t-1}, the option counter and (unless the env supplies it) a_{t-1}."""
    specs = {}
    for core in (high_level.core, low_level.core):
        shape = (core.lstm.num_layers, core.lstm.hidden_size)
        specs.update({key: Unbounded(shape=shape) for key in core.hidden_keys})
    if prev_action:
        specs[low_level.prev_action_key] = Unbounded(shape=(low_level.action_dim,))
    specs[high_level.prev_z_key] = Unbounded(shape=(high_level.z_dim,))
    specs[high_level.prev_b_key] = Unbounded(shape=(), dtype=torch.bool)
    specs[high_level.option_steps_key] = Unbounded(shape=(), dtype=torch.int64)
    return specs


class HierarchicalPolicy(TensorDictSequential):
    """η → π [→ ``after_low_level`` …] → carry, for ``env.rollout`` and torchrl collectors (step mode).

    Reads ``observation`` (+ task/context if η uses them) and the carried state; writes
    ``option_b``, ``option_z``, ``action`` (with their log-probs) and the next carried state.
    ``after_low_level`` modules run on π's output before the carry (e.g. a map from π's action to
    an env command); ``prev_action_in_state=False`` leaves a_{t-1} out of the primer, for envs
    that supply it themselves.
    Use ``set_exploration_type(ExplorationType.DETERMINISTIC)`` for greedy b, mean z and mean
    actions. Counter 0 (a fresh primer after reset) forces a new option at the first step.
    """

    def __init__(
        self,
        high_level: HighLevelPolicy,
        low_level: LowLevelPolicy,
        *after_low_level: TensorDictModuleBase,
        prev_action_in_state: bool = True,
    ) -> None:
        carry = carry_option_state(high_level, low_level)
        super().__init__(high_level, low_level, *after_low_level, carry)
        self.prev_action_in_state = prev_action_in_state

    @property
    def high_level(self) -> HighLevelPolicy:
        return self.module[0]

    @property
    def low_level(self) -> LowLevelPolicy:
        return self.module[1]

    @property
    def option_lengths(self) -> OptionLengths:
        """η's option-length bounds (the model config's): what a rollout's options obey."""
        return self.high_level.option_lengths

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """One primer for η's and π's LSTM states and the option state (all reset to 0)."""
        specs = recurrent_state_specs(self.high_level, self.low_level, prev_action=self.prev_action_in_state)
        return TensorDictPrimer(specs, expand_specs=True)


def _next(key: NestedKey) -> tuple:
    return ("next", *(key if isinstance(key, tuple) else (key,)))
