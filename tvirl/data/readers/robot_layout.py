"""Which MJCF joints are a robot's arms and grippers, found from the model's structure.

Gripper joints are the joints named ``*finger*`` or lying inside a body named ``*gripper*``;
the fingers of one gripper share its outermost ``*gripper*`` body. An arm is the chain of
hinge/slide joints on the bodies from the world down to its gripper, so a Sawyer's
``head_pan`` (on a side branch) is excluded and two-armed robots (Baxter) give two arms. The
state is ``[arm_1 joints, ..., arm_n joints, gripper_1, ..., gripper_n]`` in model order, each
gripper as one value: right finger minus left finger, rescaled from the range those joint
limits allow to [-1, 1]. A gripper with more than two joints (Robotiq, Jaco: one actuated
joint drives the others) is represented by its first joint in model order (the driver in
robosuite's models), rescaled by that joint's range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.mjcf import MjcfJoint, MjcfLayout


@dataclass(frozen=True)
class Gripper:
    """One gripper: its base body, ``right`` minus ``left`` (absent: 0) and that value's range."""

    body: str
    right: MjcfJoint
    left: MjcfJoint | None
    low: float
    high: float

    @property
    def name(self) -> str:
        return f"gripper({self.right.name}" + (f" - {self.left.name})" if self.left else ")")

    def value(self, qpos: np.ndarray) -> np.ndarray:
        """Right minus left finger position, rescaled so the joint-limit range maps to [-1, 1]."""
        width = qpos[:, self.right.qpos_adr]
        if self.left is not None:
            width = width - qpos[:, self.left.qpos_adr]
        return 2.0 * (width - self.low) / (self.high - self.low) - 1.0


@dataclass(frozen=True)
class RobotLayout:
    """The arm joints (model order, all arms) and the grippers, plus state dimension names."""

    arm_joints: tuple[MjcfJoint, ...]
    grippers: tuple[Gripper, ...]

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.arm_joints] + [g.name for g in self.grippers]

    def state(self, qpos: np.ndarray) -> np.ndarray:
        """The [T, n_arm + n_gripper] state from a [T, nq] qpos array."""
        cols = [qpos[:, [j.qpos_adr for j in self.arm_joints]]]
        cols += [g.value(qpos)[:, None] for g in self.grippers]
        return np.concatenate(cols, axis=1)


def _is_gripper_joint(j: MjcfJoint) -> bool:
    return "finger" in j.name.lower() or any("gripper" in b.lower() for b in j.bodies)


def _gripper_key(j: MjcfJoint) -> str:
    for body in j.bodies:
        if "gripper" in body.lower():
            return body
    return j.bodies[-2] if len(j.bodies) > 1 else "<world>"


def _side(name: str) -> str | None:
    low = name.lower()
    for token, side in (("l_finger", "l"), ("r_finger", "r"), ("left", "l"), ("right", "r")):
        if token in low.rsplit("gripper", 1)[-1]:
            return side
    return None


def _checked(j: MjcfJoint, where: str) -> tuple[float, float]:
    if j.range is None or j.type not in ("hinge", "slide") or j.range[1] <= j.range[0]:
        raise DataValidationError(
            f"{where}: finger joint '{j.name}' has no range in the model; expected a limited "
            "hinge/slide joint (its range rescales the gripper to [-1, 1])"
        )
    return j.range


def _make_gripper(body: str, fingers: list[MjcfJoint], where: str, exact: bool = False) -> Gripper:
    if len(fingers) != 2:
        if exact or not fingers:
            raise DataValidationError(
                f"{where}: gripper joints {[f.name for f in fingers]}; expected two fingers [left, right]"
            )
        lo, hi = _checked(fingers[0], where)  # the driver joint of a coupled gripper
        return Gripper(body, fingers[0], None, lo, hi)
    left, right = fingers
    if (_side(left.name), _side(right.name)) == ("r", "l"):
        left, right = right, left
    (llo, lhi), (rlo, rhi) = _checked(left, where), _checked(right, where)
    return Gripper(body, right, left, rlo - lhi, rhi - llo)


def _named(layout: MjcfLayout, names: list[str], where: str) -> list[MjcfJoint]:
    out = []
    for name in names:
        try:
            out.append(layout.joint(name))
        except KeyError:
            raise DataValidationError(
                f"{where}: joint '{name}' is not in the model; its joints are "
                f"{[j.name for j in layout.joints]}"
            ) from None
    return out


def robot_layout(
    layout: MjcfLayout,
    where: str,
    arm_joints: list[str] | None = None,
    gripper_joints: list[str] | None = None,
) -> RobotLayout:
    """Find the arm and gripper joints of the robot in ``layout`` (or take them by name)."""
    if gripper_joints is not None:
        fingers = _named(layout, list(gripper_joints), where)
        grippers = [_make_gripper(_gripper_key(fingers[0]), fingers, where, exact=True)]
    else:
        groups: dict[str, list[MjcfJoint]] = {}
        for j in layout.joints:
            if _is_gripper_joint(j) and j.type in ("hinge", "slide"):
                groups.setdefault(_gripper_key(j), []).append(j)
        grippers = [_make_gripper(body, fingers, where) for body, fingers in groups.items()]
    if arm_joints is not None:
        arms = _named(layout, list(arm_joints), where)
    else:
        gripper_names = {j.name for g in grippers for j in (g.left, g.right) if j is not None}
        arms = [
            j
            for j in layout.joints
            if j.type in ("hinge", "slide")
            and j.name not in gripper_names
            and not _is_gripper_joint(j)
            and any(g.right.bodies[: len(j.bodies)] == j.bodies for g in grippers)
        ]
        if not arms:
            raise DataValidationError(
                f"{where}: found no arm joints leading to a gripper in the model (joints: "
                f"{[j.name for j in layout.joints]}); pass arm_joints=[...]"
            )
    return RobotLayout(tuple(arms), tuple(grippers))
