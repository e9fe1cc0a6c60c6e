"""The data contract: key names of the flat (TED) layout and the raw trajectory container.

Every source (synthetic benchmark, robosuite/RoboTurk, robomimic, MIME, CMU mocap, scripted
robosuite experts) is first read into :class:`Trajectory` objects; the storage layer turns a
sequence of them into one flat, memory-mapped TensorDict (one row per transition).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

OBSERVATION = "observation"
ACTION = "action"
NEXT = "next"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
EPISODE = "episode"
IS_INIT = "is_init"
TASK = "task"
CONTEXT = "context"
SKILL_ID = ("skill", "id")
SKILL_BOUNDARY = ("skill", "boundary")
EXPERT_ACTION = ("expert", "action")  # the demonstrator's intended command (a BC label, not an input)
COMMAND_EVENT = ("command", "event")  # a recorded discrete command (the gripper's) switches at this transition
MASK = ("collector", "mask")


class DataValidationError(ValueError):
    """Raised when input data breaks the contract; the message names the source and field."""


@dataclass
class Trajectory:
    """One demonstration as read from its source, before storage.

    ``observation`` holds the states s_1..s_T. ``action`` holds a_1..a_{T-1} (one fewer than
    the states: the transition s_t -> s_{t+1}) or ``None``, in which case a preprocessing
    transform (:class:`tvirl.data.transforms.StateDifferenceActions`) must derive it.
    ``reward`` is per transition like ``action`` (T-1 rows); ``context`` and ``skill_id``
    are per state (T rows, aligned with ``observation``). ``expert_action`` (optional, per
    transition) is the command the demonstrator *intended* at each step, in its source's units,
    which differs from the executed ``action`` when noise was injected into the execution
    (DART-style collection) and survives a preprocessing that replaces ``action`` by state
    differences (it is a label for behaviour cloning, never a model input). ``command_event``
    (optional, bool per transition) marks the transitions at which a recorded discrete command,
    the gripper's open/close, switched (:class:`tvirl.data.transforms.CommandEvents`): part of the
    demonstrated actions, which q may read. ``source`` names the file/demo for error messages.
    """

    observation: np.ndarray
    action: np.ndarray | None = None
    reward: np.ndarray | None = None
    context: np.ndarray | None = None
    skill_id: np.ndarray | None = None
    expert_action: np.ndarray | None = None
    command_event: np.ndarray | None = None
    task: int = 0
    source: str = "<memory>"
    extras: dict = field(default_factory=dict)

    @property
    def num_states(self) -> int:
        return int(self.observation.shape[0])

    def replace(self, **changes) -> "Trajectory":
        """A copy with some fields changed (trajectories are treated as immutable)."""
        return replace(self, **changes)


def _check_finite(traj: Trajectory, name: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        bad = np.argwhere(~np.isfinite(value))[0]
        raise DataValidationError(
            f"{traj.source}: field '{name}' has a non-finite value (NaN or inf) at index "
            f"{tuple(int(i) for i in bad)}; expected finite numbers"
        )


def validate_trajectory(traj: Trajectory, require_action: bool = True) -> None:
    """Check shapes, lengths and finiteness; raise :class:`DataValidationError` naming the field."""
    obs = traj.observation
    if obs.ndim != 2:
        raise DataValidationError(
            f"{traj.source}: field 'observation' has shape {obs.shape}; expected [T, D]"
        )
    n = obs.shape[0]
    if n < 2:
        raise DataValidationError(
            f"{traj.source}: trajectory has {n} step(s); expected at least 2 states"
        )
    _check_finite(traj, "observation", obs)
    if traj.action is None:
        if require_action:
            raise DataValidationError(
                f"{traj.source}: field 'action' is missing; add StateDifferenceActions to the "
                "preprocessing or provide actions"
            )
    else:
        if traj.action.ndim != 2 or traj.action.shape[0] != n - 1:
            raise DataValidationError(
                f"{traj.source}: field 'action' has shape {traj.action.shape}; expected "
                f"[{n - 1}, D] (one action per transition of the {n} states)"
            )
        _check_finite(traj, "action", traj.action)
    for name, rows, what in (
        ("reward", n - 1, "one per transition, like 'action'"),
        ("expert_action", n - 1, "one per transition, like 'action'"),
        ("command_event", n - 1, "one per transition, like 'action'"),
        ("context", n, "one per state, like 'observation'"),
        ("skill_id", n, "one per state, like 'observation'"),
    ):
        value = getattr(traj, name)
        if value is None:
            continue
        if value.shape[0] != rows:
            raise DataValidationError(
                f"{traj.source}: field '{name}' has {value.shape[0]} rows; expected {rows} ({what})"
            )
        if name not in ("skill_id", "command_event"):
            _check_finite(traj, name, value)


@dataclass
class SourceData:
    """What a source reader returns: the trajectories plus facts about them.

    ``info`` is JSON-serialisable and is stored in the dataset metadata (e.g. env name,
    per-dimension ``observation_names``, whether ``context`` could be recovered and why not).
    ``skipped`` lists ``"<source>: <reason>"`` for bad demos dropped under ``strict=False``.
    """

    trajectories: list[Trajectory]
    info: dict = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
