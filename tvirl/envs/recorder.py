"""Write expert episodes to an hdf5 file in the robomimic layout, atomically.

Layout (robomimic's, plus tvirl extensions the ``robosuite`` reader understands):

- ``data`` attrs ``total`` (number of samples), ``env_args`` (JSON: ``env_name``, ``type``,
  ``env_kwargs``), ``task`` (int id of :mod:`tvirl.envs.tasks`), ``skills`` (JSON list of
  skill names, index = id);
- ``data/demo_<k>`` attrs ``num_samples``, ``task``, ``seed``; datasets ``obs/<key>`` and
  ``next_obs/<key>`` (T rows: s_0..s_{T-1} and s_1..s_T), ``actions`` (T, 8), ``rewards`` (T,),
  ``dones`` (T,), ``states`` (T, nq+nv+1: MuJoCo states for replay), ``skill_id`` (T,) int64,
  the ground-truth phase of each step (evaluation only), and ``expert_actions`` (T, 8), the
  expert's commands before any execution noise (equal to ``actions`` without noise; the BC
  label of a DART-style collection); ``data`` attr ``command_noise`` (the noise std, 0 for none).

The file is written under a temporary name in the same folder and moved into place with
``os.replace`` when the recorder closes without error, so an interrupted collection never
leaves a half-written file at ``path``; an existing ``path`` is refused unless ``overwrite``.
"""

from __future__ import annotations

import inspect
import json
import os
import tempfile
from pathlib import Path

import h5py
import numpy as np

from tvirl.envs.robosuite_env import RobosuiteEnv
from tvirl.envs.rollout import Episode
from tvirl.envs.tasks import SKILLS, get_task


def env_args(task: str, env_kwargs: dict | None = None) -> dict:
    """robomimic's ``env_args`` for ``RobosuiteEnv(task, **env_kwargs)`` (its defaults filled in)."""
    params = inspect.signature(RobosuiteEnv.__init__).parameters
    kwargs = {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}
    kwargs.update(env_kwargs or {})
    kwargs.pop("task", None)
    kwargs.pop("device", None)
    kwargs.pop("seed", None)
    import robosuite

    return {
        "env_name": get_task(task).name,
        "env_version": robosuite.__version__,
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_kwargs": {
            **kwargs,
            "ignore_done": True,
            "use_camera_obs": False,
            "controller": "tvirl joint velocity: JOINT_POSITION (absolute) tracking q_ref += v*dt",
        },
        "tvirl_env": "tvirl.envs.RobosuiteEnv",
    }


class DemoRecorder:
    """Context manager collecting :class:`~tvirl.envs.rollout.Episode` s into one hdf5 file.

    >>> with DemoRecorder("demos.hdf5", env_args(env)) as rec:   # doctest: +SKIP
    ...     rec.add(episode)
    """

    def __init__(
        self, path: str | os.PathLike, env_args: dict, overwrite: bool = False, command_noise: float = 0.0
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(
                f"{self.path} already exists; refusing to replace it (pass overwrite=true)"
            )
        if self.path.is_dir():
            raise IsADirectoryError(f"{self.path} is a folder; expected an .hdf5 file path")
        self.env_args = env_args
        self.command_noise = float(command_noise)
        self.num_demos = 0
        self.total = 0
        self._task: int | None = None
        self._tmp: Path | None = None
        self._file: h5py.File | None = None

    def __enter__(self) -> DemoRecorder:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        self._tmp = Path(tmp)
        self._file = h5py.File(self._tmp, "w")
        self._file.create_group("data")
        return self

    def add(self, episode: Episode) -> str:
        """Append one episode as ``data/demo_<k>``; return the group name."""
        if self._file is None:
            raise RuntimeError("DemoRecorder.add outside its `with` block")
        if self._task is not None and episode.task_id != self._task:
            raise ValueError(
                f"episode of task {episode.task} (id {episode.task_id}) in a file of task id "
                f"{self._task}; record one task per file"
            )
        self._task = episode.task_id
        name = f"demo_{self.num_demos}"
        g = self._file["data"].create_group(name)
        t = episode.num_steps
        for key, value in episode.obs.items():
            if value.shape[0] != t + 1:
                raise ValueError(f"{name}: obs '{key}' has {value.shape[0]} rows; expected {t + 1}")
            g.create_dataset(f"obs/{key}", data=value[:-1])
            g.create_dataset(f"next_obs/{key}", data=value[1:])
        dones = np.zeros(t, dtype=np.int64)
        dones[-1] = 1
        g.create_dataset("actions", data=episode.actions)
        if episode.expert_actions is not None:
            g.create_dataset("expert_actions", data=episode.expert_actions)
        g.create_dataset("rewards", data=episode.rewards)
        g.create_dataset("dones", data=dones)
        g.create_dataset("states", data=episode.states)
        g.create_dataset("skill_id", data=episode.skill_id.astype(np.int64))
        g.attrs["num_samples"] = t
        g.attrs["task"] = episode.task_id
        g.attrs["seed"] = episode.seed
        self.num_demos += 1
        self.total += t
        return name

    def __exit__(self, exc_type, exc, tb) -> None:
        f, tmp = self._file, self._tmp
        self._file = None
        try:
            if exc_type is None:
                data = f["data"]
                data.attrs["total"] = self.total
                data.attrs["env_args"] = json.dumps(self.env_args)
                data.attrs["command_noise"] = self.command_noise
                data.attrs["task"] = -1 if self._task is None else self._task
                data.attrs["skills"] = json.dumps(list(SKILLS))
            f.close()
            if exc_type is None:
                umask = os.umask(0)
                os.umask(umask)
                os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600
                os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)  # gone after a successful replace; removed otherwise
