"""Evaluation: N seeded, deterministic episodes of a policy; mean return and success rate."""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


class Evaluator:
    """Runs ``num_episodes`` episodes of at most ``max_steps`` steps, episode i reset with
    ``seed + i`` (the same initial states at every evaluation and for every method).

    Success of an episode: the env's ``success`` flag was set at any step.
    """

    def __init__(self, env: EnvBase, num_episodes: int, max_steps: int, seed: int = 10_000) -> None:
        if num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
        self.env, self.num_episodes, self.max_steps, self.seed = env, num_episodes, max_steps, seed

    @torch.no_grad()
    def __call__(self, policy: TensorDictModuleBase) -> dict:
        returns, successes = [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for i in range(self.num_episodes):
                self.env.set_seed(self.seed + i)
                rollout = self.env.rollout(self.max_steps, policy, auto_cast_to_device=True, break_when_any_done=True)
                returns.append(float(rollout.get(("next", "reward")).sum()))
                successes.append(bool(rollout.get(("next", "success")).any()))
        return {
            "eval/reward": float(np.mean(returns)),
            "eval/reward_std": float(np.std(returns)),
            "eval/success_rate": float(np.mean(successes)),
            "eval/episodes": self.num_episodes,
        }
