"""η(b_t, z_t | s_{≤t}, a_{<t}, ζ_{<t}, task): the high-level policy (causal LSTM)."""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import TensorDictPrimer

from tvirl.modules import keys as K
from tvirl.modules._common import OptionNetwork
from tvirl.modules.distributions import ConstrainedBernoulli, OptionNormal
from tvirl.modules.options import OptionLengths
from tvirl.modules.recurrent import RecurrentCore, SplitHead


class OptionAge(nn.Module):
    """Steps the current option has lasted, over ``horizon`` (a float feature)."""

    def __init__(self, horizon: float) -> None:
        super().__init__()
        self.horizon = float(horizon)

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        return (steps.float() / self.horizon).unsqueeze(-1)


class HighLevelPolicy(OptionNetwork):
    """η: a causal LSTM over ``concat(s_t, a_{t-1}, z_{t-1}, b_{t-1}[, task embedding][, context])``
    with a termination head (b_t, option-length bounds from the counter ``option_steps_key``)
    and a Normal head for a new z_t (z_t = z_{t-1} unless b_t = 1).

    Reads ``observation_key``, ``prev_action_key``, ``prev_z_key``, ``prev_b_key``,
    ``option_steps_key`` (also as an input, over the longest option, with
    ``read_option_steps=True``; else only for the length bounds) (and ``task_key`` when ``num_tasks > 0``, ``context_key`` when
    ``context_dim > 0``). Writes ``(<ns>, "features")``, ``(<ns>, "b_logits")``,
    ``(<ns>, "z_loc")``, ``(<ns>, "z_scale")``, then samples ``option_b_key`` and
    ``option_z_key`` with ``<key>_log_prob`` (b: free steps; z: only where b_t = 1).
    LSTM state: ``state_keys`` (step mode), as for :class:`~tvirl.modules.LowLevelPolicy`.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        hidden_size: int,
        num_layers: int,
        z_dim: int,
        option_lengths: OptionLengths,
        min_scale: float,
        context_dim: int = 0,
        num_tasks: int = 0,
        task_embedding_dim: int | None = None,
        epsilon: float = 0.0,
        observation_key: NestedKey = K.OBSERVATION,
        prev_action_key: NestedKey = K.PREV_ACTION,
        prev_z_key: NestedKey = K.PREV_Z,
        prev_b_key: NestedKey = K.PREV_B,
        option_steps_key: NestedKey = K.OPTION_STEPS,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
        task_key: NestedKey = K.TASK,
        context_key: NestedKey = K.CONTEXT,
        state_keys: tuple[NestedKey, NestedKey] = K.ETA_STATE,
        namespace: str = "eta",
        read_option_steps: bool = False,
    ) -> None:
        if num_tasks > 0 and task_embedding_dim is None:
            raise ValueError("HighLevelPolicy: num_tasks > 0 needs task_embedding_dim")
        ns = namespace
        modules = []
        in_keys = [observation_key, prev_action_key, prev_z_key, prev_b_key]
        input_size = state_dim + action_dim + z_dim + 1
        if read_option_steps:  # the current option's age, so that η need not count steps itself
            modules.append(TensorDictModule(OptionAge(option_lengths.upper), [option_steps_key], [(ns, "age")]))
            in_keys.append((ns, "age"))
            input_size += 1
        if num_tasks > 0:
            modules.append(
                TensorDictModule(
                    nn.Embedding(num_tasks, task_embedding_dim),
                    in_keys=[task_key],
                    out_keys=[(ns, "task_embedding")],
                )
            )
            in_keys.append((ns, "task_embedding"))
            input_size += task_embedding_dim
        if context_dim > 0:
            in_keys.append(context_key)
            input_size += context_dim
        core = RecurrentCore(
            in_keys,
            input_size,
            (ns, "features"),
            state_keys,
            hidden_size=hidden_size,
            num_layers=num_layers,
        )
        head = TensorDictModule(
            SplitHead(hidden_size, [("logit", 1), ("loc", z_dim), ("scale", z_dim)], min_scale),
            in_keys=[(ns, "features")],
            out_keys=[(ns, "b_logits"), (ns, "z_loc"), (ns, "z_scale")],
        )
        b = ProbabilisticTensorDictModule(
            in_keys={"logits": (ns, "b_logits"), "steps": option_steps_key},
            out_keys=[option_b_key],
            distribution_class=ConstrainedBernoulli,
            distribution_kwargs={
                "min_length": option_lengths.min, "max_length": option_lengths.max, "epsilon": epsilon
            },
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        z = ProbabilisticTensorDictModule(
            in_keys={
                "loc": (ns, "z_loc"),
                "scale": (ns, "z_scale"),
                "start": option_b_key,
                "previous": prev_z_key,
            },
            out_keys=[option_z_key],
            distribution_class=OptionNormal,
            distribution_kwargs={"epsilon": epsilon},
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        super().__init__(*modules, core, head, b, z)
        self.z_dim, self.option_lengths = z_dim, option_lengths
        self.observation_key, self.option_b_key, self.option_z_key = observation_key, option_b_key, option_z_key
        self.prev_b_key, self.prev_z_key, self.option_steps_key = prev_b_key, prev_z_key, option_steps_key
        self.b_logits_key, self.z_loc_key = (ns, "b_logits"), (ns, "z_loc")

    @property
    def core(self) -> RecurrentCore:
        return next(m for m in self.module if isinstance(m, RecurrentCore))

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer for η's LSTM state (the hierarchical policy adds the option state)."""
        return self.core.make_tensordict_primer()
