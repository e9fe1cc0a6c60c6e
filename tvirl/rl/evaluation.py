"""Evaluation: N seeded, deterministic episodes of a policy; mean return and success rate."""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def saturated_fraction(actions: torch.Tensor, bound: torch.Tensor | float = 1.0) -> float:
    """Fraction of action entries within 10 % of their bounds ``±bound``."""
    return float((actions.abs() > 0.9 * bound).float().mean())


class Evaluator:
    """Runs ``num_episodes`` episodes of at most ``max_steps`` steps, episode i reset with
    ``seed + i`` (the same initial states at every evaluation and for every method).

    Success of an episode: the env's ``success`` flag was set at any step. It also reports the
    mean |action| and the fraction of action entries within 10 % of the action bounds (a DDPG
    actor driven to its bounds saturates its tanh and stops learning). With a ``critic``
    it also reports the critic's value of each episode's first state and action next to the
    discounted return that followed (``gamma``): how well the critic that steers the actor
    knows the actor's returns (a timeout cuts the return, so compare early in long episodes).
    """

    def __init__(self, env: EnvBase, num_episodes: int, max_steps: int, seed: int = 10_000,
                 critic: TensorDictModuleBase | None = None, gamma: float = 0.99) -> None:
        if num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
        self.env, self.num_episodes, self.max_steps, self.seed = env, num_episodes, max_steps, seed
        self.critic, self.gamma = critic, gamma

    @torch.no_grad()
    def __call__(self, policy: TensorDictModuleBase) -> dict:
        returns, successes, first_values, discounted, actions = [], [], [], [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for i in range(self.num_episodes):
                self.env.set_seed(self.seed + i)
                rollout = self.env.rollout(self.max_steps, policy, auto_cast_to_device=True, break_when_any_done=True)
                reward = rollout.get(("next", "reward")).reshape(-1)
                returns.append(float(reward.sum()))
                successes.append(bool(rollout.get(("next", "success")).any()))
                actions.append(rollout.get("action"))
                if self.critic is not None:
                    first = rollout[0].select(*self.critic.in_keys)
                    first_values.append(float(self.critic(first).get("state_action_value")))
                    weights = self.gamma ** torch.arange(reward.numel(), dtype=reward.dtype, device=reward.device)
                    discounted.append(float((weights * reward).sum()))
        actions = torch.cat(actions)
        bound = torch.as_tensor(self.env.action_spec.space.high, dtype=actions.dtype, device=actions.device)
        metrics = {
            "eval/reward": float(np.mean(returns)),
            "eval/reward_std": float(np.std(returns)),
            "eval/success_rate": float(np.mean(successes)),
            "eval/episodes": self.num_episodes,
            "eval/mean_abs_action": float(actions.abs().mean()),
            "eval/saturated_fraction": saturated_fraction(actions, bound),
        }
        if self.critic is not None:
            metrics["eval/q_first_step"] = float(np.mean(first_values))
            metrics["eval/discounted_return"] = float(np.mean(discounted))
        return metrics
