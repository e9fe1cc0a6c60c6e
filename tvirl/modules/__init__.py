"""q, π and η as TensorDict modules, the option distributions and the hierarchical policy."""

from __future__ import annotations

import inspect

from tensordict.utils import NestedKey

from tvirl.modules import keys
from tvirl.modules.config import (
    ESTIMATORS,
    SEGMENT_MODELS,
    TVIModelConfig,
    model_config_from_hydra,
    option_lengths_from_data,
)
from tvirl.modules.distributions import ConstrainedBernoulli, DiagonalNormal, OptionNormal, OptionTermination
from tvirl.modules.hierarchical import CarryOptionState, HierarchicalPolicy, PreviousStepInputs, shift_in_time
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.low_level import LowLevelPolicy, open_loop_rollout
from tvirl.modules.options import (
    EpsilonSchedule,
    LinearSchedule,
    OptionLengths,
    WarmupSchedule,
    constrained_starts,
    hold,
    option_index,
    start_positions,
    steps_in_option,
    termination_force,
)
from tvirl.modules.recurrent import BidirectionalEncoder, RecurrentCore, SplitHead
from tvirl.modules.primitives import PrimitiveMixture
from tvirl.modules.segmental import (
    OptionDecoder,
    SegmentalPosterior,
    SegmentDecoder,
    SpanEncoder,
    high_level_rollout,
    make_segmental_modules,
    segment_rollout,
)
from tvirl.modules.variational import VariationalNetwork


def make_tvi_modules(
    config: TVIModelConfig, *, epsilon: float = 0.0, **key_overrides: NestedKey
) -> tuple[VariationalNetwork | SegmentalPosterior, LowLevelPolicy | OptionDecoder, HighLevelPolicy]:
    """Build (q, π, η) from ``config``: q and η share ``config.option_lengths``.

    ``estimator="exact"``: q is the :class:`SegmentalPosterior` and π its option model (a
    :class:`SegmentDecoder` by default, or a :class:`PrimitiveMixture`)
    (see :func:`make_segmental_modules`). ``"reinforce"``: the paper's networks, π's option
    phase (``config.low_level_phase``) divided by the upper length bound.

    ``epsilon`` is q's initial exploration (a training schedule sets it later).
    ``key_overrides`` renames tensordict keys (``observation_key``, ``action_key``,
    ``mask_key``, ``task_key``, ``context_key``, ``prev_action_key``, ``option_b_key``,
    ``option_z_key``, ``prev_b_key``, ``prev_z_key``, ``option_steps_key``): each goes to every
    module whose constructor takes it, so the modules agree and the losses read them from there.
    """
    if not isinstance(config, TVIModelConfig):
        raise TypeError(f"make_tvi_modules takes a TVIModelConfig, got {type(config).__name__}")
    if config.estimator == "exact":
        posterior, eta = make_segmental_modules(config, **key_overrides)
        return posterior, posterior.decoder, eta
    modules = (VariationalNetwork, LowLevelPolicy, HighLevelPolicy)
    accepted = [{name for name in inspect.signature(m).parameters if name.endswith("_key")} for m in modules]
    unknown = set(key_overrides) - set().union(*accepted)
    if unknown:
        raise TypeError(
            f"make_tvi_modules got unknown key arguments {sorted(unknown)}; "
            f"expected some of {sorted(set().union(*accepted))}"
        )
    q_keys, pi_keys, eta_keys = ({k: v for k, v in key_overrides.items() if k in names} for names in accepted)
    c = config
    sizes = dict(hidden_size=c.hidden_size, num_layers=c.num_layers, z_dim=c.z_dim, min_scale=c.min_scale)
    q = VariationalNetwork(
        c.state_dim,
        c.action_dim,
        **sizes,
        option_lengths=c.option_lengths,
        epsilon=epsilon,
        **q_keys,
    )
    pi = LowLevelPolicy(
        c.state_dim,
        c.action_dim,
        **sizes,
        use_prev_action=c.low_level_prev_action,
        memoryless=c.low_level_memoryless,
        use_phase=c.low_level_phase,
        phase_horizon=c.option_lengths.upper,
        action_scale=c.low_level_scale,
        **pi_keys,
    )
    eta = HighLevelPolicy(
        c.state_dim,
        c.action_dim,
        **sizes,
        option_lengths=c.option_lengths,
        context_dim=c.context_dim,
        num_tasks=c.num_tasks,
        task_embedding_dim=c.task_embedding_dim,
        **eta_keys,
    )
    return q, pi, eta


__all__ = [
    "BidirectionalEncoder",
    "CarryOptionState",
    "ConstrainedBernoulli",
    "DiagonalNormal",
    "ESTIMATORS",
    "SEGMENT_MODELS",
    "EpsilonSchedule",
    "HierarchicalPolicy",
    "HighLevelPolicy",
    "LinearSchedule",
    "LowLevelPolicy",
    "OptionLengths",
    "OptionNormal",
    "OptionTermination",
    "PreviousStepInputs",
    "RecurrentCore",
    "OptionDecoder",
    "PrimitiveMixture",
    "SegmentDecoder",
    "SegmentalPosterior",
    "SpanEncoder",
    "SplitHead",
    "TVIModelConfig",
    "VariationalNetwork",
    "WarmupSchedule",
    "constrained_starts",
    "hold",
    "keys",
    "high_level_rollout",
    "make_segmental_modules",
    "make_tvi_modules",
    "model_config_from_hydra",
    "option_lengths_from_data",
    "open_loop_rollout",
    "option_index",
    "segment_rollout",
    "shift_in_time",
    "start_positions",
    "steps_in_option",
    "termination_force",
]
