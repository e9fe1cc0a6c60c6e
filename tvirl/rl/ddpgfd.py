"""DDPG from demonstrations (DDPGfD, Vecerik et al. 2017), the pieces that keep an imitation
start while DDPG fine-tunes it, usable with every actor of :mod:`tvirl.rl.actors`:

* :func:`replay_demonstrations` turns recorded demonstrations into replay transitions in the
  collector's own layout, by replaying their commands in the (deterministic) env with the actor in
  the loop: every key the loss reads is there, recurrent states included (the actor's own state
  along the demonstration), with the demonstrator's clean command at ``("expert", "action")``
  and the discounted return-to-go at :data:`DEMO_RETURN`;
* :func:`mix_batches`: each update's batch = agent slices + a fixed share of demonstration slices
  (the demonstrations stay in the replay for the whole run);
* :func:`critic_return_loss`: pretrain the critic on the demonstrations' returns before the actor
  moves, so the first actor gradients come from a critic that knows the demonstrated value;
* :func:`bc_command_loss` and :class:`AnnealedWeight`: a BC term on the demonstration slices
  (the actor's env command against the expert's), with a weight that decays to 0, optionally
  Q-filtered (Nair et al., ICRA 2018): cloned only where the critic values the expert's command
  above the actor's, so BC stops pulling where RL has found better;
* :func:`normalised_actor_loss`: the actor's −Q term divided by the batch's mean |Q| and scaled by
  α (TD3+BC, Fujimoto & Gu, NeurIPS 2021), so that the BC term's weight means the same whatever
  the reward's scale;
* :func:`anchor_loss`: ½‖θ − θ₀‖² of the actor's parameters from the imitation weights θ₀ (L2-SP,
  Li et al., ICML 2018): Adam steps every parameter by ~lr however small its gradient, so where BC
  is already fitted the critic's gradient moves the actor at full rate; the anchor's pull grows
  with the distance and bounds it.

All of them are off in the paper's plain DDPG (``ddpgfd`` settings of the hier_ddpg recipe).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

from tvirl.data.contract import EXPERT_ACTION

DEMO_RETURN = ("demo", "return")
TRAJ_IDS = ("collector", "traj_ids")


def discounted_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = Σ_k γ^k r_{t+k} along the last dim (no bootstrap after the last step)."""
    out = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for t in range(rewards.shape[-1] - 1, -1, -1):
        running = rewards[..., t] + gamma * running
        out[..., t] = running
    return out


def replay_demonstrations(
    env, actor: Callable[[TensorDictBase], TensorDictBase], demos: Sequence[tuple[int, torch.Tensor, torch.Tensor]],
    gamma: float, first_traj_id: int = 0,
) -> TensorDictBase:
    """``[N]`` transitions of the demonstrations ``(seed, executed commands [T, A], expert commands
    [T, A])``, each replayed from its seed: the actor acts (its recurrent state and outputs are
    recorded as a collector would), then its ``"action"`` is replaced by the recorded command.
    A demonstration longer than the env's episode is cut where the env says done. Trajectory ids
    start at ``first_traj_id``; ``DEMO_RETURN`` is the discounted return-to-go of the env's
    reward over the replayed steps."""
    episodes = []
    for k, (seed, commands, expert) in enumerate(demos):
        env.set_seed(int(seed))
        td = env.reset()
        steps = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for t in range(commands.shape[0]):
                td = actor(td)
                td.set("action", commands[t].to(td.get("action")))
                td.set(EXPERT_ACTION, expert[t].to(td.get("action")))
                td = env.step(td)
                steps.append(td.clone())
                if td.get(("next", "done")).any():  # the env's episode ends here (e.g. its max_steps)
                    break
                td = step_mdp(td, exclude_action=True)
        episode = torch.stack(steps)
        episode.set(TRAJ_IDS, torch.full(episode.shape, first_traj_id + k, dtype=torch.int64))
        rewards = episode.get(("next", "reward")).squeeze(-1)
        episode.set(DEMO_RETURN, discounted_returns(rewards, gamma).unsqueeze(-1))
        episodes.append(episode)
    return torch.cat(episodes)


