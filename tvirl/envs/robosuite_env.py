"""robosuite manipulation tasks as a TorchRL :class:`~torchrl.envs.EnvBase`, in joint space.

Actions are the paper's: 7 arm joint velocities + 1 gripper command, all in [-1, 1]
(joint velocity = action * ``max_joint_velocity`` rad/s; gripper -1 open, +1 closed).
robosuite 1.5.2's JOINT_VELOCITY controller crashes at construction, so the arm runs
robosuite's JOINT_POSITION controller in absolute mode, driven by a joint reference that
integrates the commanded velocity (q_ref += v * dt) plus a velocity feed-forward that
cancels the PD lag; the measured joint rate then equals the commanded one (tested).

Observations (named keys): ``observation`` = 7 joint positions + 1 gripper value (right minus
left finger opening rescaled to [-1, 1] with the finger joint ranges: the layout of tvirl's
RoboTurk reader, so skills learned offline apply online), ``robot_state`` (robosuite's
proprio vector), ``object_state``, ``task`` (int id from :mod:`tvirl.envs.tasks`) and
``success``. robosuite runs with ``ignore_done=True``; this env counts steps itself, so a
timeout is ``truncated`` and never ``terminated``.
"""

from __future__ import annotations

import copy
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # only used when offscreen frames are requested

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tvirl.envs.tasks import TASKS, TaskSpec, check_robot, get_task

ARM_DOF = 7
ACTION_DIM = ARM_DOF + 1
MODEL_SEED = 0  # robosuite's seed while it builds the model (see make_suite_env)


def joint_position_controller_config(robot: str, kp: float) -> dict:
    """A composite controller config: the robot's default with the arm on absolute JOINT_POSITION."""
    from robosuite.controllers import load_composite_controller_config

    config = copy.deepcopy(load_composite_controller_config(robot=robot))
    arm = {
        "type": "JOINT_POSITION",
        "input_type": "absolute",
        "impedance_mode": "fixed",
        "kp": kp,
        "damping_ratio": 1.0,
        "kp_limits": [0, 1000],
        "damping_ratio_limits": [0, 10],
        "qpos_limits": None,
        "interpolation": None,
        "ramp_ratio": 0.2,
        "input_max": 1,
        "input_min": -1,
        "output_max": 0.05,
        "output_min": -0.05,
        "gripper": {"type": "GRIP"},
    }
    config["body_parts"] = {"right": arm}
    return config


def make_suite_env(
    task: TaskSpec,
    robot: str,
    *,
    reward_shaping: bool,
    control_freq: int,
    kp: float,
    offscreen: bool = False,
    camera: str = "frontview",
):
    """The raw robosuite env tvirl wraps: no renderer unless ``offscreen``, never robosuite's done.

    robosuite draws some model properties at construction from its ``rng`` (Lift's cube size),
    so the model is always built with ``seed=MODEL_SEED``: every process and every instance
    builds the same model. Episodes are seeded afterwards (:meth:`RobosuiteEnv.set_seed`).
    """
    import robosuite

    return robosuite.make(
        task.name,
        robots=robot,
        controller_configs=joint_position_controller_config(robot, kp),
        has_renderer=False,
        has_offscreen_renderer=offscreen,
        render_camera=camera,
        use_camera_obs=False,
        use_object_obs=True,
        ignore_done=True,
        hard_reset=False,
        reward_shaping=reward_shaping,
        control_freq=control_freq,
        seed=MODEL_SEED,
        **task.env_kwargs,
    )


