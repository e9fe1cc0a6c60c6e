"""Behaviour cloning of a recurrent actor on demonstrations (the ``flat_il`` and ``hrl_init``
initialisations): masked squared error between the actor's state difference and the
demonstrated one, each dimension divided by the demonstrations' action std (``scale``), on
``[B, T]`` sequences run in recurrent mode from a zero state: whole trajectories (exact, as
online), or random windows of ``window`` steps (robomimic's BC-RNN training)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.data.contract import EXPERT_ACTION
from tvirl.modules import LowLevelPolicy, PreviousStepInputs, shift_in_time
from tvirl.modules import keys as K
from tvirl.objectives.utils import masked_mean


def demo_statistics(
    dataset, split: str = "train", targets: ExpertTargets | None = None
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per-dimension (mean, std) of ``observation``, ``action`` and (if stored) ``context`` over
    every step of the dataset's ``split`` (a :class:`~tvirl.data.storage.DemonstrationDataset`);
    with ``targets``, ``action`` holds the statistics of those BC targets instead."""
    data = dataset.data
    ids = torch.as_tensor(dataset.split_ids(split), dtype=torch.long)
    rows = torch.isin(data.get("episode"), ids)
    stats = {}
    for key in ("observation", "action", "context"):
        if key in data.keys():
            values = data.get(key)[rows].double()
            stats[key] = (values.mean(0).float(), values.std(0).float())
    if targets is not None:
        values = targets(data[rows]).double()
        stats["action"] = (values.mean(0).float(), values.std(0).float())
    return stats


def has_expert_actions(dataset) -> bool:
    """Whether a stored dataset keeps the demonstrator's commands (:data:`EXPERT_ACTION`)."""
    return EXPERT_ACTION in dataset.data.keys(True)


@dataclass(frozen=True)
class ExpertTargets:
    """BC target = the demonstrator's intended command (``("expert", "action")``, env units),
    as the state difference that commands it: ``command / gain`` per dimension (the inverse of
    :class:`~tvirl.rl.normalization.DeltaToCommand` in its linear range).

    The realised state difference is what the expert's command *did*; with execution noise
    (DART-style collection, ``recipes/collect_demos.py noise=...``) it includes the noise, while
    the expert's command at the perturbed state is the correction a cloned policy must learn.
    For the gripper it is ±1, i.e. the same direction target as :class:`GripperTargets`.
    """

    gain: torch.Tensor

    def __call__(self, batch: TensorDictBase) -> torch.Tensor:
        if EXPERT_ACTION not in batch.keys(True):
            raise KeyError(
                f"the demonstrations have no {EXPERT_ACTION} (the expert's commands); record them with "
                "recipes/collect_demos.py (files written since DART collection was added), or use "
                "bc.labels=realised"
            )
        command = batch.get(EXPERT_ACTION)
        return command / self.gain.to(command)


def prepare_demo_batch(batch: TensorDictBase, actor: torch.nn.Module, option_length: int = 1) -> TensorDictBase:
    """Add the demonstrated a_{t-1} at the actor's ``prev_action_key`` and, for π alone
    (a :class:`~tvirl.modules.LowLevelPolicy`), a constant option z = 0 with an option starting
    every ``option_length`` steps (b and the counter, which a phase π reads), at π's keys."""
    time_dim = batch.batch_dims - 1
    if not isinstance(actor, LowLevelPolicy):
        batch.set(actor.prev_action_key, shift_in_time(batch.get(K.ACTION), time_dim))
        return batch
    batch.set(actor.option_z_key, batch.get(K.OBSERVATION).new_zeros(*batch.batch_size, actor.z_dim))
    t = torch.arange(batch.shape[time_dim], device=batch.device)
    batch.set(actor.option_b_key, (t % option_length == 0).expand(batch.batch_size))
    shift = PreviousStepInputs(K.ACTION, actor.option_b_key, actor.option_z_key, actor.prev_action_key, None, None,
                               actor.option_steps_key)
    return shift(batch)


def random_windows(batch: TensorDictBase, window: int, generator: torch.Generator | None = None) -> TensorDictBase:
    """One window of ``window`` steps per row of a ``[B, T]`` batch (``prev_action`` already set),
    starting uniformly among the row's valid steps; rows shorter than ``window`` start at 0 and
    keep their padding masked. The recurrent state of every window starts at zero."""
    mask = batch.get(K.MASK)
    lengths = mask.sum(-1)
    width = min(window, batch.shape[-1])
    highest = (lengths - width).clamp_min(0)
    draw = torch.rand(lengths.shape, generator=generator).to(lengths.device)
    starts = (draw * (highest + 1).float()).long().clamp_max(highest)
    index = starts.unsqueeze(-1) + torch.arange(width, device=lengths.device)
    rows = torch.arange(batch.shape[0], device=lengths.device).unsqueeze(-1).expand_as(index)
    out = batch[rows, index]
    out.set(K.MASK, mask[rows, index])
    if "is_init" in out.keys():
        out.set("is_init", torch.zeros_like(out.get("is_init")))
        out.get("is_init")[:, 0] = True
    return out


def add_input_noise(batch: TensorDictBase, noise: dict, generator: torch.Generator | None = None) -> TensorDictBase:
    """A copy of ``batch`` with N(0, std²) noise on the inputs ``noise`` names (``{key: std}``,
    std per dimension); the targets are left alone, so the cloned policy must give the same
    action in a neighbourhood of each demonstrated input (smoothness against compounding errors)."""
    batch = batch.clone(False)
    for key, std in noise.items():
        value = batch.get(key)
        eps = torch.randn(value.shape, generator=generator).to(value)
        batch.set(key, value + eps * torch.as_tensor(std).to(value))
    return batch