def mix_batches(agent: TensorDictBase, demo: TensorDictBase) -> TensorDictBase:
    """``cat(agent, demo)`` on the agent batch's keys (demonstration slices after the agent's,
    each kept whole); keys only the agent batch has (e.g. exploration-noise state), or that have
    another shape there (the buffers' own ``index``), are zeros in the demonstration part. Adds ``("demo", "is_demo")`` to tell them apart."""
    part = agent[:1].expand(demo.shape[0]).clone().zero_()  # the agent batch's structure
    present = set(demo.keys(True, True))
    for key in agent.keys(True, True):
        value = agent.get(key)
        if key in present and demo.get(key).shape[demo.ndim:] == value.shape[agent.ndim:]:
            part.set(key, demo.get(key).to(agent.device, value.dtype))
    out = torch.cat([agent, part])
    flag = torch.zeros(out.shape, dtype=torch.bool, device=out.device)
    flag[agent.shape[0]:] = True
    out.set(("demo", "is_demo"), flag)
    return out


def critic_return_loss(critic: Callable[[TensorDictBase], TensorDictBase], batch: TensorDictBase,
                       value_key="state_action_value") -> torch.Tensor:
    """Mean squared error of Q(s_t, a_t) against the demonstrations' return-to-go G_t."""
    value = critic(batch.clone(False)).get(value_key)
    return (value - batch.get(DEMO_RETURN).to(value)).pow(2).mean()


def bc_command_loss(actor: Callable[[TensorDictBase], TensorDictBase], slices: TensorDictBase,
                    burn_in: int = 0, q_filter: Callable[[TensorDictBase], TensorDictBase] | None = None,
                    value_key="state_action_value") -> torch.Tensor:
    """Mean squared error between the actor's env command and the expert's on ``[N, L]``
    demonstration slices, run in recurrent mode from each slice's stored state, the first
    ``burn_in`` steps left out (as the DDPG actor loss does). In command units, so the same for
    flat and hierarchical actors. ``q_filter`` (a critic writing ``value_key``): a step counts only
    where Q(s, expert's command) > Q(s, actor's command); the others add 0 (the mean is over all)."""
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(slices.clone(False))
    command, expert = out.get("action"), slices.get(EXPERT_ACTION).to(out.get("action"))
    error = (command - expert).pow(2).mean(-1)
    if q_filter is not None:
        with torch.no_grad():
            expert_value = q_filter(slices.clone(False).set("action", expert)).get(value_key)
            actor_value = q_filter(slices.clone(False).set("action", command.detach())).get(value_key)
        error = error * (expert_value > actor_value).reshape(error.shape).to(error)
    return error[:, burn_in:].mean()


def normalised_actor_loss(loss_actor: torch.Tensor, alpha: float) -> torch.Tensor:
    """α · L / |L| for the actor loss L = −mean Q(s, π(s)), the scale held fixed (detached): the
    gradient is α/|mean Q| times DDPG's, so its size no longer grows with the returns."""
    if alpha <= 0:
        raise ValueError(f"the normalised actor loss needs alpha > 0, got {alpha}")
    return alpha * loss_actor / loss_actor.detach().abs().clamp_min(1e-6)


def anchor_loss(params: TensorDictBase, reference: TensorDictBase) -> torch.Tensor:
    """½ Σ (θ − θ₀)² over the entries of ``reference`` (θ₀, detached) and their values in ``params``."""
    return 0.5 * sum((params.get(key) - value).pow(2).sum() for key, value in reference.items(True, True))


@dataclass(frozen=True)
class AnnealedWeight:
    """The BC weight: ``start`` at update 0, linearly down to 0 at update ``updates`` and 0 after
    (``start`` 0 or ``updates`` 0: no BC term)."""

    start: float
    updates: int

    def __call__(self, update: int) -> float:
        if self.start == 0 or self.updates <= 0:
            return 0.0
        return self.start * max(0.0, 1.0 - update / self.updates)

