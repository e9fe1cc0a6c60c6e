"""Behaviour cloning of a recurrent actor on demonstrations (the ``flat_il`` and ``hrl_init``
initialisations): masked MSE between the actor's state difference and the demonstrated one,
on whole ``[B, T]`` trajectories run in recurrent mode from a zero state (exact, as online)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.modules import LowLevelPolicy, PreviousStepInputs, shift_in_time
from tvirl.modules import keys as K
from tvirl.objectives.utils import masked_mean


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


def bc_loss(actor: Callable[[TensorDictBase], TensorDictBase], delta_key, batch: TensorDictBase) -> torch.Tensor:
    """Masked mean squared error of the actor's state difference against the demonstration."""
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(batch.clone(False))
    error = (out.get(delta_key) - batch.get(K.ACTION)).pow(2).mean(-1)
    return masked_mean(error, batch.get(K.MASK))


def behaviour_clone(
    actor: torch.nn.Module,
    delta_key,
    batches: Iterable[TensorDictBase],
    *,
    updates: int,
    lr: float,
    option_length: int = 1,
    grad_clip: float = 10.0,
) -> list[float]:
    """``updates`` Adam steps of :func:`bc_loss` cycling over ``batches`` (e.g. a
    :class:`~tvirl.data.sampler.TrajectoryBatcher`); returns the losses. ``option_length``:
    π alone (see :func:`prepare_demo_batch`)."""
    params = [p for p in actor.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=lr)
    losses: list[float] = []
    while len(losses) < updates:
        for batch in batches:
            loss = bc_loss(actor, delta_key, prepare_demo_batch(batch, actor, option_length))
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optim.step()
            losses.append(loss.item())
            if len(losses) >= updates:
                break
    return losses
