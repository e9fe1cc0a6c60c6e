"""Readers of robomimic-layout hdf5 files: ``robomimic`` and tvirl's own ``robosuite`` recordings.

robomimic layout: ``data`` attrs ``total`` and ``env_args`` (JSON: ``env_name``,
``env_version``, ``type``, ``env_kwargs``); groups ``data/demo_<k>`` with ``obs/<key>``,
``next_obs/<key>`` (T rows each), ``actions`` (T, Da), ``rewards``, ``dones`` (T,);
``mask/<filter>`` datasets list demo names (e.g. ``train`` / ``valid``).

Row t of ``actions`` moves ``obs[t]`` to ``next_obs[t]``, so the trajectory's states are the
T observations followed by the last ``next_obs`` (T + 1 states, T actions, T rewards); without
``next_obs`` the last action is dropped. The file's train/valid filter becomes
``info["split"] = {"train": [...], "test": [...]}`` (indices into the trajectories), which
the storage layer uses instead of a random split.

tvirl's scripted-expert recorder writes the same layout (source ``robosuite``) with state
keys ``obs/joint_pos`` (T, 7) and ``obs/gripper`` (T, 1), optional per-step ground-truth
phases ``skill_id`` (T,) (their names in the ``data`` attr ``skills``, JSON), a demo attr
``task``, context keys ``obs/robot_state``, ``obs/object_state``, and optional
``expert_actions`` (T, Da): the expert's intended commands where noise was added to the
executed ``actions`` (DART-style collection), read as ``Trajectory.expert_action``.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from tvirl.data.contract import DataValidationError, SourceData, Trajectory
from tvirl.data.readers.common import read_items
from tvirl.data.readers.hdf5io import attr_str, demo_names, open_hdf5, read_array
from tvirl.data.readers.tasks import task_name, task_table
from tvirl.data.sources import register_source

ROBOMIMIC_OBS_KEYS = ("robot0_joint_pos", "robot0_gripper_qpos")
ROBOMIMIC_CONTEXT_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "object")


def _mask(f: h5py.File, name: str, where: str) -> list[str] | None:
    if "mask" not in f or name not in f["mask"]:
        return None
    values = np.asarray(f["mask"][name][()]).reshape(-1)
    return [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in values]


def _stack(group: h5py.Group, sub: str, keys: list[str], where: str) -> np.ndarray:
    if sub not in group:
        raise DataValidationError(f"{where}: missing group '{sub}'; found {sorted(group.keys())}")
    cols = []
    for key in keys:
        arr = read_array(group[sub], key, f"{where}/{sub}")
        cols.append(arr.reshape(arr.shape[0], -1))
    rows = {c.shape[0] for c in cols}
    if len(rows) > 1:
        raise DataValidationError(
            f"{where}: {sub} keys {keys} have different lengths {[c.shape[0] for c in cols]}"
        )
    return np.concatenate(cols, axis=1)


class _Reader:
    def __init__(self, file: Path, f: h5py.File, opts: dict) -> None:
        self.file, self.f, self.opts = file, f, opts
        env_args = attr_str(f["data"], "env_args")
        try:
            self.env_args = json.loads(env_args) if env_args else {}
        except json.JSONDecodeError as err:
            raise DataValidationError(f"{file}: data attr 'env_args' is not JSON: {err}") from err
        self.env = self.env_args.get("env_name") or attr_str(f["data"], "env", "")

    def task_ids(self) -> dict[str, int]:
        """The file's env name -> task id (see :func:`~tvirl.data.readers.tasks.task_table`)."""
        return task_table([self.env], str(self.file))

    def read(self, demo: str) -> Trajectory:
        where = f"{self.file}: data/{demo}"
        g = self.f["data"][demo]
        obs = _stack(g, "obs", self.opts["obs_keys"], where)
        n = obs.shape[0]
        has_next = "next_obs" in g and all(k in g["next_obs"] for k in self.opts["obs_keys"])
        if has_next:
            nxt = _stack(g, "next_obs", self.opts["obs_keys"], where)
            if nxt.shape != obs.shape:
                raise DataValidationError(
                    f"{where}: next_obs has shape {nxt.shape}; expected {obs.shape} like obs"
                )
            obs = np.concatenate([obs, nxt[-1:]], axis=0)
        steps = n if has_next else n - 1  # number of transitions
        per_step = {}
        for key in ("actions", "rewards", "expert_actions"):
            if key in g and (key != "actions" or self.opts["use_actions"]):
                arr = read_array(g, key, where)
                if arr.shape[0] != n:
                    raise DataValidationError(
                        f"{where}: dataset '{key}' has {arr.shape[0]} rows; expected {n} (one per obs)"
                    )
                per_step[key] = arr.reshape(n, -1)[:steps]
        context = None
        ckeys = [k for k in self.opts["context_keys"] if k in g["obs"]]
        if ckeys:
            context = _stack(g, "obs", ckeys, where)
            if has_next and all(k in g["next_obs"] for k in ckeys):
                context = np.concatenate([context, _stack(g, "next_obs", ckeys, where)[-1:]])
            elif has_next:
                context = np.concatenate([context, context[-1:]])
        skill = None
        if "skill_id" in g:
            skill = read_array(g, "skill_id", where).astype(np.int64).reshape(-1)
            if skill.shape[0] == n and has_next:
                skill = np.concatenate([skill, skill[-1:]])  # the appended state keeps its phase
        task = int(g.attrs["task"]) if "task" in g.attrs else self.task_ids()[task_name(self.env)]
        reward = per_step.get("rewards")
        return Trajectory(
            observation=obs.astype(np.float32),
            action=None if "actions" not in per_step else per_step["actions"].astype(np.float32),
            reward=None if reward is None else reward[:, 0].astype(np.float32),
            expert_action=per_step["expert_actions"].astype(np.float32) if "expert_actions" in per_step else None,
            context=None if context is None else context.astype(np.float32),
            skill_id=skill,
            task=task,
            source=where,
            extras={"demo": demo},
        )


