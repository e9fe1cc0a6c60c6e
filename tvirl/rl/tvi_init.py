"""Initialising downstream policies from offline artefacts: a TVI checkpoint and its dataset.

Everything here checks the artefact against the env *before* training: state/action dims,
the task context (dims and task id), the task and control rate the demonstrations were
recorded at, and the dataset the normalisation statistics come from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from tvirl.checkpoint import load_checkpoint
from tvirl.data.storage import DemonstrationDataset, load_dataset
from tvirl.modules import HighLevelPolicy, LowLevelPolicy, make_tvi_modules
from tvirl.rl.actors import PI_DELTA
from tvirl.rl.normalization import JointSpaceMap


class IncompatibleCheckpointError(ValueError):
    """A checkpoint or dataset that does not fit the env it is used in."""


@dataclass(frozen=True)
class EnvSignature:
    """What an offline artefact must agree with: the env's dims, task and rates."""

    task: str
    task_id: int
    state_dim: int
    action_dim: int
    context_dim: int
    control_freq: float
    max_joint_velocity: float
    gripper_step: float = 0.1
    robot_state_dim: int = 0  # the first robot_state_dim context entries are the robot's, the rest the objects'


def check_dataset(dataset: DemonstrationDataset, env: EnvSignature, label: str) -> JointSpaceMap:
    """The dataset's units map, after checking its dims, task and frame rate against ``env``."""
    meta = dataset.metadata
    where = f"{label} (dataset '{dataset.dataset_id}' at {dataset.data_path})"
    for name, have, want in (("observation_dim", meta["observation_dim"], env.state_dim),
                             ("action_dim", meta["action_dim"], env.action_dim)):
        if have != want:
            raise IncompatibleCheckpointError(f"{where}: {name} is {have}, the {env.task} env has {want}")
    info = meta.get("source_info", {})
    if info.get("env") not in (None, env.task):
        raise IncompatibleCheckpointError(f"{where}: demonstrations of task {info['env']!r}, the env runs {env.task!r}")
    rate = info.get("frame_rate_hz")
    if rate is not None and abs(float(rate) - env.control_freq) > 1e-6:
        raise IncompatibleCheckpointError(
            f"{where}: recorded at {rate} Hz, the env steps at control_freq={env.control_freq} Hz")
    return JointSpaceMap.from_preprocessing(
        meta["preprocessing"], state_dim=env.state_dim, control_freq=env.control_freq,
        max_joint_velocity=env.max_joint_velocity, gripper_step=env.gripper_step)


@dataclass
class TVIInit:
    """η and π rebuilt from a checkpoint, its dataset, the units map and the model kwargs."""

    eta: HighLevelPolicy
    pi: LowLevelPolicy
    joint_map: JointSpaceMap
    dataset: DemonstrationDataset
    model: dict
    path: Path


def checkpoint_data_config(state: dict, path: Path) -> dict:
    """The data config a TVI checkpoint was trained on (recipe config, else the stored request)."""
    config = state.get("config", {})
    data = config.get("recipe", {}).get("data")
    if data:
        return dict(data)
    dataset = config.get("dataset")
    if not dataset:
        raise IncompatibleCheckpointError(f"{path}: the checkpoint names no dataset (config['dataset'])")
    return {"name": dataset["name"], **dataset["request"]}


def load_tvi_init(path: str | Path, env: EnvSignature, map_location: str | torch.device = "cpu") -> TVIInit:
    """Rebuild η and π (π writing :data:`PI_DELTA`) from a TVI checkpoint checked against ``env``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"TVI checkpoint {path} does not exist (give a run dir or its checkpoint.pt)")
    state = load_checkpoint(path, map_location)
    if "modules" not in state or "model" not in state.get("config", {}):
        raise IncompatibleCheckpointError(f"{path} is not a TVI checkpoint (expected 'modules' and config['model'])")
    model = dict(state["config"]["model"])
    for name, want in (("state_dim", env.state_dim), ("action_dim", env.action_dim),
                       ("context_dim", env.context_dim)):
        if model.get(name, 0) != want:
            raise IncompatibleCheckpointError(
                f"{path}: the model's {name} is {model.get(name, 0)}, the {env.task} env gives {want}"
                + (" (robot_state + object_state: the task context differs)" if name == "context_dim" else ""))
    if model.get("num_tasks", 0) and env.task_id >= model["num_tasks"]:
        raise IncompatibleCheckpointError(
            f"{path}: η knows {model['num_tasks']} task ids, the {env.task} env has task id {env.task_id}")
    try:
        dataset = load_dataset(checkpoint_data_config(state, path))
    except (FileNotFoundError, ValueError) as err:
        raise IncompatibleCheckpointError(
            f"{path}: its dataset (needed for the normalisation statistics) cannot be opened: {err}") from err
    joint_map = check_dataset(dataset, env, f"checkpoint {path}")
    _, pi, eta = make_tvi_modules(**model, action_key=PI_DELTA)
    pi.load_state_dict(state["modules"]["pi"])
    eta.load_state_dict(state["modules"]["eta"])
    return TVIInit(eta, pi, joint_map, dataset, model, path)