def input_noise_scales(stats: dict, fraction: float) -> dict:
    """``{key: fraction · std}`` for ``observation``, ``prev_action`` (the action's std) and
    ``context`` from :func:`demo_statistics`, for :func:`add_input_noise` (empty for 0)."""
    if not fraction:
        return {}
    names = {"observation": "observation", "prev_action": "action", "context": "context"}
    return {key: fraction * stats[name][1] for key, name in names.items() if name in stats}


@dataclass(frozen=True)
class GripperTargets:
    """Replace the gripper's demonstrated state difference by its *direction* as BC target.

    robosuite's gripper driver integrates ``sign(command)``, and the demonstrated gripper change
    is ~0 except while the fingers move (holding open before a grasp, holding closed after), so
    a regression of it leaves the sign of every hold step to the fitting error. The target at
    step t becomes ``level · sign`` of the gripper's last change larger than ``threshold``
    (hysteresis: open until the demonstration starts closing, closed from then on), which is
    what the demonstrator commanded. ``dims``: the gripper entries of the action; ``threshold``
    and ``level`` per entry, e.g. a fraction of the action std and ``1 / gain`` (command tanh(1)).
    """

    dims: tuple[int, ...]
    threshold: torch.Tensor
    level: torch.Tensor

    @classmethod
    def from_data(cls, stats: dict, gain: torch.Tensor, dims: tuple[int, ...], fraction: float = 0.1) -> GripperTargets:
        """Threshold ``fraction`` of the demonstrations' gripper-change std, level ``1 / gain``."""
        dims = tuple(dims)
        return cls(dims, fraction * stats["action"][1][list(dims)], 1.0 / gain[list(dims)])

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        """``[..., T, D]`` state differences with the gripper entries replaced."""
        action = action.clone()
        for k, d in enumerate(self.dims):
            delta = action[..., d]
            t = torch.arange(delta.shape[-1], device=delta.device).expand_as(delta)
            last = torch.where(delta.abs() > self.threshold[k].to(delta), t, -1).cummax(-1).values
            direction = torch.sign(delta.gather(-1, last.clamp_min(0))) * (last >= 0)
            action[..., d] = direction * self.level[k].to(delta)
        return action


def bc_loss(actor: Callable[[TensorDictBase], TensorDictBase], delta_key, batch: TensorDictBase,
            scale: torch.Tensor | None = None) -> torch.Tensor:
    """Masked mean squared error of the actor's state difference against the demonstration,
    per dimension in units of ``scale`` (e.g. the demonstrations' action std; ``None``: 1)."""
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(batch.clone(False))
    error = out.get(delta_key) - batch.get(K.ACTION)
    if scale is not None:
        error = error / scale.to(error)
    return masked_mean(error.pow(2).mean(-1), batch.get(K.MASK))


LR_SCHEDULES = ("constant", "cosine")


def behaviour_clone(
    actor: torch.nn.Module,
    delta_key,
    batches: Iterable[TensorDictBase],
    *,
    updates: int,
    lr: float,
    option_length: int = 1,
    grad_clip: float = 10.0,
    scale: torch.Tensor | None = None,
    window: int | None = None,
    input_noise: dict | None = None,
    gripper: GripperTargets | None = None,
    targets: ExpertTargets | None = None,
    lr_schedule: str = "constant",
    seed: int = 0,
) -> list[float]:
    """``updates`` Adam steps of :func:`bc_loss` cycling over ``batches`` (e.g. a
    :class:`~tvirl.data.sampler.TrajectoryBatcher` of whole trajectories); returns the losses.
    ``scale``: see :func:`bc_loss`; ``window``: train on one random window of that many steps
    per trajectory (:func:`random_windows`; ``None``: whole trajectories); ``input_noise``:
    ``{key: std}`` Gaussian noise added to those inputs at every update (:func:`add_input_noise`,
    e.g. a fraction of each input's std); ``gripper``: gripper direction targets
    (:class:`GripperTargets`); ``targets``: the expert's commands as targets
    (:class:`ExpertTargets`, not with ``gripper``). ``option_length``: π alone (see
    :func:`prepare_demo_batch`). ``lr_schedule``: ``constant``, or ``cosine`` (the learning rate
    decays from ``lr`` to 0 over the ``updates``, so the weights kept are not one noisy step of a
    constant-rate walk)."""
    if gripper is not None and targets is not None:
        raise ValueError("behaviour_clone: give gripper direction targets or expert targets, not both "
                         "(the expert's gripper command is already a direction)")
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"behaviour_clone: lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
    params = [p for p in actor.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optim, updates) if lr_schedule == "cosine" else None
    generator = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    while len(losses) < updates:
        for batch in batches:
            batch = prepare_demo_batch(batch, actor, option_length)
            if targets is not None:  # after prev_action is set: the inputs keep the realised changes
                batch.set(K.ACTION, targets(batch))
            if gripper is not None:
                batch.set(K.ACTION, gripper(batch.get(K.ACTION)))
            if window is not None:
                batch = random_windows(batch, window, generator)
            if input_noise:
                batch = add_input_noise(batch, input_noise, generator)
            loss = bc_loss(actor, delta_key, batch, scale)
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optim.step()
            if schedule is not None:
                schedule.step()
            losses.append(loss.item())
            if len(losses) >= updates:
                break
    return losses
