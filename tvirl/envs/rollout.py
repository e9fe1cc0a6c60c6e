"""Run a scripted expert for one seeded episode and keep everything a demonstration file needs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from tvirl.data.contract import Trajectory
from tvirl.envs.experts import WaypointExpert
from tvirl.envs.robosuite_env import ARM_DOF, RobosuiteEnv

# robosuite observation keys kept next to tvirl's own (robomimic's usual low-dim keys)
SUITE_OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


@dataclass
class Episode:
    """One rollout: T actions, T+1 states (``obs[k]`` has T+1 rows: s_0..s_T)."""

    task: str
    task_id: int
    seed: int
    success: bool
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    skill_id: np.ndarray
    states: np.ndarray  # flattened MuJoCo states s_0..s_{T-1} (robomimic "states")
    expert_actions: np.ndarray | None = None  # the expert's commands before execution noise
    info: dict = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])


def _obs_row(env: RobosuiteEnv, td) -> dict[str, np.ndarray]:
    state = td["observation"].numpy()
    row = {
        "joint_pos": state[:ARM_DOF],
        "gripper": state[ARM_DOF:],
        "robot_state": td["robot_state"].numpy(),
        "object_state": td["object_state"].numpy(),
    }
    for key in SUITE_OBS_KEYS:
        row[key] = np.asarray(env.last_suite_obs[key], dtype=np.float32)
    return row


def run_episode(
    env: RobosuiteEnv, expert: WaypointExpert, seed: int, max_steps: int | None = None,
    noise: float = 0.0,
) -> Episode:
    """Reset with ``seed``, act with ``expert`` until its plan ends (plus 1 step), return it all.

    The episode ends when the plan is finished, the env is done (timeout) or ``max_steps``.
    ``success`` is the env's success flag at the last state. ``noise`` > 0: DART-style
    collection (Laskey et al., 2017): every arm command is perturbed by N(0, noise²) (then
    clipped to [-1, 1]) before it is executed, so the states visited include the expert's own
    recoveries from small errors; ``actions`` holds what was executed, ``expert_actions`` the
    expert's clean command at each visited state (the label for behaviour cloning). The noise is
    drawn from a generator seeded with ``seed``, so an episode is reproducible.
    """
    limit = max_steps or env.max_steps or 1000
    env.set_seed(seed)
    td = env.reset()
    rng = np.random.default_rng(seed)
    rows, actions, rewards, skills, states, clean = [_obs_row(env, td)], [], [], [], [], []
    success = False
    for _ in range(limit):
        states.append(env.suite_env.sim.get_state().flatten())
        td = expert(td)
        command = td["action"].numpy().copy()
        clean.append(command)
        if noise > 0:
            perturbed = command.copy()
            perturbed[:ARM_DOF] = np.clip(command[:ARM_DOF] + noise * rng.standard_normal(ARM_DOF), -1.0, 1.0)
            td["action"] = torch.as_tensor(perturbed, dtype=torch.float32)
        td = env.step(td)
        actions.append(td["action"].numpy())
        skills.append(int(td["skill", "id"]))
        rewards.append(float(td["next", "reward"]))
        nxt = td["next"]
        rows.append(_obs_row(env, nxt))
        success = bool(nxt["success"])
        if expert.done or bool(nxt["done"]):
            break
        td = step_mdp(td)
    obs = {k: np.stack([r[k] for r in rows]).astype(np.float32) for k in rows[0]}
    return Episode(
        task=env.task_spec.name,
        task_id=env.task_spec.task_id,
        seed=seed,
        success=success,
        obs=obs,
        actions=np.stack(actions).astype(np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        skill_id=np.asarray(skills, dtype=np.int64),
        states=np.stack(states),
        expert_actions=np.stack(clean).astype(np.float32),
    )


def to_trajectory(episode: Episode, source: str = "<expert>") -> Trajectory:
    """The episode as a tvirl :class:`~tvirl.data.contract.Trajectory` (T+1 states, T actions).

    State = joint positions + gripper (the ``observation`` key); context = robot state + object
    state; per-state rows of reward/skill id repeat the last step for the final state, as the
    robomimic reader does.
    """
    obs = episode.obs
    return Trajectory(
        observation=np.concatenate([obs["joint_pos"], obs["gripper"]], axis=1),
        action=episode.actions,
        reward=np.append(episode.rewards, episode.rewards[-1]).astype(np.float32),
        context=np.concatenate([obs["robot_state"], obs["object_state"]], axis=1),
        skill_id=np.append(episode.skill_id, episode.skill_id[-1]),
        expert_action=episode.expert_actions,
        task=episode.task_id,
        source=f"{source}: {episode.task} seed {episode.seed}",
        extras={"seed": episode.seed},
    )
