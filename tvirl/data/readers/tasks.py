"""Task ids from robosuite environment names (the paper's RoboTurk tasks first).

The table is fixed so that ids agree across files and datasets. A robot prefix of the old
robosuite names (``SawyerLift``) is dropped, so ``SawyerLift`` and robosuite 1.x's ``Lift``
share an id. Ids 0-7 are the RoboTurk pilot tasks the paper learns from (the ``bins-*``
pick-and-place and ``pegs-*`` nut-assembly folders); the others are robosuite's remaining
benchmark tasks (robomimic uses Lift, PickPlaceCan, NutAssemblySquare, ToolHang and
TwoArmTransport).
"""

from __future__ import annotations

from tvirl.data.contract import DataValidationError

TASK_IDS: dict[str, int] = {
    "PickPlace": 0,
    "PickPlaceBread": 1,
    "PickPlaceCan": 2,
    "PickPlaceCereal": 3,
    "PickPlaceMilk": 4,
    "NutAssembly": 5,
    "NutAssemblyRound": 6,
    "NutAssemblySquare": 7,
    "Lift": 8,
    "Stack": 9,
    "Door": 10,
    "Wipe": 11,
    "ToolHang": 12,
    "TwoArmLift": 13,
    "TwoArmPegInHole": 14,
    "TwoArmHandover": 15,
    "TwoArmTransport": 16,
    "PickPlaceSingle": 17,
    "NutAssemblySingle": 18,
}

_ROBOT_PREFIXES = ("Sawyer", "Panda", "Baxter", "IIWA", "Jaco", "Kinova3", "UR5e")


def task_name(env_name: str) -> str:
    """The env name without an old-robosuite robot prefix (``SawyerLift`` -> ``Lift``)."""
    for prefix in _ROBOT_PREFIXES:
        if env_name.startswith(prefix) and env_name[len(prefix) :] in TASK_IDS:
            return env_name[len(prefix) :]
    return env_name


def task_id(env_name: str, where: str) -> int:
    """The fixed task id of a robosuite env name; an unknown name is an error naming the file."""
    name = task_name(env_name)
    if name not in TASK_IDS:
        raise DataValidationError(
            f"{where}: environment '{env_name}' is not in the task table; expected one of "
            f"{sorted(TASK_IDS)} (optionally prefixed by a robot name such as 'Sawyer')"
        )
    return TASK_IDS[name]
