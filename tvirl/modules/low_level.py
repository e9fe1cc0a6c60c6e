"""π(a_t | s_{≤t}, a_{<t}, z_{≤t}): the low-level policy (causal LSTM, Normal actions)."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, set_recurrent_mode

from tvirl.modules import keys as K
from tvirl.modules.distributions import DiagonalNormal
from tvirl.modules.options import steps_in_option
from tvirl.modules.recurrent import RecurrentCore, SplitHead


class OptionPhase(torch.nn.Module):
    """Steps since the current option began (0 at its first step), divided by ``horizon``:
    ``0`` where b_t = 1, else the counter ``steps_t`` (see :mod:`tvirl.modules.options`)."""

    def __init__(self, horizon: float) -> None:
        super().__init__()
        self.horizon = float(horizon)

    def forward(self, option_b: torch.Tensor, option_steps: torch.Tensor) -> torch.Tensor:
        phase = torch.where(option_b.bool(), torch.zeros_like(option_steps), option_steps)
        return (phase.float() / self.horizon).unsqueeze(-1)


class ConstantScale(torch.nn.Module):
    """A fixed action scale σ (no parameters): π's log-likelihood becomes a scaled squared error."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = float(value)

    def forward(self, loc: torch.Tensor) -> torch.Tensor:
        return torch.full_like(loc, self.value)


class LowLevelPolicy(ProbabilisticActor):
    """π: a causal LSTM over ``concat(s_t, a_{t-1}, z_t)`` and a diagonal Normal action head.

    Reads ``observation_key``, ``prev_action_key`` (a_{t-1}, 0 at t = 0; not read with
    ``use_prev_action=False``, which makes π(a_t | s_{≤t}, z_{≤t}) lean on z rather than on
    the previous action) and ``option_z_key``; ``memoryless=True`` gives π(a_t | s_t, z_t)
    without history (see :class:`~tvirl.modules.recurrent.RecurrentCore`);
    ``use_phase=True`` also feeds the option's phase — steps since the option began, from
    ``option_b_key`` and the counter ``option_steps_key``, divided by ``phase_horizon`` — so
    that an option can be a time-indexed primitive, as a DMP is (with ``memoryless`` the
    segmentation then decides what π can reproduce); ``action_scale=σ`` fixes the Normal's
    scale instead of learning it (a learned scale lets π fit idle dims with a tiny scale and
    give up on the moving ones: its likelihood then barely rewards informative options);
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
        hidden_size: int,
        num_layers: int,
        z_dim: int,
        min_scale: float,
        observation_key: NestedKey = K.OBSERVATION,
        action_key: NestedKey = K.ACTION,
        prev_action_key: NestedKey = K.PREV_ACTION,
        option_z_key: NestedKey = K.OPTION_Z,
        state_keys: tuple[NestedKey, NestedKey] = K.PI_STATE,
        namespace: str = "pi",
        use_prev_action: bool = True,
        memoryless: bool = False,
        use_phase: bool = False,
        phase_horizon: int | None = None,
        action_scale: float | None = None,
        option_b_key: NestedKey = K.OPTION_B,
        option_steps_key: NestedKey = K.OPTION_STEPS,
    ) -> None:
        if use_phase and phase_horizon is None:
            raise ValueError("LowLevelPolicy(use_phase=True) needs phase_horizon (the option-length bound "
                             "the phase is divided by: OptionLengths.upper)")
        ns = namespace
        inputs = [observation_key, prev_action_key, option_z_key] if use_prev_action else [observation_key, option_z_key]
        modules = []
        if use_phase:
            modules.append(
                TensorDictModule(OptionPhase(phase_horizon), [option_b_key, option_steps_key], [(ns, "phase")])
            )
            inputs.append((ns, "phase"))
        core = RecurrentCore(
            inputs,
            state_dim + (action_dim if use_prev_action else 0) + z_dim + int(use_phase),
            (ns, "features"),
            state_keys,
            hidden_size=hidden_size,
            num_layers=num_layers,
            memoryless=memoryless,
        )
        if action_scale is None:
            heads = [
                TensorDictModule(
                    SplitHead(hidden_size, [("loc", action_dim), ("scale", action_dim)], min_scale),
                    in_keys=[(ns, "features")],
                    out_keys=[(ns, "loc"), (ns, "scale")],
                )
            ]
        else:
            heads = [
                TensorDictModule(
                    SplitHead(hidden_size, [("loc", action_dim)], min_scale), [(ns, "features")], [(ns, "loc")]
                ),
                TensorDictModule(ConstantScale(action_scale), [(ns, "loc")], [(ns, "scale")]),
            ]
        super().__init__(
            TensorDictSequential(*modules, core, *heads),
            in_keys={"loc": (ns, "loc"), "scale": (ns, "scale")},
            out_keys=[action_key],
            distribution_class=DiagonalNormal,
            return_log_prob=True,
            default_interaction_type=InteractionType.DETERMINISTIC,
        )
        self.action_key, self.prev_action_key = action_key, prev_action_key
        self.observation_key, self.option_z_key = observation_key, option_z_key
        self.option_b_key, self.option_steps_key = option_b_key, option_steps_key
        self.loc_key = (ns, "loc")
        self.action_dim, self.z_dim = action_dim, z_dim
        self.use_phase, self.phase_horizon = use_phase, phase_horizon

    @property
    def core(self) -> RecurrentCore:
        return next(m for m in self.module[0] if isinstance(m, RecurrentCore))

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer for π's LSTM state (the hierarchical policy adds a_{t-1} and z)."""
        return self.core.make_tensordict_primer()


