"""η → a closed-loop, skill-conditioned π: the TVI hierarchy with a low level that reads the object.

The exact estimator's π draws each option as an open-loop joint path from its start state
(:class:`~tvirl.rl.SegmentalActor` tracks it). On PickPlaceCan that path is not precise enough:
the arm is redundant and where the reach must end depends on where the can is, which the plan,
drawn once from η's code, does not follow. Here the low level is instead a recurrent policy of the
observed state, the object state and the option in force,

    δ_t = π(s_t, object_t, z_t, k_t / L(z_t)),

with z_t the code of the option in force (η's, from :class:`~tvirl.rl.PlannedTermination`: a new
option where the current one has lasted its planned length L) and k_t its age. π is cloned on the
demonstrations with q's MAP options as z (:func:`clone_skill_policy`), so the skills q found pick
what π does, and π closes the loop on the object at every step, as a skill-conditioned policy of
latent-skill methods (OPAL, Ajay et al. 2021; Play-LMP, Lynch et al. 2019) does.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.data.sampler import TrajectoryBatcher
from tvirl.modules import HighLevelPolicy
from tvirl.modules import keys as K
from tvirl.modules.hierarchical import CarryOptionState, PreviousStepInputs, recurrent_state_specs
from tvirl.modules.options import OptionLengths
from tvirl.rl.actors import FLAT_DELTA, FlatActor
from tvirl.rl.bc import ExpertTargets, behaviour_clone
from tvirl.rl.normalization import JointSpaceMap
from tvirl.rl.segmental_actor import PlannedTermination

OPTION_INPUTS = ("option", "inputs")  # [object state | option code | phase]: what π reads besides s_t


def option_phase(age: torch.Tensor, code: torch.Tensor, decoder) -> torch.Tensor:
    """k / L in [0, 1] ``[..., 1]``: the option's age over the length its code plans."""
    return (age.float() / decoder.planned_length(code).float()).clamp(0, 1).unsqueeze(-1)


