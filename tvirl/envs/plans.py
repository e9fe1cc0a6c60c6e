"""Waypoint plans of the scripted experts, one builder per task family (see :mod:`tasks`).

A plan is a list of :class:`~tvirl.envs.experts.Phase` whose targets are closures over the
live simulator state, plus the initial grip orientation target (fingers closing across the
object's narrow side, gripper pointing down as at reset).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from tvirl.envs.experts import WaypointExpert

OPEN, CLOSE = -1.0, 1.0  # gripper commands


@dataclass
class Phase:
    """One waypoint phase: where the grip site goes, the gripper command and when it ends.

    ``target`` is re-evaluated every step (closed loop). The phase ends once the grip site is
    within ``tol`` of the target and at least ``min_steps`` passed, or after ``max_steps``.
    ``rotation``, if given, sets a new orientation target when the phase starts; ``holding``,
    if given, is checked every step and the plan is aborted (a failed episode) once it is False.
    """

    skill: str
    target: Callable[[], np.ndarray]
    gripper: float
    speed: float
    tol: float = 0.01
    min_steps: int = 1
    max_steps: int = 100
    rotation: Callable[[], np.ndarray] | None = None
    holding: Callable[[], bool] | None = None  # False: the object was lost, abort the plan


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(angle: float, period: float) -> float:
    """``angle`` wrapped to [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


_MAX_GRASP_WIDTH = 0.065  # m; the Sawyer gripper opens to about 9.6 cm between fingertips


def _yaw(rot: np.ndarray, local_angle: float = 0.0) -> float:
    """World yaw of the object's local horizontal direction at ``local_angle``."""
    d = rot @ np.array([np.cos(local_angle), np.sin(local_angle), 0.0])
    return float(np.arctan2(d[1], d[0]))


def _extent(expert: WaypointExpert, body: str) -> tuple[np.ndarray, np.ndarray]:
    """Low/high corners, in the body frame, of the body's collision geoms (from their AABBs).

    robosuite's ``top_offset``/``bottom_offset`` are coarse (Cereal's top is off by 4.5 cm),
    so the experts measure the actual geometry.
    """
    model = expert.model
    bid = expert.sim.model.body_name2id(body)
    corners = []
    for g in np.flatnonzero((model.geom_bodyid == bid) & (model.geom_contype != 0)):
        center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        local = center + signs * half
        corners.append(local @ rot.reshape(3, 3).T + model.geom_pos[g])
    pts = np.concatenate(corners)
    return pts.min(0), pts.max(0)


def _grasp_rotation(expert: WaypointExpert, body: str, lo: np.ndarray, hi: np.ndarray):
    """Fingers closing across the wider horizontal side that fits the open gripper.

    The wider side gives the fingers a longer squeeze stroke (closing across Bread's 4 cm side
    let it slip out in transport, across its 4.8 cm side held); a side over ``_MAX_GRASP_WIDTH``
    (Cereal's 10 cm) does not fit, so the narrower one is used. Near-square objects may be
    taken across either face (period pi/2), the closest one is chosen.
    """
    size = hi - lo
    square = abs(size[0] - size[1]) < 0.1 * max(size[0], size[1])
    wide = 0.0 if size[0] >= size[1] else np.pi / 2
    local = wide if max(size[0], size[1]) <= _MAX_GRASP_WIDTH else wide + np.pi / 2
    period = np.pi / 2 if square else np.pi
    return expert.aligned_rotation(_yaw(expert.body_rot(body), local), period)


def _lift_plan(expert: WaypointExpert):
    env = expert.env.suite_env
    cube = env.cube.root_body
    start = expert.body_pos(cube)
    obj = lambda: expert.body_pos(cube)
    plan = [
        Phase("reach", lambda: obj() + [0, 0, 0.10], OPEN, 0.30, tol=0.012, min_steps=8),
        Phase("descend", lambda: obj() + [0, 0, -0.005], OPEN, 0.12, tol=0.008),
        Phase("grasp", lambda: obj() + [0, 0, -0.005], CLOSE, 0.05, tol=1.0, min_steps=10),
        Phase("lift", lambda: start + [0, 0, 0.15], CLOSE, 0.20, tol=0.015),
    ]
    return plan, _grasp_rotation(expert, cube, *_extent(expert, cube))


class _Held:
    """True while the object stays where the grasp put it relative to the grip site.

    The grasp offset is taken at the first check (right after closing); a drop, or a grasp
    that missed, moves the object more than ``slack`` away and aborts the plan instead of
    chasing an object on the floor.
    """

    def __init__(self, expert: WaypointExpert, obj: Callable[[], np.ndarray], slack: float = 0.08):
        self.expert, self.obj, self.slack = expert, obj, slack
        self.offset: float | None = None

    def __call__(self) -> bool:
        distance = float(np.linalg.norm(self.obj() - self.expert.grip_pos()))
        if self.offset is None:
            self.offset = distance
        return distance <= self.offset + self.slack


def _carry(expert: WaypointExpert, obj, goal):
    """Grip target that brings the object's reference point ``obj()`` to ``goal()`` (closed loop)."""
    return lambda: expert.grip_pos() + (goal() - obj())


def _pick_place_plan(expert: WaypointExpert):
    env = expert.env.suite_env
    item = env.objects[env.object_id]
    body = item.root_body
    lo, hi = _extent(expert, body)
    top, bottom = float(hi[2]), float(-lo[2])
    obj = lambda: expert.body_pos(body)
    grasp_dz = max(0.0, top - 0.04)
    goal_xy = np.asarray(env.target_bin_placements[env.object_id][:2])
    safe_z = env.bin2_pos[2] + 0.25
    drop_z = env.bin2_pos[2] + bottom + 0.04
    hold = {}

    held = _Held(expert, obj)

    def grasp_point():
        return obj() + [0, 0, grasp_dz]

    def lift_target():
        hold.setdefault("xy", expert.grip_pos()[:2])
        return np.array([*hold["xy"], safe_z])

    plan = [
        Phase("reach", lambda: obj() + [0, 0, top + 0.08], OPEN, 0.30, tol=0.012, min_steps=8),
        Phase("descend", grasp_point, OPEN, 0.12, tol=0.008),
        Phase("grasp", grasp_point, CLOSE, 0.05, tol=1.0, min_steps=10),
        Phase("lift", lift_target, CLOSE, 0.25, tol=0.02, holding=held),
        Phase("transport", _carry(expert, obj, lambda: np.array([*goal_xy, obj()[2]])), CLOSE,
              0.30, tol=0.015, holding=held),
        Phase("place", _carry(expert, obj, lambda: np.array([*goal_xy, drop_z])), CLOSE, 0.12,
              tol=0.015, max_steps=60, holding=held),
        Phase("release", lambda: hold.setdefault("release", expert.grip_pos()), OPEN, 0.05,
              tol=1.0, min_steps=8),
        Phase("retreat", lambda: hold["release"] + [0, 0, 0.12], OPEN, 0.25, tol=0.02),
    ]
    return plan, _grasp_rotation(expert, body, lo, hi)


def _nut_plan(expert: WaypointExpert):
    env = expert.env.suite_env
    name = env.nuts[env.nut_id].name
    peg = "peg1" if env.nut_id == 0 else "peg2"
    center = lambda: expert.site_pos(f"{name}_center_site")
    handle = lambda: expert.site_pos(f"{name}_handle_site")
    peg_xy = expert.body_pos(peg)[:2]
    table_z = float(env.table_offset[2])
    lift_z = table_z + 0.22
    d = handle() - center()
    close_yaw = float(np.arctan2(d[1], d[0])) + np.pi / 2
    hold = {}
    held = _Held(expert, center)

    def align_to_peg():
        if name.startswith("Round"):
            return expert.target_rot
        nut_yaw = _yaw(expert.body_rot(f"{name}_main"))
        return rot_z(wrap_angle(-nut_yaw, np.pi / 2)) @ expert.target_rot

    plan = [
        Phase("reach", lambda: handle() + [0, 0, 0.10], OPEN, 0.30, tol=0.012, min_steps=8),
        Phase("descend", lambda: handle() + [0, 0, 0.0], OPEN, 0.12, tol=0.008),
        Phase("grasp", lambda: handle() + [0, 0, 0.0], CLOSE, 0.05, tol=1.0, min_steps=10),
        Phase("lift", _carry(expert, center, lambda: np.array([*center()[:2], lift_z])), CLOSE,
              0.25, tol=0.015, holding=held),
        Phase("transport", _carry(expert, center, lambda: np.array([*peg_xy, lift_z])), CLOSE,
              0.25, tol=0.006, max_steps=120, rotation=align_to_peg, holding=held),
        Phase("place", _carry(expert, center, lambda: np.array([*peg_xy, table_z + 0.02])),
              CLOSE, 0.10, tol=0.012, max_steps=60, holding=held),
        Phase("release", lambda: hold.setdefault("release", expert.grip_pos()), OPEN, 0.05,
              tol=1.0, min_steps=8),
        Phase("retreat", lambda: hold["release"] + [0, 0, 0.12], OPEN, 0.25, tol=0.02),
    ]
    return plan, expert.aligned_rotation(close_yaw, np.pi)


_BUILDERS = {"lift": _lift_plan, "pick_place": _pick_place_plan, "nut": _nut_plan}


def make_plan(expert: WaypointExpert) -> tuple[list[Phase], np.ndarray]:
    """The phases and initial orientation target for the expert's task."""
    return _BUILDERS[expert.env.task_spec.kind](expert)