def open_loop_rollout(
    policy: LowLevelPolicy,
    initial_observation: torch.Tensor,
    option_z: torch.Tensor,
    transition: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    option_b: torch.Tensor | None = None,
) -> TensorDict:
    """Roll π out open-loop from s_0 with given options z_{0:T-1} (``[B, T, Z]``), in O(T).

    ``option_b`` (``[B, T]`` bool, the option starts) is needed when π reads the option phase.

    a_t is π's mean action (DETERMINISTIC) and ``s_{t+1} = transition(s_t, a_t)`` (default
    ``s_t + a_t``, i.e. state-difference actions); π's LSTM state is carried one step at a
    time (never re-running the prefix). Returns a ``[B, T]`` TensorDict with the policy's
    observation and action keys (s_t and a_t).
    """
    transition = transition if transition is not None else torch.add
    B, T = option_z.shape[:2]
    if policy.use_phase:
        if option_b is None:
            raise ValueError("open_loop_rollout: this π reads the option phase; pass option_b (the option starts)")
        option_b = option_b.bool()
        option_steps = steps_in_option(option_b)
    obs_key, z_key = policy.observation_key, policy.option_z_key
    hidden_keys = policy.core.hidden_keys
    state = TensorDict(
        {
            obs_key: initial_observation,
            policy.prev_action_key: initial_observation.new_zeros(B, policy.action_dim),
        },
        batch_size=[B],
    )
    observations, actions = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(False), torch.no_grad():
        for t in range(T):
            state.set(z_key, option_z[:, t])
            if policy.use_phase:
                state.set(policy.option_b_key, option_b[:, t])
                state.set(policy.option_steps_key, option_steps[:, t])
            policy(state)
            obs, action = state.get(obs_key), state.get(policy.action_key)
            observations.append(obs)
            actions.append(action)
            carried = {key: state.get(("next", *_as_tuple(key))) for key in hidden_keys}
            state = TensorDict(
                {obs_key: transition(obs, action), policy.prev_action_key: action, **carried}, batch_size=[B]
            )
    return TensorDict(
        {obs_key: torch.stack(observations, 1), policy.action_key: torch.stack(actions, 1)}, batch_size=[B, T]
    )


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
