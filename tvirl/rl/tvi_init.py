"""Initialising downstream policies from offline artefacts: a TVI checkpoint and its dataset.

Everything here checks the artefact against the env *before* training: state/action dims,
the task context (dims and task id), the task and control rate the demonstrations were
recorded at, and the dataset the normalisation statistics come from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from tvirl.checkpoint import load_tvi
from tvirl.data.storage import DemonstrationDataset
from tvirl.modules import HighLevelPolicy, LowLevelPolicy, TVIModelConfig
from tvirl.modules.segmental import OptionDecoder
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
    """η and π rebuilt from a checkpoint, its dataset, the units map and the model config.

    ``pi`` is the paper's recurrent π (``model.estimator=reinforce``, run by
    :class:`~tvirl.rl.HierarchicalActor`) or the exact estimator's option model (run by
    :class:`~tvirl.rl.SegmentalActor`); :attr:`exact` tells which. ``q``: the variational network
    (its MAP options of the demos set :class:`~tvirl.rl.OptionGoals`)."""

    eta: HighLevelPolicy
    pi: LowLevelPolicy | OptionDecoder
    joint_map: JointSpaceMap
    dataset: DemonstrationDataset
    model: TVIModelConfig
    path: Path
    q: nn.Module | None = None

    @property
    def exact(self) -> bool:
        return self.model.estimator == "exact"


def load_tvi_init(path: str | Path, env: EnvSignature, map_location: str | torch.device = "cpu") -> TVIInit:
    """Rebuild η and π (a recurrent π writing :data:`PI_DELTA`, or the exact estimator's option
    model) from a TVI checkpoint checked against ``env``: dims, task context, task id, dataset."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"TVI checkpoint {path} does not exist (give a run dir or its checkpoint.pt)")
    try:
        tvi = load_tvi(path, map_location, action_key=PI_DELTA)
    except ValueError as err:
        raise IncompatibleCheckpointError(str(err)) from err
    model = tvi.config
    for name, want in (("state_dim", env.state_dim), ("action_dim", env.action_dim),
                       ("context_dim", env.context_dim)):
        if getattr(model, name) != want:
            raise IncompatibleCheckpointError(
                f"{path}: the model's {name} is {getattr(model, name)}, the {env.task} env gives {want}"
                + (" (robot_state + object_state: the task context differs)" if name == "context_dim" else ""))
    if model.num_tasks and env.task_id >= model.num_tasks:
        raise IncompatibleCheckpointError(
            f"{path}: η knows {model.num_tasks} task ids, the {env.task} env has task id {env.task_id}")
    try:
        dataset = tvi.dataset.open()
    except (FileNotFoundError, ValueError) as err:
        raise IncompatibleCheckpointError(
            f"{path}: its dataset (needed for the normalisation statistics) cannot be opened: {err}") from err
    joint_map = check_dataset(dataset, env, f"checkpoint {path}")
    return TVIInit(tvi.eta, tvi.pi, joint_map, dataset, model, path, tvi.q)
