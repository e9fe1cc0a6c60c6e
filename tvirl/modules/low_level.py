"""π(a_t | s_{≤t}, a_{<t}, z_{≤t}): the low-level policy (causal LSTM, Normal actions)."""

from __future__ import annotations

from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.envs import TensorDictPrimer
from torchrl.modules import ProbabilisticActor

from tvirl.modules import keys as K
from tvirl.modules.distributions import DiagonalNormal
from tvirl.modules.recurrent import RecurrentCore, SplitHead


class LowLevelPolicy(ProbabilisticActor):
    """π: a causal LSTM over ``concat(s_t, a_{t-1}, z_t)`` and a diagonal Normal action head.

    Reads ``observation_key``, ``prev_action_key`` (a_{t-1}, 0 at t = 0) and ``option_z_key``;
    writes ``(<ns>, "features")``, ``(<ns>, "loc")``, ``(<ns>, "scale")``, then samples
    ``action_key`` with ``action_log_prob``. Step mode (default) carries the LSTM state in
    ``state_keys`` (written at ``("next", key)``; see :meth:`make_tensordict_primer`);
    under ``torchrl.modules.set_recurrent_mode(True)`` whole ``[B, T]`` sequences are run.
    DETERMINISTIC interaction gives the mean action.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        *,
        hidden_size: int = 128,
        num_layers: int = 8,
        z_dim: int = 64,
        min_scale: float = 1e-3,
        observation_key: NestedKey = K.OBSERVATION,
        action_key: NestedKey = K.ACTION,
        prev_action_key: NestedKey = K.PREV_ACTION,
        option_z_key: NestedKey = K.OPTION_Z,
        state_keys: tuple[NestedKey, NestedKey] = K.PI_STATE,
        namespace: str = "pi",
    ) -> None:
        ns = namespace
        core = RecurrentCore(
            [observation_key, prev_action_key, option_z_key],
            state_dim + action_dim + z_dim,
            (ns, "features"),
            state_keys,
            hidden_size=hidden_size,
            num_layers=num_layers,
        )
        head = TensorDictModule(
            SplitHead(hidden_size, [("loc", action_dim), ("scale", action_dim)], min_scale),
            in_keys=[(ns, "features")],
            out_keys=[(ns, "loc"), (ns, "scale")],
        )
        super().__init__(
            TensorDictSequential(core, head),
            in_keys={"loc": (ns, "loc"), "scale": (ns, "scale")},
            out_keys=[action_key],
            distribution_class=DiagonalNormal,
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        self.action_key, self.prev_action_key = action_key, prev_action_key
        self.loc_key = (ns, "loc")
        self.action_dim, self.z_dim = action_dim, z_dim

    @property
    def core(self) -> RecurrentCore:
        return self.module[0][0]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer for π's LSTM state (the hierarchical policy adds a_{t-1} and z)."""
        return self.core.make_tensordict_primer()
