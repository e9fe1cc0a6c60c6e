"""q(ζ | τ): the variational network over whole trajectories (bidirectional LSTM)."""

from __future__ import annotations

from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, TensorDictModule
from tensordict.utils import NestedKey

from tvirl.modules import keys as K
from tvirl.modules._common import OptionNetwork
from tvirl.modules.distributions import OptionNormal, OptionTermination
from tvirl.modules.options import OptionLengths
from tvirl.modules.recurrent import BidirectionalEncoder, SplitHead


class VariationalNetwork(OptionNetwork):
    """q(b, z | s, a): a mask-exact bidirectional LSTM over ``concat(s_t, a_t)``, a fused head
    (termination logit, z loc, z scale) and two probabilistic modules.

    Reads ``observation_key``, ``action_key`` and ``mask_key`` of a ``[B, T]`` tensordict.
    Writes ``(<ns>, "features")``, ``(<ns>, "b_logits")``, ``(<ns>, "z_loc")``,
    ``(<ns>, "z_scale")`` (``ns`` = ``namespace``, default ``"q"``), then the samples
    ``option_b_key`` (bool, b_0 = 1, option-length bounds enforced) and ``option_z_key``
    (z held within options: an option's z is q's z distribution at its first step) with their
    per-step log-probs ``<key>_log_prob`` (b: free steps only; z: option starts only).

    Interaction modes (``torchrl.envs.utils.set_exploration_type``): RANDOM samples b with
    ε-greedy exploration and z by ``rsample`` (reparameterised) with ε-scaled noise;
    DETERMINISTIC gives greedy b (free steps: p > 0.5) and mean z — what evaluation uses.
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
        epsilon: float = 0.0,
        observation_key: NestedKey = K.OBSERVATION,
        action_key: NestedKey = K.ACTION,
        mask_key: NestedKey | None = K.MASK,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
        namespace: str = "q",
    ) -> None:
        ns = namespace
        encoder = BidirectionalEncoder(
            [observation_key, action_key],
            state_dim + action_dim,
            (ns, "features"),
            hidden_size=hidden_size,
            num_layers=num_layers,
            mask_key=mask_key,
        )
        head = TensorDictModule(
            SplitHead(2 * hidden_size, [("logit", 1), ("loc", z_dim), ("scale", z_dim)], min_scale),
            in_keys=[(ns, "features")],
            out_keys=[(ns, "b_logits"), (ns, "z_loc"), (ns, "z_scale")],
        )
        b = ProbabilisticTensorDictModule(
            in_keys={"logits": (ns, "b_logits")},
            out_keys=[option_b_key],
            distribution_class=OptionTermination,
            distribution_kwargs={
                "min_length": option_lengths.min, "max_length": option_lengths.max, "epsilon": epsilon
            },
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        z = ProbabilisticTensorDictModule(
            in_keys={"loc": (ns, "z_loc"), "scale": (ns, "z_scale"), "start": option_b_key},
            out_keys=[option_z_key],
            distribution_class=OptionNormal,
            distribution_kwargs={"epsilon": epsilon},
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        super().__init__(encoder, head, b, z)
        self.z_dim, self.option_lengths = z_dim, option_lengths
        self.option_b_key, self.option_z_key = option_b_key, option_z_key
        self.z_loc_key, self.z_scale_key = (ns, "z_loc"), (ns, "z_scale")
        self.b_logits_key = (ns, "b_logits")

    @property
    def encoder(self) -> BidirectionalEncoder:
        return self.module[0]

    @property
    def head(self) -> TensorDictModule:
        return self.module[1]
