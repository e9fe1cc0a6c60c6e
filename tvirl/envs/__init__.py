"""robosuite as TorchRL environments, scripted experts and a demonstration recorder."""

from tvirl.envs.collect import CollectionSummary, collect_demos, iter_episodes
from tvirl.envs.experts import WaypointExpert
from tvirl.envs.recorder import DemoRecorder, env_args
from tvirl.envs.robosuite_env import ACTION_DIM, RobosuiteEnv
from tvirl.envs.rollout import Episode, run_episode
from tvirl.envs.tasks import (
    ROBOTS,
    SKILL_IDS,
    SKILLS,
    TASK_IDS,
    TASKS,
    TaskSpec,
    get_task,
)

__all__ = [
    "ACTION_DIM",
    "ROBOTS",
    "SKILLS",
    "SKILL_IDS",
    "TASKS",
    "TASK_IDS",
    "CollectionSummary",
    "DemoRecorder",
    "Episode",
    "RobosuiteEnv",
    "TaskSpec",
    "WaypointExpert",
    "collect_demos",
    "env_args",
    "get_task",
    "iter_episodes",
    "run_episode",
]
