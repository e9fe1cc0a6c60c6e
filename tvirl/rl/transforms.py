"""Env transform giving recurrent policies the realised previous state difference."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform


class PreviousStateDifference(Transform):
    """Writes ``out_key`` = s_t − s_{t−1} of ``in_key`` (0 after a reset).

    π and η were trained with a_{t−1} = s_t − s_{t−1} (the dataset's state-difference actions);
    online the same quantity is the realised change of the (normalised) observation, whatever
    command and exploration noise produced it. Place it after the observation normalisation.
    """

    def __init__(self, in_key: NestedKey = "observation", out_key: NestedKey = "prev_action") -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        next_tensordict.set(out_key, next_tensordict.get(in_key) - tensordict.get(in_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        tensordict_reset.set(out_key, torch.zeros_like(tensordict_reset.get(in_key)))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        spec = observation_spec[in_key]
        observation_spec[out_key] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec
