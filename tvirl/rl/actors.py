"""Deterministic recurrent actors for DDPG: the flat baseline and the TVI hierarchy (η → π).

Both read the normalised ``observation``, the realised previous state difference
``prev_action`` (see :class:`~tvirl.rl.transforms.PreviousStateDifference`) and, where the
policy has one, the task ``context``; both write a normalised state difference and, through
:class:`~tvirl.rl.normalization.DeltaToCommand`, the env command ``action`` in [-1, 1]. In
step mode (collection, evaluation) the LSTM state is read from the
tensordict and the new one written under ``"next"``, so the replay buffer stores every
transition with the recurrent state it was acted from; under
``torchrl.modules.set_recurrent_mode(True)`` whole ``[B, T]`` sequences run from the state
stored at their first step (slices of rollouts, :class:`~tvirl.rl.SequenceDDPGLoss`) or from
zeros (behaviour cloning on demonstrations).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.modules import HierarchicalPolicy, HighLevelPolicy, LowLevelPolicy
from tvirl.modules import keys as K
from tvirl.modules.recurrent import RecurrentCore
from tvirl.rl.normalization import Affine, DeltaToCommand, JointSpaceMap

FLAT_STATE = (("recurrent_state", "flat_h"), ("recurrent_state", "flat_c"))
FLAT_DELTA = ("flat", "delta")
PI_DELTA = ("pi", "delta")


class FlatActor(TensorDictSequential):
    """A causal LSTM over ``concat(s_t, a_{t-1}[, context])`` and a linear state-difference head.

    The same core as π and η (:class:`~tvirl.modules.recurrent.RecurrentCore`), so flat and
    hierarchical methods share sizes (a :class:`~tvirl.modules.TVIModelConfig`'s). ``prev_action=False`` drops a_{t-1} from the inputs (a
    behaviour-cloned policy that sees its last action learns to copy it: low teacher-forced
    error, drift in closed loop); ``context_keep`` selects the context entries it reads (e.g. the
    object state only: the robot state's joint velocities and accelerations are the same copy
    channel); ``memoryless=True`` runs the same network from a zero state at every step (a
    feed-forward policy of (s_t, context_t), like the Markov expert it clones). Each input is standardised and the head predicts a
    standardised state difference (buffers, identity until :meth:`set_statistics` copies in
    the demonstrations' per-dimension mean and std): the raw inputs span four orders of
    magnitude (state differences ~0.05, cube position ~0.02 m, velocities ~1), and an
    unscaled squared error weights the action dims by their variance.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        joint_map: JointSpaceMap,
        *,
        hidden_size: int,
        num_layers: int,
        context_dim: int = 0,
        context_keep: Sequence[int] | None = None,
        prev_action: bool = True,
        memoryless: bool = False,
        observation_key: NestedKey = K.OBSERVATION,
        prev_action_key: NestedKey = K.PREV_ACTION,
        context_key: NestedKey = K.CONTEXT,
        action_key: NestedKey = K.ACTION,
    ) -> None:
        in_keys = [observation_key] + ([prev_action_key] if prev_action else [])
        in_keys += [context_key] if context_dim else []
        self.context_keep = None if context_keep is None else torch.as_tensor(list(context_keep), dtype=torch.long)
        kept = context_dim if self.context_keep is None else len(self.context_keep)
        dims = [state_dim] + ([action_dim] if prev_action else []) + ([kept] if context_dim else [])
        self_names = ["observation"] + (["action"] if prev_action else []) + (["context"] if context_dim else [])
        scaled = [("flat", f"input{i}") for i in range(len(in_keys))]
        inputs = [TensorDictModule(Affine(d), in_keys=[k], out_keys=[o]) for k, d, o in zip(in_keys, dims, scaled)]
        if context_dim and self.context_keep is not None:
            inputs[-1] = TensorDictModule(nn.Sequential(_Select(self.context_keep), Affine(kept)),
                                          in_keys=[context_key], out_keys=[scaled[-1]])
        core = RecurrentCore(scaled, sum(dims), ("flat", "features"), FLAT_STATE, hidden_size=hidden_size,
                             num_layers=num_layers, memoryless=memoryless)
        head = TensorDictModule(nn.Sequential(nn.Linear(hidden_size, action_dim), Affine(action_dim, inverse=True)),
                                in_keys=[("flat", "features")], out_keys=[FLAT_DELTA])
        super().__init__(*inputs, core, head, DeltaToCommand(joint_map, FLAT_DELTA, action_key))
        self.delta_key, self.action_dim, self.prev_action_key = FLAT_DELTA, action_dim, prev_action_key
        self.input_keys, self._stat_names = in_keys, self_names

    @property
    def core(self) -> RecurrentCore:
        return self.module[len(self.input_keys)]

    def set_statistics(self, stats: dict) -> None:
        """Standardise with ``stats``: ``{"observation" | "context" | "action": (mean, std)}``
        (the demonstrations'; ``prev_action`` uses the action's); missing entries stay identity."""
        for module, name in zip(self.module[: len(self.input_keys)], self._stat_names):
            if name not in stats:
                continue
            mean, std = stats[name]
            if isinstance(module.module, nn.Sequential):  # a selection of the context entries
                keep = module.module[0].index
                module.module[1].set(mean[keep], std[keep])
            else:
                module.module.set(mean, std)
        if "action" in stats:
            self.module[len(self.input_keys) + 1].module[1].set(*stats["action"])

    @property
    def delta_scale(self) -> torch.Tensor:
        """The head's per-dimension output scale (the demonstrations' action std, or 1)."""
        return self.module[len(self.input_keys) + 1].module[1].scale

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return self.core.make_tensordict_primer()


class _Select(nn.Module):
    def __init__(self, index: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("index", index.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.index_select(-1, self.index)


class HierarchicalActor(HierarchicalPolicy):
    """η picks (b_t, z_t), π maps z_t to a state difference, then the env command; the option
    state (b, z, counter) is carried under ``"next"`` as in
    :class:`~tvirl.modules.HierarchicalPolicy` (``prev_action`` comes from the env).

    ``pi`` must write its action at :data:`PI_DELTA` (``make_tvi_modules(action_key=PI_DELTA)``).
    """

    def __init__(self, eta: HighLevelPolicy, pi: LowLevelPolicy, joint_map: JointSpaceMap,
                 action_key: NestedKey = K.ACTION) -> None:
        if pi.action_key != PI_DELTA:
            raise ValueError(f"π must write its action at {PI_DELTA}, not {pi.action_key}")
        super().__init__(eta, pi, DeltaToCommand(joint_map, pi.action_key, action_key), prev_action_in_state=False)
        self.delta_key, self.action_dim = pi.action_key, pi.action_dim


class DeterministicActor(TensorDictModuleBase):
    """Runs ``actor`` under DETERMINISTIC interaction (greedy b, mean z, mean action), so a
    collector's RANDOM mode only switches on the exploration module that follows it."""

    def __init__(self, actor: TensorDictModuleBase) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return self.actor.make_tensordict_primer()
