"""Shared recurrent building blocks: a causal LSTM for π/η and a bidirectional, mask-exact LSTM
for q, both TensorDict modules over the concatenation of several keys, and a fused linear head.

Why not torchrl's :class:`~torchrl.modules.LSTMModule`: it takes a single input key, needs
``is_init`` in training batches, writes ``[B, T, layers, hidden]`` placeholder states in
recurrent mode and has no mask (right padding leaks into a bidirectional pass). These modules
follow its conventions instead: ``torchrl.modules.set_recurrent_mode(True)`` selects the
whole-sequence path (time = last batch dim), otherwise one step is run, reading the LSTM state
from the tensordict and writing the new one under ``"next"``; ``make_tensordict_primer()``
registers the state with the environment, and ``is_init`` (when present) resets it.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from tvirl.data.contract import MASK


def concat_inputs(tensordict: TensorDictBase, keys: Sequence[NestedKey]) -> torch.Tensor:
    """Concatenate entries along the feature dim; entries without one (b, counters) become
    one float feature."""
    parts = []
    for key in keys:
        value = tensordict.get(key)
        if value.dim() == tensordict.batch_dims:
            value = value.unsqueeze(-1)
        parts.append(value.to(torch.get_default_dtype()) if not value.is_floating_point() else value)
    return torch.cat(parts, -1)


def _lengths(tensordict: TensorDictBase, mask_key: NestedKey | None) -> torch.Tensor | None:
    if mask_key is None or mask_key not in tensordict.keys(True):
        return None
    mask = tensordict.get(mask_key)
    if not bool(mask[..., 0].all()):
        raise ValueError(f"'{mask_key}': the first step of every row must be valid (True)")
    lengths = mask.sum(-1)
    if not torch.equal(mask, torch.arange(mask.shape[-1], device=mask.device) < lengths.unsqueeze(-1)):
        raise ValueError(f"'{mask_key}': padding must be at the end of each row (valid steps first)")
    return lengths


def reverse_valid(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Reverse each row of ``[B, T, D]`` within its first ``lengths[b]`` steps (padding stays at
    the end). An involution: applying it twice gives ``x`` back."""
    t = torch.arange(x.shape[1], device=x.device)
    lengths = lengths.to(x.device).unsqueeze(-1)
    index = torch.where(t < lengths, lengths - 1 - t, t)
    return x.gather(1, index.unsqueeze(-1).expand_as(x))


class RecurrentCore(TensorDictModuleBase):
    """Causal multi-layer LSTM over ``concat(in_keys)`` writing ``out_key`` features.

    Step mode reads/writes the state at ``hidden_keys`` (``[..., layers, hidden]``; absent or
    ``is_init`` → zeros) and writes the new state at ``("next", key)``. Recurrent mode runs whole
    ``[B, T]`` sequences, each row from the state stored at its first step (absent → zeros: a
    demonstration starts a trajectory; present → a slice of a recorded rollout continues from the
    state it was acted from); rows must not cross an episode start (``is_init`` after step 0).
    Right padding cannot reach valid steps of a causal LSTM, so no mask is needed (and padded
    runs use oneDNN, which is several times faster on CPU than packed sequences).
    ``memoryless=True`` starts every step from a zero state (a feed-forward network of the same
    shape: no history reaches the output).
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey],
        input_size: int,
        out_key: NestedKey,
        hidden_keys: tuple[NestedKey, NestedKey],
        *,
        hidden_size: int,
        num_layers: int,
        memoryless: bool = False,
    ) -> None:
        super().__init__()
        self.memoryless = memoryless
        self.input_keys = list(in_keys)
        self.hidden_keys = tuple(hidden_keys)
        self.in_keys = [*self.input_keys, *self.hidden_keys, "is_init"]
        self.out_keys = [out_key, *(("next", *_tuple(k)) for k in self.hidden_keys)]
        self.lstm = nn.LSTM(input_size, hidden_size, num_layers, batch_first=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = concat_inputs(tensordict, self.input_keys)
        if recurrent_mode():
            if self.memoryless:
                y = self.lstm(x.reshape(-1, 1, x.shape[-1]))[0]
            else:
                y = self.lstm(x.reshape(-1, *x.shape[-2:]), self._initial_state(tensordict, x))[0]
            tensordict.set(self.out_keys[0], y.reshape(*x.shape[:-1], y.shape[-1]))
            return tensordict
        lead = x.shape[:-1]
        h, c = self._state(tensordict, lead, x)
        y, (h, c) = self.lstm(x.reshape(-1, 1, x.shape[-1]), (h, c))
        tensordict.set(self.out_keys[0], y.reshape(*lead, -1))
        shape = (self.lstm.num_layers, self.lstm.hidden_size)
        for key, value in zip(self.out_keys[1:], (h, c)):
            tensordict.set(key, value.transpose(0, 1).reshape(*lead, *shape))
        return tensordict

    def _initial_state(self, tensordict: TensorDictBase, x: torch.Tensor) -> tuple[torch.Tensor, ...] | None:
        """Recurrent mode: the stored state at each row's first step (``None``: zeros)."""
        stored = [tensordict.get(key, None) for key in self.hidden_keys]
        if any(value is None for value in stored):
            return None
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            is_init = is_init.reshape(x.shape[:-1])
            if bool(is_init[..., 1:].any()):
                raise ValueError("an episode starts inside a sequence ('is_init' after its first step): "
                                 "sample slices within episodes")
            stored = [value[..., 0, :, :] * ~is_init[..., 0, None, None] for value in stored]
        else:
            stored = [value[..., 0, :, :] for value in stored]
        shape = (self.lstm.num_layers, self.lstm.hidden_size)
        return tuple(value.reshape(-1, *shape).transpose(0, 1).contiguous() for value in stored)

    def _state(self, tensordict: TensorDictBase, lead: torch.Size, x: torch.Tensor):
        shape = (self.lstm.num_layers, self.lstm.hidden_size)
        state = []
        for key in self.hidden_keys:
            value = tensordict.get(key, None)
            if value is None:
                value = x.new_zeros(*lead, *shape)
            state.append(value)
        is_init = tensordict.get("is_init", None)
        if self.memoryless:
            state = [s * 0 for s in state]
        elif is_init is not None:
            keep = ~is_init.reshape(*lead, 1, 1)
            state = [s * keep for s in state]
        return tuple(s.reshape(-1, *shape).transpose(0, 1).contiguous() for s in state)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that registers (and resets to zero) this core's LSTM state in an env."""
        shape = (self.lstm.num_layers, self.lstm.hidden_size)
        return TensorDictPrimer({key: Unbounded(shape=shape) for key in self.hidden_keys}, expand_specs=True)