class RobosuiteEnv(EnvBase):
    """A robosuite task (see :data:`tvirl.envs.tasks.TASKS`) with joint-velocity actions.

    Args:
        task: task name, e.g. ``"Lift"`` or ``"PickPlaceCan"``.
        robot: robot name (``"Sawyer"``).
        max_steps: episode length; reaching it sets ``truncated`` (``None``: never).
        reward_shaping: robosuite's shaped reward if True, its sparse success reward otherwise.
        max_joint_velocity: rad/s commanded by an action of 1.
        control_freq: control steps per simulated second (dt = 1 / control_freq).
        kp: stiffness of the underlying joint position controller.
        terminate_on_success: if True, success sets ``terminated`` (and ends the episode).
        offscreen: build robosuite's offscreen renderer so :meth:`render_frame` works.
        camera, image_size: camera name and square frame size for :meth:`render_frame`.
        seed: initial seed (``set_seed`` can reseed later).
    """

    batch_locked = True

    def __init__(
        self,
        task: str = "Lift",
        robot: str = "Sawyer",
        *,
        max_steps: int | None = 500,
        reward_shaping: bool = True,
        max_joint_velocity: float = 1.0,
        control_freq: int = 20,
        kp: float = 150.0,
        terminate_on_success: bool = False,
        offscreen: bool = False,
        camera: str = "frontview",
        image_size: int = 128,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.task_spec = get_task(task)
        self.robot = check_robot(robot)
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps}")
        if max_joint_velocity <= 0:
            raise ValueError(f"max_joint_velocity must be > 0 rad/s, got {max_joint_velocity}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.max_steps = max_steps
        self.max_joint_velocity = float(max_joint_velocity)
        self.terminate_on_success = terminate_on_success
        self.camera = camera
        self.image_size = image_size
        self.env_kwargs = {
            "reward_shaping": reward_shaping, "control_freq": control_freq, "kp": kp,
            "offscreen": offscreen, "camera": camera,
        }
        self._env = make_suite_env(self.task_spec, robot, **self.env_kwargs)
        self.dt = float(self._env.control_timestep)
        # velocity feed-forward: the PD steady-state lag of a ramp is kd/kp * v
        self._lead = 2.0 / np.sqrt(kp)
        self._setup_indices()
        self._unblock_base_joint()
        obs = self._env.reset()
        self._make_specs(obs)
        self._set_seed(seed)  # after the spec probe: the first reset is the seed's episode
        self._q_ref = self._joint_pos()
        self.last_suite_obs = obs
        self._step_count = 0

    # ----------------------------------------------------------------- setup
    def _setup_indices(self) -> None:
        robot = self._env.robots[0]
        model = self._env.sim.model
        self._arm_qpos = np.asarray(robot._ref_joint_pos_indexes)
        arm_joint_ids = [model.joint_name2id(n) for n in robot.robot_joints]
        limits = model.jnt_range[arm_joint_ids].copy()
        self._q_low, self._q_high = limits[:, 0], limits[:, 1]
        left, right = robot.gripper["right"].joints  # Sawyer: l_finger, r_finger
        self._finger_qpos = [model.get_joint_qpos_addr(left), model.get_joint_qpos_addr(right)]
        (l_lo, l_hi), (r_lo, r_hi) = model.jnt_range[model.joint_name2id(left)], model.jnt_range[
            model.joint_name2id(right)
        ]
        self._grip_lo, self._grip_hi = r_lo - l_hi, r_hi - l_lo

    def _unblock_base_joint(self) -> None:
        """Stop the Sawyer's link0 colliding with its own base (which pins joint 0 in robosuite 1.5.2).

        The two geoms are not parent/child bodies, so MuJoCo's parent filter misses the pair and
        a permanent contact holds joint 0 still; the base geom touches nothing else reachable.
        """
        model = self._env.sim.model
        for name in ("robot0_base_col",):
            if name in model.geom_names:
                gid = model.geom_name2id(name)
                model.geom_contype[gid] = 0
                model.geom_conaffinity[gid] = 0

    def _make_specs(self, obs: dict) -> None:
        f32 = torch.float32
        self.observation_spec = Composite(
            observation=Unbounded(shape=(ACTION_DIM,), dtype=f32, device=self.device),
            robot_state=Unbounded(
                shape=obs["robot0_proprio-state"].shape, dtype=f32, device=self.device
            ),
            object_state=Unbounded(shape=obs["object-state"].shape, dtype=f32, device=self.device),
            task=Categorical(n=len(TASKS), shape=(), dtype=torch.int64, device=self.device),
            success=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=f32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )

    # ---------------------------------------------------------------- access
    @property
    def step_count(self) -> int:
        """Steps taken since the last reset."""
        return self._step_count

    @property
    def suite_env(self):
        """The wrapped robosuite environment (its ``sim`` is what the experts read)."""
        return self._env

    def _joint_pos(self) -> np.ndarray:
        return self._env.sim.data.qpos[self._arm_qpos].copy()

    def gripper_value(self) -> float:
        """Right minus left finger opening rescaled to [-1, 1] (-1 fully open, +1 closed)."""
        q = self._env.sim.data.qpos
        diff = q[self._finger_qpos[1]] - q[self._finger_qpos[0]]
        return float(2.0 * (diff - self._grip_lo) / (self._grip_hi - self._grip_lo) - 1.0)

    def joint_state(self) -> np.ndarray:
        """The 8-dim ``observation``: 7 joint positions + gripper value."""
        return np.append(self._joint_pos(), self.gripper_value()).astype(np.float32)

    def is_success(self) -> bool:
        return bool(self._env._check_success())

    def _observation(self, obs: dict) -> dict:
        to = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)
        return {
            "observation": to(self.joint_state()),
            "robot_state": to(obs["robot0_proprio-state"]),
            "object_state": to(obs["object-state"]),
            "task": torch.tensor(self.task_spec.task_id, dtype=torch.int64, device=self.device),
            "success": torch.tensor([self.is_success()], device=self.device),
        }

    # ------------------------------------------------------------- dynamics
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._env.reset()
        # robosuite's reset returns the object-to-eef observables as zeros (their sensors read
        # the eef pose from a cache filled later in the same pass); a second pass fills them
        obs = self._env._get_observations(force_update=True)
        self.last_suite_obs = obs
        self._q_ref = self._joint_pos()
        self._step_count = 0
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {**self._observation(obs), "done": false, "terminated": false.clone(),
             "truncated": false.clone()},
            batch_size=(),
            device=self.device,
        )

    def to_suite_action(self, action: np.ndarray) -> np.ndarray:
        """Map a [-1, 1] joint-velocity action to robosuite's absolute joint target + gripper."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"{self.task_spec.name}: action has shape {tuple(action.shape)}; expected "
                f"({ACTION_DIM},) = {ARM_DOF} joint velocities + 1 gripper, in [-1, 1]"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(
                f"{self.task_spec.name}: action has a non-finite value at index "
                f"{int(np.argwhere(~np.isfinite(action))[0, 0])}: {action.tolist()}"
            )
        action = np.clip(action, -1.0, 1.0)
        velocity = action[:ARM_DOF] * self.max_joint_velocity
        q = self._joint_pos()
        # integrate the reference, keep it within joint limits and near the arm (no windup on contact)
        q_ref = np.clip(self._q_ref + velocity * self.dt, self._q_low, self._q_high)
        self._q_ref = np.clip(q_ref, q - 0.25, q + 0.25)
        target = self._q_ref + self._lead * velocity
        return np.append(target, action[ARM_DOF])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        obs, reward, _, _ = self._env.step(self.to_suite_action(action))
        self.last_suite_obs = obs
        self._step_count += 1
        out = self._observation(obs)
        success = bool(out["success"])
        truncated = self.max_steps is not None and self._step_count >= self.max_steps
        terminated = self.terminate_on_success and success
        flag = lambda b: torch.tensor([b], dtype=torch.bool, device=self.device)
        out.update(
            reward=torch.tensor([reward], dtype=torch.float32, device=self.device),
            done=flag(terminated or truncated),
            terminated=flag(terminated),
            truncated=flag(truncated and not terminated),
        )
        return TensorDict(out, batch_size=(), device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        """Reseed robosuite's generator, which its placement samplers and robot reset draw from."""
        rng = np.random.default_rng(seed)
        self._env.rng = rng
        stack = [self._env.placement_initializer]
        while stack:
            sampler = stack.pop()
            if sampler is None:
                continue
            sampler.rng = rng
            stack.extend(getattr(sampler, "samplers", {}).values())

    # ------------------------------------------------------------- rendering
    def render_frame(self, camera: str | None = None) -> np.ndarray:
        """An RGB uint8 frame [H, W, 3] from the offscreen renderer (build with ``offscreen=True``)."""
        if not self.env_kwargs["offscreen"]:
            raise RuntimeError("render_frame needs RobosuiteEnv(..., offscreen=True) (and MUJOCO_GL=egl)")
        frame = self._env.sim.render(
            width=self.image_size, height=self.image_size, camera_name=camera or self.camera
        )
        return np.ascontiguousarray(frame[::-1])

    def close(self, *, raise_if_closed: bool = True) -> None:
        env = getattr(self, "_env", None)
        if env is not None:
            env.close()
        super().close(raise_if_closed=raise_if_closed)
