"""The task table: robosuite task names, their integer ids and what the scripted experts need.

Task ids are stable (they are stored in demonstration files as ``task`` and fed to the
high-level policy as context), so new tasks must be appended, never inserted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

ROBOTS = ("Sawyer",)

# ground-truth skills of the scripted experts (index = skill id, stored as ``skill_id``)
SKILLS = ("reach", "descend", "grasp", "lift", "transport", "place", "release", "retreat")
SKILL_IDS = {name: i for i, name in enumerate(SKILLS)}


@dataclass(frozen=True)
class TaskSpec:
    """One task: robosuite env name/kwargs, the manipulated object and the expert family.

    ``kind`` picks the scripted expert: ``"lift"`` (grasp and raise), ``"pick_place"``
    (grasp, carry to the target bin, release) or ``"nut"`` (grasp the handle, carry the
    nut over its peg, lower it onto the peg, release).
    """

    name: str
    task_id: int
    kind: str
    object_name: str  # robosuite object (body prefix) of the manipulated item
    env_kwargs: dict = field(default_factory=dict)


_TABLE = (
    TaskSpec("Lift", 0, "lift", "cube"),
    TaskSpec("PickPlaceBread", 1, "pick_place", "Bread"),
    TaskSpec("PickPlaceCan", 2, "pick_place", "Can"),
    TaskSpec("PickPlaceCereal", 3, "pick_place", "Cereal"),
    TaskSpec("PickPlaceMilk", 4, "pick_place", "Milk"),
    TaskSpec("NutAssemblyRound", 5, "nut", "RoundNut"),
    TaskSpec("NutAssemblySquare", 6, "nut", "SquareNut"),
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in _TABLE}
TASK_IDS: dict[str, int] = {t.name: t.task_id for t in _TABLE}


def get_task(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name``; a ``ValueError`` lists the known tasks otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(
            f"unknown task {name!r}; expected one of {sorted(TASKS)}"
        ) from None


def check_robot(robot: str) -> str:
    """Return ``robot`` if tvirl supports it (the experts and state layout assume a Sawyer)."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown or unsupported robot {robot!r}; expected one of {list(ROBOTS)}")
    return robot