class BidirectionalEncoder(TensorDictModuleBase):
    """Multi-layer bidirectional LSTM over ``concat(in_keys)`` of ``[B, T]`` sequences, exact under
    right padding: each layer runs a forward LSTM on the padded batch and a backward LSTM on every
    row reversed within its valid length (``mask_key``), and feeds ``concat(fwd, bwd)`` to the next
    layer — the layout of ``nn.LSTM(bidirectional=True)``. Padded (not packed) runs keep CPU
    training on the fast oneDNN path.
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey],
        input_size: int,
        out_key: NestedKey,
        *,
        hidden_size: int,
        num_layers: int,
        mask_key: NestedKey | None = MASK,
    ) -> None:
        super().__init__()
        self.input_keys = list(in_keys)
        self.mask_key = mask_key
        self.in_keys = self.input_keys + ([mask_key] if mask_key is not None else [])
        self.out_keys = [out_key]
        self.hidden_size = hidden_size
        sizes = [input_size] + [2 * hidden_size] * (num_layers - 1)
        self.forward_layers = nn.ModuleList(nn.LSTM(n, hidden_size, batch_first=True) for n in sizes)
        self.backward_layers = nn.ModuleList(nn.LSTM(n, hidden_size, batch_first=True) for n in sizes)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims < 1:
            raise ValueError("BidirectionalEncoder needs a [..., T] tensordict (time = last batch dim)")
        x = concat_inputs(tensordict, self.input_keys)
        lead = x.shape[:-2]
        x = x.reshape(-1, *x.shape[-2:])
        lengths = _lengths(tensordict, self.mask_key)
        lengths = torch.full(x.shape[:1], x.shape[1]) if lengths is None else lengths.reshape(-1)
        for fwd, bwd in zip(self.forward_layers, self.backward_layers):
            back = reverse_valid(bwd(reverse_valid(x, lengths))[0], lengths)
            x = torch.cat([fwd(x)[0], back], -1)
        tensordict.set(self.out_keys[0], x.reshape(*lead, *x.shape[-2:]))
        return tensordict


class SplitHead(nn.Module):
    """One fused linear layer split into parts; ``"logit"`` parts are squeezed to ``[...]``,
    ``"loc"`` parts are returned as is, ``"scale"`` parts go through softplus + ``min_scale``.
    Always computed in float32."""

    def __init__(self, in_features: int, parts: Sequence[tuple[str, int]], min_scale: float) -> None:
        super().__init__()
        self.kinds = [kind for kind, _ in parts]
        self.sizes = [size for _, size in parts]
        self.min_scale = min_scale
        self.linear = nn.Linear(in_features, sum(self.sizes))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # float32 even under a low-precision autocast: these parameterise log-likelihoods
        with torch.autocast(features.device.type, enabled=False):
            raw = self.linear(features.float())
        out = []
        for kind, part in zip(self.kinds, raw.split(self.sizes, -1)):
            if kind == "logit":
                part = part.squeeze(-1)
            elif kind == "scale":
                part = F.softplus(part) + self.min_scale
            out.append(part)
        return tuple(out)


def _tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
