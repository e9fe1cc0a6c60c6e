"""Scripted waypoint experts that solve the robosuite tasks in joint space, with phase labels.

Each expert plans a sequence of phases on the end-effector (reach above the object, descend,
grasp, lift, transport, place/insert, release, retreat). At every step it reads the simulator,
forms a task-space twist towards the current phase's target (closed loop on the object's
measured pose once grasped) and maps it to joint velocities with damped least squares on the
MuJoCo site Jacobian. The per-step phase index is the ground-truth skill id (:data:`SKILLS`).

An expert is a TorchRL-style policy: ``expert(tensordict)`` writes ``"action"`` and
``("skill", "id")``; it re-plans whenever the env has just been reset.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from tvirl.envs.plans import Phase, make_plan, rot_z, wrap_angle
from tvirl.envs.robosuite_env import ARM_DOF, RobosuiteEnv
from tvirl.envs.tasks import SKILL_IDS

GRIP_SITE = "gripper0_right_grip_site"


class WaypointExpert:
    """Scripted expert for one :class:`~tvirl.envs.robosuite_env.RobosuiteEnv` task.

    Args:
        env: the environment it acts in (the expert reads its simulator).
        damping: damped-least-squares damping (rad-scale regulariser near singularities).
        pos_gain, rot_gain: proportional gains (1/s) of the task-space twist.
        rot_speed: cap on the commanded angular speed (rad/s).
    """

    def __init__(
        self,
        env: RobosuiteEnv,
        *,
        damping: float = 0.05,
        pos_gain: float = 5.0,
        rot_gain: float = 4.0,
        rot_speed: float = 1.5,
    ) -> None:
        self.env = env
        self.damping = damping
        self.pos_gain = pos_gain
        self.rot_gain = rot_gain
        self.rot_speed = rot_speed
        suite = env.suite_env
        self.sim = suite.sim
        self.model = suite.sim.model._model
        self._data = suite.sim.data._data
        self._site = suite.sim.model.site_name2id(GRIP_SITE)
        self._dofs = np.asarray(suite.robots[0]._ref_joint_vel_indexes)
        self._fingers = [suite.sim.model.body_name2id(f"gripper0_right_{s}_finger") for s in "lr"]
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self.plan: list[Phase] = []
        self.phase = 0
        self.steps_in_phase = 0
        self.done = True
        self.aborted = False  # True when a phase's holding check failed (object dropped)

    # ---------------------------------------------------------------- reading the sim
    def grip_pos(self) -> np.ndarray:
        return self._data.site_xpos[self._site].copy()

    def grip_rot(self) -> np.ndarray:
        return self._data.site_xmat[self._site].reshape(3, 3).copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.sim.data.body_xpos[self.sim.model.body_name2id(name)].copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.sim.data.site_xpos[self.sim.model.site_name2id(name)].copy()

    def body_rot(self, name: str) -> np.ndarray:
        return self.sim.data.body_xmat[self.sim.model.body_name2id(name)].reshape(3, 3).copy()

    def closing_yaw(self) -> float:
        """World yaw of the finger closing axis (left finger -> right finger)."""
        axis = self._data.xpos[self._fingers[1]] - self._data.xpos[self._fingers[0]]
        return float(np.arctan2(axis[1], axis[0]))

    def aligned_rotation(self, close_yaw: float, period: float) -> np.ndarray:
        """Current grip orientation turned about world z so the fingers close along ``close_yaw``."""
        turn = wrap_angle(close_yaw - self.closing_yaw(), period)
        return rot_z(turn) @ self.grip_rot()

    # ---------------------------------------------------------------- control
    def reset(self) -> None:
        """Plan the phases for the current scene (called automatically after an env reset)."""
        self.plan, self.target_rot = make_plan(self)
        self.phase = 0
        self.steps_in_phase = 0
        self.done = False
        self.aborted = False

    @property
    def skill(self) -> str:
        return self.plan[min(self.phase, len(self.plan) - 1)].skill

    def _advance(self, error: float) -> None:
        p = self.plan[self.phase]
        self.steps_in_phase += 1
        reached = error < p.tol and self.steps_in_phase >= p.min_steps
        if reached or self.steps_in_phase >= p.max_steps:
            self.phase += 1
            self.steps_in_phase = 0
            self.done = self.phase >= len(self.plan)

    def joint_velocity(self, target_pos: np.ndarray, speed: float) -> np.ndarray:
        """Damped-least-squares joint velocities (rad/s) driving the grip site to the target pose."""
        mujoco.mj_jacSite(self.model, self._data, self._jacp, self._jacr, self._site)
        jac = np.vstack([self._jacp[:, self._dofs], self._jacr[:, self._dofs]])
        v = self.pos_gain * (target_pos - self.grip_pos())
        norm = np.linalg.norm(v)
        if norm > speed:
            v *= speed / norm
        rot = self.grip_rot()
        w = 0.5 * sum(np.cross(rot[:, i], self.target_rot[:, i]) for i in range(3))
        w = self.rot_gain * w
        wn = np.linalg.norm(w)
        if wn > self.rot_speed:
            w *= self.rot_speed / wn
        twist = np.concatenate([v, w])
        jjt = jac @ jac.T + (self.damping**2) * np.eye(6)
        return jac.T @ np.linalg.solve(jjt, twist)

    def act(self) -> tuple[np.ndarray, int]:
        """The next env action (8 values in [-1, 1]) and the skill id of this step."""
        if self.env.step_count == 0 or not self.plan:
            self.reset()
        index = min(self.phase, len(self.plan) - 1)
        p = self.plan[index]
        skill = SKILL_IDS[p.skill]
        if self.done:  # plan finished: hold still, keep the last phase's gripper and label
            return np.append(np.zeros(ARM_DOF), p.gripper), skill
        if p.holding is not None and not p.holding():  # object lost: give up this episode
            self.done = self.aborted = True
            return np.append(np.zeros(ARM_DOF), p.gripper), skill
        if self.steps_in_phase == 0 and p.rotation is not None:
            self.target_rot = p.rotation()
        target = p.target()
        dq = self.joint_velocity(target, p.speed) / self.env.max_joint_velocity
        scale = max(1.0, float(np.max(np.abs(dq))))
        action = np.append(dq / scale, p.gripper)
        self._advance(float(np.linalg.norm(target - self.grip_pos())))
        return action, skill

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, skill = self.act()
        tensordict.set("action", torch.as_tensor(action, dtype=torch.float32))
        tensordict.set(("skill", "id"), torch.tensor(skill, dtype=torch.int64))
        return tensordict
