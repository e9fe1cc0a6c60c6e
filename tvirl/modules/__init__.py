"""q, π and η as TensorDict modules, the option distributions and the hierarchical policy."""

from __future__ import annotations

from tvirl.modules import keys
from tvirl.modules.distributions import ConstrainedBernoulli, DiagonalNormal, OptionNormal, OptionTermination
from tvirl.modules.hierarchical import CarryOptionState, HierarchicalPolicy, PreviousStepInputs, shift_in_time
from tvirl.modules.high_level import HighLevelPolicy
from tvirl.modules.low_level import LowLevelPolicy, open_loop_rollout
from tvirl.modules.options import (
    EpsilonSchedule,
    LinearSchedule,
    WarmupSchedule,
    constrained_starts,
    hold,
    option_index,
    start_positions,
    steps_in_option,
    termination_force,
)
from tvirl.modules.recurrent import BidirectionalEncoder, RecurrentCore, SplitHead
from tvirl.modules.segmental import (
    SegmentalPosterior,
    SegmentDecoder,
    SpanEncoder,
    high_level_rollout,
    make_segmental_modules,
    segment_rollout,
)
from tvirl.modules.variational import VariationalNetwork


def make_tvi_modules(
    state_dim: int,
    action_dim: int,
    *,
    hidden: int = 128,
    layers: int = 8,
    z_dim: int = 64,
    context_dim: int = 0,
    num_tasks: int = 0,
    task_embedding_dim: int = 16,
    min_length: int = 12,
    max_length: int | None = 16,
    epsilon: float = 0.0,
    min_scale: float = 1e-3,
    low_level_prev_action: bool = True,
    low_level_memoryless: bool = False,
    low_level_phase: bool = False,
    low_level_scale: float | None = None,
    **key_overrides,
) -> tuple[VariationalNetwork, LowLevelPolicy, HighLevelPolicy]:
    """Build (q, π, η) with the paper's sizes by default (8-layer LSTMs, 128 units, z of 64).

    ``low_level_prev_action=False`` drops a_{t-1} from π's inputs, ``low_level_memoryless=True``
    its history, ``low_level_phase=True`` adds the option phase (steps since the option began,
    over ``max_length`` or ``2 * min_length``) and ``low_level_scale=σ`` fixes π's action scale
    (see :class:`LowLevelPolicy`).

    ``key_overrides`` renames tensordict keys: ``observation_key``, ``action_key``,
    ``mask_key``, ``task_key``, ``context_key``, ``prev_action_key``, ``option_b_key``,
    ``option_z_key``, ``prev_b_key``, ``prev_z_key``, ``option_steps_key``; each is passed to
    the modules that read or write it.
    """
    known = {
        "observation_key",
        "action_key",
        "mask_key",
        "task_key",
        "context_key",
        "prev_action_key",
        "option_b_key",
        "option_z_key",
        "prev_b_key",
        "prev_z_key",
        "option_steps_key",
    }
    unknown = set(key_overrides) - known
    if unknown:
        raise TypeError(
            f"make_tvi_modules got unknown key arguments {sorted(unknown)}; expected some of {sorted(known)}"
        )

    def pick(*names: str) -> dict:
        return {n: key_overrides[n] for n in names if n in key_overrides}

    sizes = dict(hidden_size=hidden, num_layers=layers, z_dim=z_dim, min_scale=min_scale)
    lengths = dict(min_length=min_length, max_length=max_length)
    q = VariationalNetwork(
        state_dim,
        action_dim,
        **sizes,
        **lengths,
        epsilon=epsilon,
        **pick("observation_key", "action_key", "mask_key", "option_b_key", "option_z_key"),
    )
    pi = LowLevelPolicy(
        state_dim,
        action_dim,
        **sizes,
        use_prev_action=low_level_prev_action,
        memoryless=low_level_memoryless,
        use_phase=low_level_phase,
        phase_horizon=max_length or 2 * min_length,
        action_scale=low_level_scale,
        **pick("observation_key", "action_key", "prev_action_key", "option_z_key", "option_b_key", "option_steps_key"),
    )
    eta = HighLevelPolicy(
        state_dim,
        action_dim,
        **sizes,
        **lengths,
        context_dim=context_dim,
        num_tasks=num_tasks,
        task_embedding_dim=task_embedding_dim,
        **pick(
            "observation_key",
            "prev_action_key",
            "prev_z_key",
            "prev_b_key",
            "option_steps_key",
            "option_b_key",
            "option_z_key",
            "task_key",
            "context_key",
        ),
    )
    return q, pi, eta


def build_tvi_modules(model: dict) -> tuple:
    """(q, π, η) from a stored model config: ``estimator`` (``"exact"``, or ``"reinforce"`` when
    absent, as in checkpoints written before the exact estimator) and the build arguments of
    :func:`make_segmental_modules` or :func:`make_tvi_modules`. For ``exact``, q is the
    :class:`SegmentalPosterior` and π its :class:`SegmentDecoder`."""
    kwargs = {k: v for k, v in model.items() if k != "estimator"}
    estimator = model.get("estimator", "reinforce")
    if estimator == "exact":
        posterior, eta = make_segmental_modules(**kwargs)
        return posterior, posterior.decoder, eta
    if estimator != "reinforce":
        raise ValueError(f"unknown estimator {estimator!r} in the model config (expected 'exact' or 'reinforce')")
    return make_tvi_modules(**kwargs)


__all__ = [
    "BidirectionalEncoder",
    "CarryOptionState",
    "ConstrainedBernoulli",
    "DiagonalNormal",
    "EpsilonSchedule",
    "HierarchicalPolicy",
    "HighLevelPolicy",
    "LinearSchedule",
    "LowLevelPolicy",
    "OptionNormal",
    "OptionTermination",
    "PreviousStepInputs",
    "RecurrentCore",
    "SegmentDecoder",
    "SegmentalPosterior",
    "SpanEncoder",
    "SplitHead",
    "VariationalNetwork",
    "WarmupSchedule",
    "build_tvi_modules",
    "constrained_starts",
    "hold",
    "keys",
    "high_level_rollout",
    "make_segmental_modules",
    "make_tvi_modules",
    "open_loop_rollout",
    "option_index",
    "segment_rollout",
    "shift_in_time",
    "start_positions",
    "steps_in_option",
    "termination_force",
]
