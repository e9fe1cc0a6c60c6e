"""Shared behaviour of the probabilistic option networks (q, π, η)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey, unravel_key


def external_in_keys(modules: Iterable[TensorDictModuleBase], produced: Iterable[NestedKey] = ()) -> list:
    """Keys the modules read that none of them (nor ``produced``) writes: a loss's ``in_keys``."""
    reads, writes = set(), {unravel_key(k) for k in produced}
    for module in modules:
        for sub in module.modules():
            if isinstance(sub, TensorDictModuleBase):
                reads.update(unravel_key(k) for k in sub.in_keys)
                writes.update(unravel_key(k) for k in sub.out_keys)
    writes.add("is_init")
    return sorted(reads - writes, key=str)


class OptionNetwork(ProbabilisticTensorDictSequential):
    """A :class:`ProbabilisticTensorDictSequential` whose deterministic part computes
    distribution parameters and whose trailing probabilistic modules sample (b, z) or actions.

    Adds the ε exploration knob (forwarded to every distribution that takes ``epsilon``),
    :meth:`params` (run only the deterministic part, e.g. to score given samples) and
    :meth:`log_probs` (per-step log-probs of the values already in the tensordict).
    """

    @property
    def probabilistic_modules(self) -> list[ProbabilisticTensorDictModule]:
        return [m for m in self.module if isinstance(m, ProbabilisticTensorDictModule)]

    @property
    def params_module(self) -> TensorDictSequential:
        """The deterministic part (encoder/LSTM + heads): writes distribution parameters."""
        return TensorDictSequential(
            *[m for m in self.module if not isinstance(m, ProbabilisticTensorDictModule)]
        )

    @property
    def epsilon(self) -> float:
        for m in self.probabilistic_modules:
            if "epsilon" in m.distribution_kwargs:
                return float(m.distribution_kwargs["epsilon"])
        return 0.0

    @epsilon.setter
    def epsilon(self, value: float) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {value}")
        for m in self.probabilistic_modules:
            if "epsilon" in m.distribution_kwargs:
                m.distribution_kwargs["epsilon"] = float(value)

    def log_probs(self, tensordict: TensorDictBase, params: bool = True) -> list:
        """Per-step log-probs of the probabilistic modules' out values already present in
        ``tensordict`` (e.g. q's samples scored by η); ``params=False`` reuses parameters
        already written."""
        if params:
            for m in self.module:
                if not isinstance(m, ProbabilisticTensorDictModule):
                    tensordict = m(tensordict)
        out = []
        for m in self.probabilistic_modules:
            dist = m.get_dist(tensordict)
            out.append(dist.log_prob(tensordict.get(m.out_keys[0])))
        return out


def action_units(unit: Sequence[float] | None, action_dim: int) -> torch.Tensor:
    """The per-dim action units ``[action_dim]`` an option model scores actions in (1: the data's)."""
    if unit is None:
        return torch.ones(action_dim)
    unit = torch.as_tensor(unit, dtype=torch.float32)
    if unit.shape != (action_dim,) or not bool((unit > 0).all()):
        raise ValueError(f"action_unit must hold {action_dim} positive entries, got {unit.tolist()}")
    return unit
