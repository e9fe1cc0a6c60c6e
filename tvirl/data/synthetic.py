"""A synthetic benchmark with ground-truth skills: a kinematic arm with a gripper.

The state is ``state_dim - 1`` joint angles plus one gripper value in [-1, 1] (8 dims by
default, like a Sawyer arm). Each trajectory chains random skills from a library of seven
types, each with random parameters and a random duration; consecutive skills differ in type,
so every change of skill id is a true boundary. Per state it records the id of the skill
that produces the next action, which the storage layer turns into ``("skill", "id")`` and
``("skill", "boundary")``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from tvirl.data.contract import SourceData, Trajectory
from tvirl.data.sources import register_source

SKILLS = ("reach", "home", "oscillate", "open_gripper", "close_gripper", "hold", "sweep")
JOINT_LIMIT = 1.2


def min_jerk(start: np.ndarray, goal: np.ndarray, steps: int) -> np.ndarray:
    """Minimum-jerk interpolation from ``start`` (excluded) to ``goal`` (reached at the last step)."""
    tau = np.arange(1, steps + 1)[:, None] / steps
    return start + (goal - start) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)


def _reach(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
    goal = state.copy()
    goal[:-1] = rng.uniform(-JOINT_LIMIT, JOINT_LIMIT, size=state.shape[0] - 1)
    return min_jerk(state, goal, steps)


def _home(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
    goal = state.copy()
    goal[:-1] = 0.0
    return min_jerk(state, goal, steps)


def _oscillate(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
    arm = state.shape[0] - 1
    joints = rng.choice(arm, size=min(arm, int(rng.integers(1, 4))), replace=False)
    amplitude = rng.uniform(0.2, 0.5, size=len(joints))
    periods = int(rng.integers(1, 3))
    tau = np.arange(1, steps + 1) / steps
    out = np.repeat(state[None], steps, axis=0)
    out[:, joints] += amplitude * np.sin(2 * np.pi * periods * tau)[:, None]
    return out


def _gripper_to(value: float) -> Callable[[np.ndarray, int, np.random.Generator], np.ndarray]:
    def skill(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
        goal = state.copy()
        goal[-1] = value
        return min_jerk(state, goal, steps)

    return skill


def _hold(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
    return np.repeat(state[None], steps, axis=0)


def _sweep(state: np.ndarray, steps: int, rng: np.random.Generator) -> np.ndarray:
    """Constant-velocity sweep of the base joint, towards the middle of its range."""
    direction = -np.sign(state[0]) if abs(state[0]) > 0.3 else rng.choice([-1.0, 1.0])
    distance = rng.uniform(0.6, 1.2)
    out = np.repeat(state[None], steps, axis=0)
    out[:, 0] += direction * distance * np.arange(1, steps + 1) / steps
    return out


SKILL_FUNCTIONS = (_reach, _home, _oscillate, _gripper_to(1.0), _gripper_to(-1.0), _hold, _sweep)


def _allowed(state: np.ndarray, previous: int) -> list[int]:
    """Skill ids that would visibly change the state and differ from the previous skill."""
    allowed = []
    for skill, name in enumerate(SKILLS):
        if skill == previous:
            continue
        if name == "open_gripper" and state[-1] > 0.5:
            continue
        if name == "close_gripper" and state[-1] < -0.5:
            continue
        if name == "home" and np.abs(state[:-1]).max() < 0.3:
            continue
        allowed.append(skill)
    return allowed


def make_trajectory(
    rng: np.random.Generator,
    state_dim: int,
    num_skills: int,
    duration: Sequence[int],
    observation_noise: float = 0.0,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One trajectory: states [T, state_dim] and per-state skill ids [T]; from ``start`` if given,
    else from a random state (a continuation of a given start: ``benchmarks/eta_bound.py``)."""
    if start is None:
        state = np.concatenate([rng.uniform(-0.8, 0.8, state_dim - 1), [rng.choice([-1.0, 1.0])]])
    else:
        state = np.asarray(start, dtype=np.float64)
    states, ids, previous = [state[None]], [], -1
    for _ in range(num_skills):
        skill = int(rng.choice(_allowed(state, previous)))
        steps = int(rng.integers(duration[0], duration[1] + 1))
        segment = SKILL_FUNCTIONS[skill](state, steps, rng)
        states.append(segment)
        ids.append(np.full(steps, skill))
        state, previous = segment[-1], skill
    ids.append([previous])  # the last state belongs to the last skill
    observation = np.concatenate(states)
    if observation_noise > 0:
        observation = observation + rng.normal(0.0, observation_noise, observation.shape)
    return observation.astype(np.float32), np.concatenate(ids).astype(np.int64)


@register_source("synthetic")
def read_synthetic(
    num_trajectories: int = 2000,
    state_dim: int = 8,
    skills_per_trajectory: Sequence[int] = (3, 5),
    skill_duration: Sequence[int] = (12, 24),
    observation_noise: float = 0.0,
    seed: int = 0,
    strict: bool = True,
) -> SourceData:
    """Generate the benchmark; trajectory ``i`` depends only on ``(seed, i)``."""
    if state_dim < 2:
        raise ValueError(f"synthetic: state_dim must be >= 2 (joints + gripper), got {state_dim}")
    if not 1 <= skills_per_trajectory[0] <= skills_per_trajectory[1]:
        raise ValueError(f"synthetic: bad skills_per_trajectory {list(skills_per_trajectory)}")
    if not 2 <= skill_duration[0] <= skill_duration[1]:
        raise ValueError(f"synthetic: bad skill_duration {list(skill_duration)}; expected 2 <= lo <= hi")
    trajectories = []
    for i in range(num_trajectories):
        rng = np.random.default_rng([seed, i])
        num_skills = int(rng.integers(skills_per_trajectory[0], skills_per_trajectory[1] + 1))
        observation, ids = make_trajectory(rng, state_dim, num_skills, skill_duration, observation_noise)
        trajectories.append(Trajectory(observation=observation, skill_id=ids, source=f"synthetic[{i}]"))
    names = [f"joint_{j}" for j in range(state_dim - 1)] + ["gripper"]
    info = {"source": "synthetic", "skills": list(SKILLS), "observation_names": names}
    return SourceData(trajectories=trajectories, info=info)
