"""Task ids from robosuite environment names (the paper's RoboTurk tasks first).

The table is fixed so that ids agree across files and datasets. A robot prefix of the old
robosuite names (``SawyerLift``) is dropped, so ``SawyerLift`` and robosuite 1.x's ``Lift``
share an id. Ids 0-7 are the RoboTurk pilot tasks the paper learns from (the ``bins-*``
pick-and-place and ``pegs-*`` nut-assembly folders); the others are robosuite's remaining
benchmark tasks (robomimic uses Lift, PickPlaceCan, NutAssemblySquare, ToolHang and
TwoArmTransport).

Any other environment (MimicGen's tasks, RoboCasa, a user's own env) gets an id of its own,
from ``len(TASK_IDS)`` on, numbered in sorted order of the unknown names a dataset holds; the
readers keep the name -> id table in the dataset metadata (``source_info["task_ids"]``). The
same files give the same ids on every rebuild, and one name has one id across the files of a
multi-file dataset.
"""

from __future__ import annotations

from collections.abc import Iterable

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


def task_table(env_names: Iterable[str], where: str) -> dict[str, int]:
    """Task ids of a dataset's env names, keyed by :func:`task_name`: the fixed id of each
    robosuite task, then ``len(TASK_IDS), len(TASK_IDS) + 1, ...`` for the other names in
    sorted order. An empty name (a file that records no environment) is an error naming ``where``."""
    names = sorted({task_name(env) for env in env_names})
    if "" in names:
        raise DataValidationError(
            f"{where}: no environment name in the file (robomimic: data attr 'env_args' with 'env_name'; "
            "robosuite v0.1: data attr 'env')"
        )
    unknown = [n for n in names if n not in TASK_IDS]
    return {**{n: TASK_IDS[n] for n in names if n in TASK_IDS},
            **{n: len(TASK_IDS) + i for i, n in enumerate(unknown)}}