class OptionInputs(TensorDictModuleBase):
    """Writes :data:`OPTION_INPUTS` = [the context's ``object_dims`` | z_t | k_t / L(z_t)] from η's
    option (b_t, z_t) and the counter (steps the option had lasted before t; 0 at a start).
    ``fixed_code`` (an ablation): π reads this code instead of z_t (the phase still follows z_t)."""

    def __init__(self, eta: HighLevelPolicy, decoder, object_dims: torch.Tensor,
                 context_key: NestedKey = K.CONTEXT, out_key: NestedKey = OPTION_INPUTS,
                 fixed_code: torch.Tensor | None = None) -> None:
        super().__init__()
        self.decoder, self.fixed_code = decoder, fixed_code
        self.register_buffer("object_dims", torch.as_tensor(object_dims, dtype=torch.long).clone())
        self.in_keys = [context_key, eta.option_b_key, eta.option_z_key, eta.option_steps_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        context, b, z, steps = (tensordict.get(k) for k in self.in_keys)
        age = torch.where(b.bool().reshape(steps.shape), torch.zeros_like(steps), steps)
        code = z if self.fixed_code is None else self.fixed_code.to(z).expand_as(z)
        tensordict.set(self.out_keys[0], skill_inputs(context, code, option_phase(age, z, self.decoder), self.object_dims))
        return tensordict


def skill_inputs(context: torch.Tensor, code: torch.Tensor, phase: torch.Tensor,
                 object_dims: torch.Tensor) -> torch.Tensor:
    """[the context's ``object_dims`` | code | phase] along the last dim."""
    return torch.cat([context.index_select(-1, object_dims.to(context.device)), code.to(context), phase.to(context)], -1)


def demo_option_inputs(batch: TensorDictBase, posterior, decoder, object_dims: torch.Tensor,
                       high_level: HighLevelPolicy | None = None) -> torch.Tensor:
    """:data:`OPTION_INPUTS` ``[B, T, ·]`` of demonstrations over q's MAP options (``posterior`` run
    in evaluation mode), each step's age in its option for the phase. The codes are q's, or with
    ``high_level`` η's mean code at each MAP start (teacher-forced on q's options: the code η gives
    in that situation, which is what π reads at run time), held over the option."""
    td = batch.clone(False)
    if posterior.action_key not in td.keys(True):  # q rebuilt for the env reads π's state-difference key
        td.set(posterior.action_key, td.get(K.ACTION))
    training = posterior.training
    posterior.eval()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            posterior(td)
    finally:
        posterior.train(training)
    starts, code = td.get(posterior.option_b_key).bool(), td.get(posterior.option_z_key)
    t = torch.arange(starts.shape[-1], device=starts.device).expand_as(starts)
    last_start = torch.where(starts, t, 0).cummax(-1).values
    if high_level is not None:
        code = teacher_forced_codes(td, high_level).gather(-2, last_start.unsqueeze(-1).expand_as(code))
    return skill_inputs(td.get(K.CONTEXT), code, option_phase(t - last_start, code, decoder), object_dims)


def teacher_forced_codes(demos: TensorDictBase, high_level: HighLevelPolicy) -> torch.Tensor:
    """η's mean code ``[B, T, z]`` at every step of demos that hold q's options (b, z), η reading
    them as its previous options (sequence mode, from a zero state)."""
    eta = high_level
    td = demos.clone(False)
    PreviousStepInputs(option_b_key=eta.option_b_key, option_z_key=eta.option_z_key)(td)
    training = eta.training
    eta.eval()
    try:
        with torch.no_grad(), set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = eta(td.exclude(eta.option_b_key, eta.option_z_key))
    finally:
        eta.train(training)
    return out.get(eta.z_loc_key)


class SkillActor(TensorDictSequential):
    """η → :class:`~tvirl.rl.PlannedTermination` → :class:`OptionInputs` → a
    :class:`~tvirl.rl.FlatActor` reading them (its env command ``action``) → carry of the option state.

    ``decoder``: the checkpoint's option model (its codes' planned lengths end the options);
    ``object_dims``: the context entries π reads (the object state); ``hidden_size``/``num_layers``:
    π's LSTM. Writes, under ``"next"``, η's and π's LSTM states, z_{t−1}, b_{t−1} and the counter.
    """

    def __init__(self, eta: HighLevelPolicy, decoder, joint_map: JointSpaceMap, object_dims, *,
                 hidden_size: int, num_layers: int) -> None:
        if not hasattr(decoder, "planned_length"):
            raise ValueError(f"{type(decoder).__name__}'s codes hold no option length; the skill actor needs an "
                             "option model whose codes plan their length (segment_model=primitives)")
        state_dim = joint_map.gain.shape[-1]
        object_dims = torch.as_tensor(list(object_dims), dtype=torch.long)
        inputs = OptionInputs(eta, decoder, object_dims)
        low = FlatActor(state_dim, state_dim, joint_map, hidden_size=hidden_size, num_layers=num_layers,
                        context_dim=len(object_dims) + eta.z_dim + 1, context_key=OPTION_INPUTS,
                        prev_action=False, observation_key=eta.observation_key)
        carry = CarryOptionState(action_key=FLAT_DELTA, option_b_key=eta.option_b_key, option_z_key=eta.option_z_key,
                                 option_steps_key=eta.option_steps_key, prev_action_key=eta.core.input_keys[1],
                                 prev_b_key=eta.prev_b_key, prev_z_key=eta.prev_z_key)
        super().__init__(eta, PlannedTermination(eta, decoder), inputs, low, carry)
        self.delta_key, self.action_dim, self.state_dim = FLAT_DELTA, state_dim, state_dim

    @property
    def high_level(self) -> HighLevelPolicy:
        return self.module[0]

    @property
    def option_inputs(self) -> OptionInputs:
        return self.module[2]

    @property
    def low_level(self) -> FlatActor:
        return self.module[3]

    @property
    def option_lengths(self) -> OptionLengths:
        return self.high_level.option_lengths

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """η's and π's LSTM states and the option state, all reset to 0 (a new option at t = 0)."""
        return TensorDictPrimer(recurrent_state_specs(self.high_level, self.low_level, prev_action=False),
                                expand_specs=True)


def clone_skill_policy(actor: SkillActor, posterior, dataset, *, updates: int, batch_size: int, lr: float,
                       targets: ExpertTargets | None, codes: str = "eta", code_noise: float = 0.0,
                       lr_schedule: str = "constant", seed: int = 0) -> list[float]:
    """Behaviour-clone ``actor``'s π on the ``dataset``'s train demos over q's MAP options
    (:func:`demo_option_inputs`; ``codes``: ``eta``, η's teacher-forced codes at their starts, or
    ``q``, q's own): its inputs and targets standardised with the demos' statistics, the loss in
    target-std units (as flat_il). ``targets``: the expert's commands (DART demos) or ``None`` for
    the realised state differences; ``code_noise``: Gaussian noise on the codes, in units of their
    std, at every update; ``lr_schedule``: see :func:`~tvirl.rl.bc.behaviour_clone`. Returns the losses."""
    if codes not in ("eta", "q"):
        raise ValueError(f"clone_skill_policy: codes must be 'eta' or 'q', got {codes!r}")
    low = actor.low_level
    full = next(iter(TrajectoryBatcher(dataset, "train", 1_000_000, None, shuffle=False)))
    full.set(OPTION_INPUTS, demo_option_inputs(full, posterior, actor.option_inputs.decoder,
                                               actor.option_inputs.object_dims,
                                               actor.high_level if codes == "eta" else None))
    mask = full.get(K.MASK)
    label = targets(full) if targets is not None else full.get(K.ACTION)
    observed, inputs = full.get(K.OBSERVATION)[mask], full.get(OPTION_INPUTS)[mask]
    spread = lambda x: (x.mean(0), x.std(0).clamp_min(1e-6))  # noqa: E731
    low.set_statistics({"observation": spread(observed), "context": spread(inputs), "action": spread(label[mask])})
    objects = len(actor.option_inputs.object_dims)
    code_std = inputs[:, objects:-1].std(0)
    generator = torch.Generator().manual_seed(seed)

    def batches() -> Iterator[TensorDictBase]:
        while True:
            rows = torch.randperm(full.shape[0], generator=generator)[:batch_size]
            out = full[rows].clone()
            if code_noise:
                x = out.get(OPTION_INPUTS)
                noise = torch.randn(x[..., objects:-1].shape, generator=generator) * code_noise * code_std
                x[..., objects:-1] += noise.to(x)
            yield out

    return behaviour_clone(low, low.delta_key, batches(), updates=updates, lr=lr, scale=low.delta_scale,
                           targets=targets, lr_schedule=lr_schedule, seed=seed)
