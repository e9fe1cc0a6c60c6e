"""The exact estimator's hierarchy (η → π) as a step-by-step env actor, closed loop.

The exact TVI model's π (:class:`~tvirl.modules.segmental.SegmentDecoder`, or a
:class:`~tvirl.modules.primitives.PrimitiveMixture`) draws a whole option at once: the state
differences a_{i+k}, k < L, from the option's code z and its start state s_i. Played open loop,
the increments drift (the env never realises exactly the commanded change). The actor here
turns the option into a *planned state path* p_k = s_i + Σ_{j<k} a_{i+j} and, at phase k, sends

    δ_t = (p_{k+1} − p_k) + κ ⊙ (p_k − s_t)

a DMP-like attractor to the plan: κ = 0 is open-loop playback of the increments, κ = 1 commands
the difference between the plan's next state and the *observed* one (tracking), per dimension
(the gripper's own κ: robosuite's gripper driver only uses the command's sign, and a gripper
closed on an object never reaches its planned value). ``reanchor=True`` instead re-draws the
option's increments from the observed state at every step (same z, same phase);
:class:`GripperLatch` commands the gripper by the plan's direction; ``goals``
(:class:`~tvirl.rl.OptionGoals`) move the plan's end, closed loop, to where the demonstrations'
options end in the task context (e.g. the gripper relative to the object); :class:`ForcedReplan` starts
a new option every k steps (η's code for the observed state); :class:`PlannedTermination` ends each
option when the length its code plans is over (a mixture of primitives' code holds its length).

η (:class:`~tvirl.modules.HighLevelPolicy`) runs every step, as it was trained (its LSTM reads
every state, its termination head decides b_t within the option-length bounds); its code z_t
is used only where b_t = 1, and π is evaluated only there: the plan is carried in the
tensordict (``PLAN``) with η's LSTM state and the option state (z_{t−1}, b_{t−1}, counter),
written under ``"next"`` for collectors and replay buffers, as :class:`~tvirl.rl.HierarchicalActor`.
Under ``set_recurrent_mode(True)`` the actor runs over ``[N, T]`` slices from the stored plan of
their first step, so DDPG's actor gradient reaches π's weights and, at option starts, η's z head.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from tvirl.modules import HighLevelPolicy
from tvirl.modules import keys as K
from tvirl.modules.hierarchical import CarryOptionState
from tvirl.modules.options import OptionLengths
from tvirl.modules.segmental import OptionDecoder
from tvirl.rl.actors import PI_DELTA
from tvirl.rl.normalization import ARM_DOF, DeltaToCommand, JointSpaceMap
from tvirl.rl.option_goals import OptionGoals

PLAN = ("option", "plan")  # the current option's planned states p_0 … p_H ([H + 1, D], normalised units)
TRACKING_ERROR = ("option", "tracking_error")  # p_k − s_t: how far the observed state is from the plan
GRIPPER_LATCH = ("option", "gripper")  # the gripper's latched direction (+1 close, −1 open; 0 before the first)
EPISODE_STEPS = ("option", "episode_steps")  # steps since the episode began (the latch ignores the first ones)


class GripperLatch:
    """The gripper commanded by the *direction* of the plan, held until the plan reverses it.

    robosuite's gripper driver moves the fingers at full rate for any nonzero command; a gripper
    closed on an object stops moving, so its planned state change is ~0 and its sign noise would
    open it. So: where the plan's gripper moves faster than ``threshold`` (env gripper units per
    step, over the next ``lookahead`` steps) the command becomes ±1 in that direction, else it keeps
    the last one (open at first); the first ``settle`` steps of an episode are ignored (after a
    reset the driver moves the fingers to the middle whatever the command).
    """

    def __init__(self, joint_map: JointSpaceMap, threshold: float, lookahead: int = 3, settle: int = 5) -> None:
        self.gain = joint_map.gain[ARM_DOF:].clone()       # command per normalised state difference
        self.scale = joint_map.obs_scale[ARM_DOF:].clone()  # env units per normalised unit
        self.threshold, self.lookahead, self.settle = float(threshold), int(lookahead), int(settle)

    def __call__(self, plan: torch.Tensor, k: torch.Tensor, latched: torch.Tensor,
                 episode_steps: torch.Tensor) -> torch.Tensor:
        """The latched direction ``[B, G]`` from the plan ``[B, H + 1, D]`` at phases ``k [B]``."""
        horizon = plan.shape[-2] - 1
        ahead = (k + self.lookahead).clamp_max(horizon)
        rows = torch.arange(plan.shape[0], device=plan.device)
        rate = (plan[rows, ahead, ARM_DOF:] - plan[rows, k, ARM_DOF:]) * self.scale.to(plan)
        rate = rate / (ahead - k).clamp_min(1).unsqueeze(-1)
        moving = (rate.abs() > self.threshold) & (episode_steps >= self.settle).unsqueeze(-1)
        held = torch.where(latched == 0, -torch.ones_like(latched), latched)
        return torch.where(moving, torch.sign(rate), held)


class OptionTracker(TensorDictModuleBase):
    """π of one option, closed loop: the plan drawn at option starts, the attractor command after.

    Reads the observed state, η's ``option_b``/``option_z``, the option counter and the carried
    plan (and, with ``goals``, the task context ``context_key``); writes the state difference
    ``delta_key``, the tracking error and the plan under ``"next"``. ``gain``: κ per state dim (see
    the module doc).
    """

    def __init__(
        self,
        decoder: OptionDecoder,
        gain: torch.Tensor,
        *,
        reanchor: bool = False,
        gripper_latch: GripperLatch | None = None,
        goals: OptionGoals | None = None,
        observation_key: NestedKey = K.OBSERVATION,
        context_key: NestedKey = K.CONTEXT,
        option_b_key: NestedKey = K.OPTION_B,
        option_z_key: NestedKey = K.OPTION_Z,
        option_steps_key: NestedKey = K.OPTION_STEPS,
        plan_key: NestedKey = PLAN,
        delta_key: NestedKey = PI_DELTA,
    ) -> None:
        super().__init__()
        self.decoder, self.reanchor, self.gripper_latch, self.goals = decoder, bool(reanchor), gripper_latch, goals
        self.register_buffer("gain", torch.as_tensor(gain, dtype=torch.get_default_dtype()).clone())
        self.in_keys = [observation_key, option_b_key, option_z_key, option_steps_key, plan_key]
        self.out_keys = [delta_key, TRACKING_ERROR, ("next", *_tuple(plan_key))]
        self.observation_key, self.option_b_key, self.option_z_key = observation_key, option_b_key, option_z_key
        self.option_steps_key, self.plan_key, self.delta_key = option_steps_key, plan_key, delta_key
        if gripper_latch is not None:
            self.in_keys += [GRIPPER_LATCH, EPISODE_STEPS]
            self.out_keys += [("next", *GRIPPER_LATCH), ("next", *EPISODE_STEPS)]
        self.context_key = context_key
        if goals is not None:
            self.in_keys.append(context_key)

    @property
    def horizon(self) -> int:
        return self.decoder.horizon

    def plan(self, z: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Planned states ``[..., H + 1, D]`` of options with codes z from states ``start``."""
        increments = self.decoder(z, start)
        return torch.cat([start.unsqueeze(-2), start.unsqueeze(-2) + increments.cumsum(-2)], -2)

    def step(self, state: torch.Tensor, start: torch.Tensor, z: torch.Tensor, steps: torch.Tensor,
             plan: torch.Tensor, latched: torch.Tensor | None = None, episode_steps: torch.Tensor | None = None,
             context: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """One step on ``[B]`` rows: (δ_t, p_k − s_t, the plan now in force[, the gripper latch]); with
        ``goals``, the plan followed is the carried one with its end moved by the goals' correction,
        ramped in over the option's phase (the carried plan itself is not changed)."""
        if bool(start.any()):
            rows = start.nonzero().squeeze(-1)
            fresh = plan.clone()
            fresh[rows] = self.plan(z[rows], state[rows]).to(plan.dtype)
            plan = fresh
        # phase k; past the plan's end (k >= H) it holds its last state
        k = torch.where(start, torch.zeros_like(steps), steps).clamp(0, self.horizon).long()
        index = k.view(-1, 1, 1).expand(-1, 1, plan.shape[-1])
        here = plan.gather(-2, index).squeeze(-2)
        ahead = plan.gather(-2, (index + 1).clamp_max(self.horizon)).squeeze(-2)
        if self.goals is not None:
            moving = (plan[:, 1:] != plan[:, :-1]).any(-1)              # the plan holds its end after its length
            length = (moving * torch.arange(1, self.horizon + 1, device=plan.device)).amax(-1).clamp_min(1)
            shift = self.goals.correction(plan[:, 0], state, context, plan[:, -1])
            ramp = lambda j: (j.clamp_max(length) / length).to(plan.dtype).unsqueeze(-1)  # noqa: E731
            here, ahead = here + ramp(k) * shift, ahead + ramp(k + 1) * shift
        increment = ahead - here
        if self.reanchor:  # the same option's increment at phase k, redrawn from the observed state
            redrawn = self.decoder(z, state)
            increment = redrawn.gather(-2, index.clamp_max(self.horizon - 1)).squeeze(-2)
        error = here - state
        delta = increment + self.gain * error
        if self.gripper_latch is None:
            return delta, error, plan
        latch = self.gripper_latch
        direction = latch(plan, k, latched, episode_steps)
        delta = torch.cat([delta[..., :ARM_DOF], direction / latch.gain.to(delta)], -1)
        return delta, error, plan, direction

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, start, z, steps = (tensordict.get(k) for k in self.in_keys[:4])
        start = start.bool().reshape(steps.shape)
        plan = tensordict.get(self.plan_key, None)
        if plan is None:
            plan = state.new_zeros(*state.shape[:-1], self.horizon + 1, state.shape[-1])
        inputs = [state, start, z, steps, plan]
        if self.gripper_latch is not None:
            latched = tensordict.get(GRIPPER_LATCH, None)
            episode_steps = tensordict.get(EPISODE_STEPS, None)
            inputs += [state.new_zeros(*state.shape[:-1], state.shape[-1] - ARM_DOF) if latched is None else latched,
                       torch.zeros_like(steps) if episode_steps is None else episode_steps.reshape(steps.shape)]
        context = tensordict.get(self.context_key) if self.goals is not None else None
        carried = {4} | ({5} if self.gripper_latch is not None else set())  # plan, latch: carried within a slice
        if recurrent_mode():  # [N, T]: from the plan (and latch) stored at each slice's first step
            lead = state.shape[:-2]
            flat = [x.reshape(-1, *x.shape[len(lead):]) for x in inputs]
            flat_context = None if context is None else context.reshape(-1, *context.shape[len(lead):])
            current = {i: flat[i][:, 0] for i in carried}
            outs = []
            for t in range(flat[0].shape[1]):
                step = [current[i] if i in carried else x[:, t] for i, x in enumerate(flat)]
                out = self.step(*step, context=None if flat_context is None else flat_context[:, t])
                current[4] = out[2]
                if 5 in carried:
                    current[5] = out[3]
                outs.append(out)
            outs = [torch.stack(v, 1) for v in zip(*outs)]
            outs = [v.reshape(*lead, *v.shape[1:]) for v in outs]
        else:
            lead = state.shape[:-1]
            flat = [x.reshape(-1, *x.shape[len(lead):]) for x in inputs]
            flat_context = None if context is None else context.reshape(-1, context.shape[-1])
            outs = [v.reshape(*lead, *v.shape[1:]) for v in self.step(*flat, context=flat_context)]
        tensordict.set(self.delta_key, outs[0])
        tensordict.set(TRACKING_ERROR, outs[1])
        tensordict.set(self.out_keys[2], outs[2])
        if self.gripper_latch is not None:
            tensordict.set(self.out_keys[3], outs[3])
            tensordict.set(self.out_keys[4], inputs[6] + 1)
        return tensordict


class ForcedReplan(TensorDictModuleBase):
    """Starts a new option wherever the current one has lasted ``every`` steps: b_t = 1 and z_t = η's
    mean code for the observed state (``z_loc``), whatever η's termination head chose. Shorter options
    re-plan from the observed state and context more often (feedback through η)."""

    def __init__(self, eta: HighLevelPolicy, every: int) -> None:
        super().__init__()
        if every < 1:
            raise ValueError(f"replan_every must be >= 1, got {every}")
        self.every = int(every)
        self.in_keys = [eta.option_b_key, eta.option_z_key, eta.z_loc_key, eta.option_steps_key]
        self.out_keys = [eta.option_b_key, eta.option_z_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, z, loc, steps = (tensordict.get(k) for k in self.in_keys)
        forced = steps.reshape(b.shape) >= self.every
        tensordict.set(self.out_keys[0], b.bool() | forced)
        tensordict.set(self.out_keys[1], torch.where(forced.unsqueeze(-1), loc, z))
        return tensordict


class PlannedTermination(TensorDictModuleBase):
    """b_t from the current option's own planned length, not η's termination head: a new option
    (η's mean code for the observed state) starts exactly where the option in force, whose code is
    z_{t−1}, has lasted its planned length (``decoder.planned_length``), and nowhere else. This is
    the semi-Markov process q's MAP options come from: each option's duration is part of its code,
    and η's own b head, trained on every step, need not agree with the code it drew."""

    def __init__(self, eta: HighLevelPolicy, decoder: OptionDecoder) -> None:
        super().__init__()
        if not hasattr(decoder, "planned_length"):
            raise ValueError(f"{type(decoder).__name__}'s codes hold no option length: terminate options by η instead")
        self.planned_length = decoder.planned_length  # a bound method: the decoder stays the tracker's submodule
        self.in_keys = [eta.option_b_key, eta.z_loc_key, eta.option_steps_key, eta.prev_z_key]
        self.out_keys = [eta.option_b_key, eta.option_z_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, loc, steps, previous = (tensordict.get(k) for k in self.in_keys)
        steps = steps.reshape(b.shape)
        start = (steps == 0) | (steps >= self.planned_length(previous).reshape(b.shape))
        tensordict.set(self.out_keys[0], start.to(b.dtype))
        tensordict.set(self.out_keys[1], torch.where(start.unsqueeze(-1), loc, previous.to(loc)))
        return tensordict


def tracking_gains(state_dim: int, arm: float, gripper: float) -> torch.Tensor:
    """κ per state dim: ``arm`` for the 7 arm joints, ``gripper`` for the rest."""
    gain = torch.full((state_dim,), float(arm))
    gain[ARM_DOF:] = float(gripper)
    return gain


class SegmentalActor(TensorDictSequential):
    """η → :class:`OptionTracker` → :class:`~tvirl.rl.normalization.DeltaToCommand` → carry.

    ``eta`` must read the option's age (``read_option_steps``, as the exact estimator builds
    it) and have π's code size; ``planned_termination``: options end at their code's planned length
    (:class:`PlannedTermination`) instead of by η's termination head; its ``prev_action`` is the realised state difference the env
    writes (:class:`~tvirl.rl.transforms.PreviousStateDifference`). Writes the env command
    ``action_key`` and, under ``"next"``, η's LSTM state, z_{t−1}, b_{t−1}, the counter and the plan.
    """

    def __init__(self, eta: HighLevelPolicy, decoder: OptionDecoder, joint_map: JointSpaceMap, *,
                 arm_gain: float = 1.0, gripper_gain: float = 0.0, reanchor: bool = False,
                 replan_every: int | None = None, gripper_latch: float | None = None,
                 planned_termination: bool = False, goals: OptionGoals | None = None,
                 action_key: NestedKey = K.ACTION) -> None:
        code = getattr(decoder, "code_dim", None) or decoder.from_code.in_features
        if eta.z_dim != code:
            raise ValueError(f"η's codes have {eta.z_dim} dims, π's option model reads {code}")
        state_dim = joint_map.gain.shape[-1]
        latch = None if gripper_latch is None else GripperLatch(joint_map, float(gripper_latch))
        tracker = OptionTracker(decoder, tracking_gains(state_dim, arm_gain, gripper_gain), reanchor=reanchor,
                                gripper_latch=latch, goals=goals, observation_key=eta.observation_key,
                                option_b_key=eta.option_b_key, option_z_key=eta.option_z_key,
                                option_steps_key=eta.option_steps_key)
        # a_{t-1} under "next" is π's δ_t; the env overwrites it with the realised state difference
        carry = CarryOptionState(action_key=PI_DELTA, option_b_key=eta.option_b_key, option_z_key=eta.option_z_key,
                                 option_steps_key=eta.option_steps_key, prev_action_key=eta.core.input_keys[1],
                                 prev_b_key=eta.prev_b_key, prev_z_key=eta.prev_z_key)
        replan = [PlannedTermination(eta, decoder)] if planned_termination else []
        replan += [ForcedReplan(eta, replan_every)] if replan_every else []
        super().__init__(eta, *replan, tracker, DeltaToCommand(joint_map, PI_DELTA, action_key), carry)
        self.delta_key, self.action_dim, self.state_dim = PI_DELTA, decoder.action_dim, state_dim

    @property
    def high_level(self) -> HighLevelPolicy:
        return self.module[0]

    @property
    def tracker(self) -> OptionTracker:
        return next(m for m in self.module if isinstance(m, OptionTracker))

    @property
    def option_lengths(self) -> OptionLengths:
        return self.high_level.option_lengths

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """η's LSTM state, the option state and the plan (all reset to 0: a new option at t = 0)."""
        eta, core = self.high_level, self.high_level.core
        shape = (core.lstm.num_layers, core.lstm.hidden_size)
        specs = {key: Unbounded(shape=shape) for key in core.hidden_keys}
        specs[eta.prev_z_key] = Unbounded(shape=(eta.z_dim,))
        specs[eta.prev_b_key] = Unbounded(shape=(), dtype=torch.bool)
        specs[eta.option_steps_key] = Unbounded(shape=(), dtype=torch.int64)
        specs[self.tracker.plan_key] = Unbounded(shape=(self.tracker.horizon + 1, self.state_dim))
        if self.tracker.gripper_latch is not None:
            specs[GRIPPER_LATCH] = Unbounded(shape=(self.state_dim - ARM_DOF,))
            specs[EPISODE_STEPS] = Unbounded(shape=(), dtype=torch.int64)
        return TensorDictPrimer(specs, expand_specs=True)


def _tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
