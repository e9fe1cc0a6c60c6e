"""Reader of robosuite / RoboTurk demonstration files (``demo.hdf5`` + ``models/``).

Layout (robosuite v0.1 as in the RoboTurk pilot release, and robosuite >= 1.4):
``data`` attrs ``env``, ``repository_version``, ``date``, ``time``; groups ``data/demo_<k>``
with attr ``model_file`` (a file name inside ``models/`` next to the hdf5 in old files, the
whole MJCF XML string in new ones) and dataset ``states`` = flattened MjSim state
``[time, qpos, qvel]``; old files also hold ``joint_velocities`` and ``gripper_actuations``.

The state follows the paper: the arm joints plus one gripper value per arm (see
:mod:`tvirl.data.readers.robot_layout`), columns found from the joint names of the model.
Actions are the recorded joint velocities + gripper actuations where present, else ``None``
(``state_difference_actions`` derives them; robosuite >= 1.4's ``actions`` are controller
commands in end-effector space, not joint space, so they are not used). A folder of several
task files (the pilot's ``bins-*/demo.hdf5``, ``pegs-*/demo.hdf5``) gives one multi-task
dataset with task ids from :mod:`tvirl.data.readers.tasks`.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import mujoco
import numpy as np

from tvirl.data.contract import DataValidationError, SourceData, Trajectory
from tvirl.data.readers.common import read_items, sorted_names
from tvirl.data.readers.hdf5io import attr_str, demo_names, open_hdf5, read_array
from tvirl.data.readers.mjcf import MjcfLayout, parse_mjcf
from tvirl.data.readers.replay import body_poses, kinematic_model
from tvirl.data.readers.robot_layout import RobotLayout, robot_layout
from tvirl.data.readers.tasks import task_name, task_table
from tvirl.data.sources import register_source


def _task_files(path: Path) -> list[Path]:
    if path.is_dir():
        if (path / "demo.hdf5").is_file():
            return [path / "demo.hdf5"]
        files = [p for p in path.rglob("*.hdf5")]
        if not files:
            raise DataValidationError(f"{path}: folder holds no .hdf5 demonstration files")
        return [path / name for name in sorted_names(str(p.relative_to(path)) for p in files)]
    return [path]


def _model_xml(group: h5py.Group, file: Path, where: str) -> str:
    model_file = attr_str(group, "model_file")
    if model_file is None:
        raise DataValidationError(f"{where}: missing attribute 'model_file'")
    if model_file.lstrip().startswith("<"):
        return model_file  # robosuite >= 1.4: the XML itself
    model_path = file.parent / "models" / model_file
    if not model_path.is_file():
        raise DataValidationError(
            f"{where}: model_file '{model_file}' not found at {model_path}; expected the "
            "models/ folder next to the hdf5 (robosuite v0.1 / RoboTurk layout)"
        )
    return model_path.read_text()


class _FileReader:
    """Reads the demos of one file; keeps the model layout found for the first demo."""

    def __init__(self, file: Path, f: h5py.File, options: dict, tasks: dict[str, int]) -> None:
        self.file, self.f, self.options = file, f, options
        self.env = attr_str(f["data"], "env", "")
        self.task = tasks[task_name(self.env)]
        self.robot: RobotLayout | None = None
        self.context_names: list[str] = []
        self.context_note = "not requested"
        self.frame_rates: list[tuple[int, float]] = []  # (steps, seconds) per demo

    def frame_rate(self) -> float | None:
        """Mean recording rate: steps per second of the states' time column over all demos."""
        if not self.frame_rates:
            return None
        steps, seconds = np.sum(self.frame_rates, axis=0)
        return round(float(steps / seconds), 6)

    def _context(self, xml: str, layout: MjcfLayout, qpos: np.ndarray) -> np.ndarray | None:
        objects = [j for j in layout.joints if j.type == "free"]
        obj = [qpos[:, j.qpos_adr : j.qpos_adr + 7] for j in objects]
        names = [f"{j.name}.{c}" for j in objects for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        grippers = [g.body for g in self.robot.grippers]
        try:
            robot = body_poses(kinematic_model(xml), qpos, grippers)
            names = [f"{b}.{c}" for b in grippers for c in ("x", "y", "z", "qw", "qx", "qy", "qz")] + names
            obj = [robot] + obj
            self.context_note = (
                f"robot state: pose of {grippers} by MuJoCo {mujoco.__version__} forward kinematics "
                f"of the recorded qpos; object state: free-joint poses of {[j.name for j in objects]}"
            )
        except ValueError as err:
            self.context_note = (
                f"object state only (free-joint poses of {[j.name for j in objects]}); robot state "
                f"unavailable: the model does not compile in MuJoCo {mujoco.__version__}: {err}"
            )
        self.context_names = names
        return np.concatenate(obj, axis=1) if obj else None

    def read(self, demo: str) -> Trajectory:
        where = f"{self.file}: data/{demo}"
        group = self.f["data"][demo]
        xml = _model_xml(group, self.file, where)
        layout = parse_mjcf(xml, where)
        states = read_array(group, "states", where, ndim=2)
        if states.shape[1] != 1 + layout.nq + layout.nv:
            raise DataValidationError(
                f"{where}: dataset 'states' has {states.shape[1]} columns; expected "
                f"1 + nq + nv = {1 + layout.nq + layout.nv} (time, qpos, qvel of the model)"
            )
        qpos = states[:, 1 : 1 + layout.nq]
        if states.shape[0] > 1 and states[-1, 0] > states[0, 0]:
            self.frame_rates.append((states.shape[0] - 1, states[-1, 0] - states[0, 0]))
        robot = robot_layout(layout, where, self.options["arm_joints"], self.options["gripper_joints"])
        if self.robot is not None and robot.names != self.robot.names:
            raise DataValidationError(
                f"{where}: robot joints {robot.names} differ from the file's first demo {self.robot.names}"
            )
        self.robot = robot
        action = None
        if "joint_velocities" in group and "gripper_actuations" in group:
            jv = read_array(group, "joint_velocities", where, ndim=2)
            ga = read_array(group, "gripper_actuations", where, ndim=2)
            for key, arr in (("joint_velocities", jv), ("gripper_actuations", ga)):
                if arr.shape[0] != states.shape[0]:
                    raise DataValidationError(
                        f"{where}: dataset '{key}' has {arr.shape[0]} rows; expected "
                        f"{states.shape[0]} (one per row of 'states')"
                    )
            action = np.concatenate([jv, ga], axis=1)[:-1].astype(np.float32)
        context = self._context(xml, layout, qpos) if self.options["context"] else None
        return Trajectory(
            observation=robot.state(qpos).astype(np.float32),
            action=action,
            context=None if context is None else context.astype(np.float32),
            task=self.task,
            source=where,
            extras={"env": self.env},
        )


def _pad_context(trajs: list[Trajectory]) -> int:
    """Zero-pad context to the widest one (tasks with fewer objects); return that width."""
    width = max((t.context.shape[1] for t in trajs if t.context is not None), default=0)
    for i, t in enumerate(trajs):
        if t.context is not None and t.context.shape[1] < width:
            pad = np.zeros((t.num_states, width - t.context.shape[1]), np.float32)
            trajs[i] = t.replace(context=np.concatenate([t.context, pad], axis=1))
    return width


@register_source("roboturk")
def read_roboturk(
    path: str,
    strict: bool = True,
    context: bool = True,
    arm_joints: list[str] | None = None,
    gripper_joints: list[str] | None = None,
) -> SourceData:
    """Read a robosuite/RoboTurk ``demo.hdf5`` (or a folder of task files) into trajectories."""
    options = {"context": context, "arm_joints": arm_joints, "gripper_joints": gripper_joints}
    trajs: list[Trajectory] = []
    skipped: list[str] = []
    files_info = []
    names: list[str] | None = None
    notes = set()
    files = _task_files(Path(path))
    envs = {}
    for file in files:  # every file's env first: one task table for the whole dataset
        with open_hdf5(file) as f:
            demo_names(f, str(file))  # a file without data/demo_<k> groups: its own error first
            envs[file] = attr_str(f["data"], "env", "")
        task_table([envs[file]], str(file))  # a file without an env name: an error naming it
    tasks = task_table(envs.values(), str(path))
    for file in files:
        with open_hdf5(file) as f:
            reader = _FileReader(file, f, options, tasks)
            demos = demo_names(f, str(file))
            got = read_items(
                demos, reader.read, strict, skipped, lambda d, file=file: f"{file}: data/{d}", desc=file.name
            )
            trajs += got
            if reader.robot is not None:
                if names is not None and reader.robot.names != names:
                    raise DataValidationError(
                        f"{file}: robot joints {reader.robot.names} differ from earlier files' {names}"
                    )
                names = reader.robot.names
            notes.add(reader.context_note)
            data = f["data"]
            files_info.append(
                {
                    "file": str(file),
                    "env": reader.env,
                    "task": reader.task,
                    "version": attr_str(data, "repository_version"),
                    "date": attr_str(data, "date"),
                    "time": attr_str(data, "time"),
                    "num_demos": len(got),
                    "context_names": reader.context_names,
                    "frame_rate_hz": reader.frame_rate(),
                }
            )
    if not trajs:
        raise DataValidationError(f"{path}: no readable demonstrations (skipped: {skipped})")
    width = _pad_context(trajs) if context else 0
    info = {
        "source": "roboturk",
        "files": files_info,
        "env": sorted({fi["env"] for fi in files_info}),
        "tasks": sorted({fi["task"] for fi in files_info}),
        "task_ids": tasks,  # env name -> task id (robosuite's fixed ids; others from len(TASK_IDS) on)
        "observation_names": names,
        "actions": "joint_velocities + gripper_actuations"
        if trajs[0].action is not None
        else "none recorded",
        "context": "; ".join(sorted(notes)) if context else "unavailable: context=False",
        "context_dim": width,
        "frame_rate_hz": files_info[0]["frame_rate_hz"],  # mean, from the states' time column
    }
    return SourceData(trajectories=trajs, info=info, skipped=skipped)