def _observation_names(f: h5py.File, demo: str, keys: list[str]) -> list[str]:
    names = []
    for key in keys:
        width = int(np.prod(f["data"][demo]["obs"][key].shape[1:]))
        names += [key] if width == 1 else [f"{key}[{i}]" for i in range(width)]
    return names


def read_robomimic_layout(
    path: str,
    source: str,
    strict: bool,
    obs_keys: list[str],
    context_keys: list[str],
    use_actions: bool,
    filter_key: str | None,
    train_filter: str,
    test_filter: str,
) -> SourceData:
    """Read a robomimic-layout file; shared by the ``robomimic`` and ``robosuite`` sources."""
    file = Path(path)
    opts = {"obs_keys": list(obs_keys), "context_keys": list(context_keys), "use_actions": use_actions}
    skipped: list[str] = []
    with open_hdf5(file) as f:
        reader = _Reader(file, f, opts)
        demos = demo_names(f, str(file))
        if filter_key is not None:
            keep = _mask(f, filter_key, str(file))
            if keep is None:
                raise DataValidationError(f"{file}: no mask/{filter_key} filter in the file")
            demos = [d for d in demos if d in set(keep)]
        trajs = read_items(demos, reader.read, strict, skipped, lambda d: f"{file}: data/{d}", desc=file.name)
        if not trajs:
            raise DataValidationError(f"{file}: no readable demonstrations (skipped: {skipped})")
        read = [t.extras["demo"] for t in trajs]
        info = {
            "source": source,
            "file": str(file),
            "env": reader.env,
            "env_version": reader.env_args.get("env_version"),
            "env_type": reader.env_args.get("type"),
            "task_ids": {task_name(reader.env): int(trajs[0].task)} if reader.env else {},
            "date": attr_str(f["data"], "date"),
            "obs_keys": list(obs_keys),
            "observation_names": _observation_names(f, read[0], list(obs_keys)),
            "actions": "recorded 'actions'"
            if trajs[0].action is not None
            else "none (use state differences)",
            "context": f"obs keys {[k for k in context_keys if k in f['data'][read[0]]['obs']]}"
            if trajs[0].context is not None
            else f"unavailable: none of the context keys {list(context_keys)} is in the file",
            "has_skill_id": trajs[0].skill_id is not None,
            "skills": json.loads(attr_str(f["data"], "skills", "null")),  # as the synthetic source names them
            "frame_rate_hz": (reader.env_args.get("env_kwargs") or {}).get("control_freq"),
        }
        train, test = _mask(f, train_filter, str(file)), _mask(f, test_filter, str(file))
        if train is not None or test is not None:
            index = {d: i for i, d in enumerate(read)}
            train_idx = [index[d] for d in train or [] if d in index]
            test_idx = [index[d] for d in test or [] if d in index]
            if train is None:
                train_idx = [i for i in range(len(read)) if i not in set(test_idx)]
            if test is None:
                test_idx = [i for i in range(len(read)) if i not in set(train_idx)]
            info["split"] = {"train": sorted(train_idx), "test": sorted(test_idx)}
            info["split_source"] = f"mask/{train_filter} and mask/{test_filter} of the file"
    return SourceData(trajectories=trajs, info=info, skipped=skipped)


@register_source("robomimic")
def read_robomimic(
    path: str,
    strict: bool = True,
    obs_keys: list[str] = ROBOMIMIC_OBS_KEYS,
    context_keys: list[str] = ROBOMIMIC_CONTEXT_KEYS,
    use_actions: bool = True,
    filter_key: str | None = None,
    train_filter: str = "train",
    test_filter: str = "valid",
) -> SourceData:
    """Read a robomimic hdf5 (``obs_keys`` concatenated as the state; the file's split kept)."""
    return read_robomimic_layout(
        path, "robomimic", strict, obs_keys, context_keys, use_actions, filter_key, train_filter, test_filter
    )


@register_source("robosuite")
def read_robosuite_recording(
    path: str,
    strict: bool = True,
    obs_keys: list[str] = ("joint_pos", "gripper"),
    context_keys: list[str] = ("robot_state", "object_state"),
    use_actions: bool = True,
    filter_key: str | None = None,
    train_filter: str = "train",
    test_filter: str = "valid",
) -> SourceData:
    """Read a file of tvirl's scripted-expert recorder (robomimic layout + ``skill_id``, ``task``)."""
    return read_robomimic_layout(
        path, "robosuite", strict, obs_keys, context_keys, use_actions, filter_key, train_filter, test_filter
    )
