"""Demonstrations stored as a memory-mapped flat TensorDict: a TorchRL offline dataset.

A dataset is built once from a *request* (source name, path, reader parameters,
preprocessing, split) into ``<root>/<name>/`` and reopened from there, like torchrl's own
offline datasets (``torchrl/data/datasets/``). Building is atomic: data are written to a
temporary folder beside the target and moved into place only once complete, so an
interrupted or failed build leaves the previous dataset (if any) untouched and nothing
half-written under the dataset's name. For the same request the bytes written are the same.

The dataset *is* a :class:`~torchrl.data.TensorDictReplayBuffer` over single transitions
(pass e.g. ``sampler=SliceSampler(traj_key="episode", ...)`` for slices); whole-trajectory
[B, T] batches come from :class:`tvirl.data.sampler.TrajectoryBatcher`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.datasets import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers import ImmutableDatasetWriter, TensorStorage

from tvirl.data import contract as C
from tvirl.data.contract import SourceData, Trajectory, validate_trajectory
from tvirl.data.sources import read_source
from tvirl.data.split import split_trajectories
from tvirl.data.transforms import apply_preprocessing

try:
    import fcntl
except ImportError:  # Windows: builds are not serialised
    fcntl = None

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
STORAGE_DIR = "storage"


class DatasetNotFoundError(FileNotFoundError):
    """No stored dataset (or no source file) where one was expected."""


class DatasetMismatchError(ValueError):
    """A stored dataset was made from a different request than the one asked for."""


def data_root(root: str | Path | None = None) -> Path:
    """The folder that holds stored datasets: ``root``, ``$TVIRL_DATA_ROOT`` or ~/.cache/tvirl/datasets."""
    if root is not None:
        return Path(root).expanduser()
    env = os.environ.get("TVIRL_DATA_ROOT")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "tvirl" / "datasets"


def normalise_request(request: dict) -> dict:
    """A JSON-normal form of a build request (absolute path, plain types) for comparison."""
    request = json.loads(json.dumps(dict(request), sort_keys=True, default=str))
    if request.get("path"):
        request["path"] = str(Path(request["path"]).expanduser().resolve())
    return request


def _differences(stored: object, wanted: object, prefix: str = "") -> list[str]:
    if isinstance(stored, dict) and isinstance(wanted, dict):
        out = []
        for key in sorted(set(stored) | set(wanted)):
            out += _differences(stored.get(key), wanted.get(key), f"{prefix}{key}.")
        return out
    return [] if stored == wanted else [f"{prefix[:-1]}: stored {stored!r}, requested {wanted!r}"]


def trajectories_to_tensordict(trajectories: Sequence[Trajectory]) -> TensorDict:
    """Flatten trajectories into torchrl's TED layout, one row per transition."""
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "act", "rew", "ep", "task", "ctx", "next_ctx", "sid", "bnd", "exp", "evt")}
    has_ctx = all(t.context is not None for t in trajectories)
    has_skill = all(t.skill_id is not None for t in trajectories)
    has_expert = all(t.expert_action is not None for t in trajectories)
    has_event = all(t.command_event is not None for t in trajectories)
    for ep, traj in enumerate(trajectories):
        n = traj.num_states - 1
        rows["obs"].append(traj.observation[:-1])
        rows["next_obs"].append(traj.observation[1:])
        rows["act"].append(traj.action)
        rows["rew"].append(np.zeros(n) if traj.reward is None else traj.reward.reshape(n))
        rows["ep"].append(np.full(n, ep))
        rows["task"].append(np.full(n, traj.task))
        if has_ctx:
            rows["ctx"].append(traj.context[:-1])
            rows["next_ctx"].append(traj.context[1:])
        if has_skill:
            ids = np.asarray(traj.skill_id, dtype=np.int64)
            boundary = np.concatenate([[False], ids[1:] != ids[:-1]])
            rows["sid"].append(ids[:-1])
            rows["bnd"].append(boundary[:-1])
        if has_expert:
            rows["exp"].append(traj.expert_action)
        if has_event:
            rows["evt"].append(traj.command_event)

    def cat(key: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.concatenate(rows[key]), dtype=dtype)

    episode = cat("ep", torch.int64)
    num = episode.shape[0]
    is_init = torch.ones(num, dtype=torch.bool)
    is_init[1:] = episode[1:] != episode[:-1]
    done = torch.zeros(num, 1, dtype=torch.bool)
    done[:-1, 0] = episode[1:] != episode[:-1]
    done[-1, 0] = True
    data = {
        C.OBSERVATION: cat("obs", torch.float32),
        C.ACTION: cat("act", torch.float32),
        C.EPISODE: episode,
        C.IS_INIT: is_init,
        C.TASK: cat("task", torch.int64),
        C.NEXT: {
            C.OBSERVATION: cat("next_obs", torch.float32),
            C.REWARD: cat("rew", torch.float32).unsqueeze(-1),
            C.DONE: done,
            C.TERMINATED: done.clone(),
            C.TRUNCATED: torch.zeros_like(done),
        },
    }
    if has_ctx:
        data[C.CONTEXT] = cat("ctx", torch.float32)
        data[C.NEXT][C.CONTEXT] = cat("next_ctx", torch.float32)
    if has_skill:
        data["skill"] = {"id": cat("sid", torch.int64), "boundary": cat("bnd", torch.bool)}
    if has_expert:
        data["expert"] = {"action": cat("exp", torch.float32)}
    if has_event:
        data["command"] = {"event": cat("evt", torch.bool)}
    return TensorDict(data, batch_size=[num])


def _statistics(trajectories: Sequence[Trajectory]) -> dict:
    obs = np.concatenate([t.observation for t in trajectories])
    act = np.concatenate([t.action for t in trajectories])
    return {
        "observation": {"mean": obs.mean(0).tolist(), "std": obs.std(0).tolist()},
        "action": {"mean": act.mean(0).tolist(), "std": act.std(0).tolist()},
    }


def _prepare(source: SourceData, preprocessing: Sequence[dict], split: dict) -> tuple[list[Trajectory], dict]:
    """Split, preprocess and validate; returns final trajectories and metadata parts."""
    if not source.trajectories:
        raise C.DataValidationError("the source yielded no trajectories")
    for traj in source.trajectories:
        validate_trajectory(traj, require_action=False)
    if "split" in source.info:
        train, test = list(source.info["split"]["train"]), list(source.info["split"]["test"])
    else:
        train, test = split_trajectories(
            len(source.trajectories), split.get("test_fraction", 0.1), split.get("seed", 0)
        )
    trajectories, fitted = apply_preprocessing(preprocessing, source.trajectories, train)
    for traj in trajectories:
        validate_trajectory(traj, require_action=True)
    dims = {trajectories[0].observation.shape[1], *(t.observation.shape[1] for t in trajectories)}
    if len(dims) != 1:
        raise C.DataValidationError(f"trajectories have different observation dims {sorted(dims)}")
    meta = {
        "source_info": source.info,
        "skipped": source.skipped,
        "preprocessing": fitted,
        "split": {"train": train, "test": test},
        "num_trajectories": len(trajectories),
        "num_transitions": int(sum(t.num_states - 1 for t in trajectories)),
        "observation_dim": int(trajectories[0].observation.shape[1]),
        "action_dim": int(trajectories[0].action.shape[1]),
        "context_dim": int(trajectories[0].context.shape[1]) if trajectories[0].context is not None else 0,
        "num_tasks": int(max(t.task for t in trajectories)) + 1,
        "has_skills": all(t.skill_id is not None for t in trajectories),
        "train_statistics": _statistics([trajectories[i] for i in train]),
    }
    return trajectories, meta


@contextlib.contextmanager
def _build_lock(target: Path) -> Iterator[None]:
    """One build of ``target`` at a time across processes: an exclusive ``flock`` on
    ``.lock-<name>`` beside it (two seeds launched at once on a dataset not yet built would
    otherwise both build it, and one would delete the other's temporary folder). Without
    ``fcntl`` (Windows) builds are not serialised."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / f".lock-{target.name}", "w") as handle:
        if fcntl is not None:
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(handle, fcntl.LOCK_UN)


def write_dataset(target: Path, source: SourceData, request: dict, overwrite: bool = False) -> None:
    """Build ``source`` into ``target`` atomically (temporary folder, then rename), one build of a
    target at a time; ``FileExistsError`` if it exists (also when another process built it while
    this one waited) and not ``overwrite``."""
    target = Path(target)
    with _build_lock(target):
        if target.exists() and not overwrite:
            raise FileExistsError(f"{target} already exists; pass overwrite=True to rebuild it")
        _write_locked(target, source, request)


def _write_locked(target: Path, source: SourceData, request: dict) -> None:
    request = normalise_request(request)
    trajectories, meta = _prepare(source, request.get("preprocessing", []), request.get("split", {}))
    for stale in target.parent.glob(f".building-{target.name}-*"):  # left by a killed build (we hold the lock)
        shutil.rmtree(stale, ignore_errors=True)
    tmp = target.parent / f".building-{target.name}-{uuid.uuid4().hex[:8]}"
    try:
        trajectories_to_tensordict(trajectories).memmap_(prefix=tmp / STORAGE_DIR)
        meta = {"format_version": FORMAT_VERSION, "name": target.name, "request": request, **meta}
        with open(tmp / METADATA_FILE, "w") as f:
            json.dump(meta, f, indent=1, sort_keys=True)
        old = None
        if target.exists():
            old = target.parent / f".replaced-{target.name}-{uuid.uuid4().hex[:8]}"
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class DemonstrationDataset(BaseDatasetExperienceReplay):
    """A stored demonstration dataset, reopened from ``<root>/<name>``.

    Args:
        name: the dataset's folder name under the data root.
        root: the data root (default :func:`data_root`).
        batch_size, sampler, transform, prefetch: as for
            :class:`~torchrl.data.TensorDictReplayBuffer` (sampling single transitions).
    """

    def __init__(
        self,
        name: str,
        *,
        root: str | Path | None = None,
        batch_size: int | None = None,
        sampler=None,
        transform=None,
        prefetch: int | None = None,
    ) -> None:
        self.dataset_id = name
        self.root = data_root(root)
        if not self._is_downloaded():
            raise DatasetNotFoundError(
                f"no stored dataset '{name}' under {self.root} (expected {self.data_path / METADATA_FILE})"
            )
        with open(self.data_path / METADATA_FILE) as f:
            self.metadata: dict = json.load(f)
        if self.metadata.get("format_version") != FORMAT_VERSION:
            raise DatasetMismatchError(
                f"{self.data_path}: format_version {self.metadata.get('format_version')}, "
                f"expected {FORMAT_VERSION}; rebuild the dataset"
            )
        data = TensorDict.load_memmap(self.data_path / STORAGE_DIR)
        super().__init__(
            storage=TensorStorage(data),
            sampler=sampler,
            writer=ImmutableDatasetWriter(),
            batch_size=batch_size,
            transform=transform,
            prefetch=prefetch,
        )

    @property
    def data_path(self) -> Path:
        return self.root / self.dataset_id

    @property
    def data_path_root(self) -> Path:
        return self.root / self.dataset_id

    def _is_downloaded(self) -> bool:
        return (self.data_path / METADATA_FILE).is_file() and (self.data_path / STORAGE_DIR).is_dir()

    @property
    def data(self) -> TensorDict:
        """The flat, memory-mapped TensorDict of all transitions."""
        return self._storage._storage

    @property
    def episode_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(first row, number of transitions) of every trajectory, indexed by episode id."""
        lengths = torch.bincount(
            torch.as_tensor(self.data[C.EPISODE]), minlength=self.metadata["num_trajectories"]
        )
        starts = torch.cumsum(lengths, 0) - lengths
        return starts, lengths

    def split_ids(self, split: str) -> list[int]:
        """Trajectory ids of ``"train"``, ``"test"`` or ``"all"``."""
        if split == "all":
            return list(range(self.metadata["num_trajectories"]))
        if split not in self.metadata["split"]:
            raise ValueError(f"unknown split {split!r}; expected 'train', 'test' or 'all'")
        return list(self.metadata["split"][split])

    @classmethod
    def from_source_data(
        cls, name: str, source: SourceData, request: dict, *, root: str | Path | None = None, overwrite: bool = False
    ) -> "DemonstrationDataset":
        """Store in-memory trajectories (e.g. freshly recorded ones) as dataset ``name``."""
        write_dataset(data_root(root) / name, source, request, overwrite=overwrite)
        return cls(name, root=root)

    @classmethod
    def build(
        cls, name: str, request: dict, *, root: str | Path | None = None, overwrite: bool = False
    ) -> "DemonstrationDataset":
        """Read ``request["source"]`` with its ``path``/``params`` and store it as ``name``."""
        params = dict(request.get("params") or {})
        path = request.get("path")
        if path is not None:
            if not Path(path).expanduser().exists():
                raise DatasetNotFoundError(f"data path {path} does not exist")
            params["path"] = str(Path(path).expanduser())
        source = read_source(request["source"], **params)
        return cls.from_source_data(name, source, request, root=root, overwrite=overwrite)

    @classmethod
    def open_or_build(
        cls, name: str, request: dict, *, root: str | Path | None = None, rebuild: bool = False
    ) -> "DemonstrationDataset":
        """Reopen ``name`` if it was made from this request; build it if absent.

        A stored dataset made from a different request raises :class:`DatasetMismatchError`
        naming the differing fields, unless ``rebuild`` (then it is rebuilt atomically).
        """
        try:
            dataset = cls(name, root=root)
        except DatasetNotFoundError:
            try:
                return cls.build(name, request, root=root)
            except FileExistsError:  # another process built it while this one waited for the lock
                dataset = cls(name, root=root)
        differences = _differences(dataset.metadata["request"], normalise_request(request))
        if not differences:
            return dataset
        if rebuild:
            return cls.build(name, request, root=root, overwrite=True)
        raise DatasetMismatchError(
            f"stored dataset {dataset.data_path} was built from a different request: "
            + "; ".join(differences)
            + ". Pass data.rebuild=true (tvirl-data build: rebuild=true) to rebuild it, or set data.name to keep both."
        )


REQUEST_KEYS = ("source", "path", "params", "preprocessing", "split")


def dataset_name(config: dict) -> str:
    """The stored name of a ``data`` config: its ``name`` if set, else one made from the source
    and the path, ``<source>-<file stem>-<8 hex digits of the resolved path's SHA-256>``, so that
    two files of one format never share a cache folder (a source without a path: its name)."""
    if config.get("name"):
        return str(config["name"])
    source = str(config["source"])
    if not config.get("path"):
        return source
    resolved = Path(config["path"]).expanduser().resolve()
    stem = re.sub(r"[^A-Za-z0-9_.]+", "_", resolved.stem if resolved.suffix else resolved.name).strip("_.")
    digest = hashlib.sha256(str(resolved).encode()).hexdigest()[:8]
    return f"{source}-{stem or 'data'}-{digest}"


def load_dataset(config: dict) -> DemonstrationDataset:
    """Open (building on first use) the dataset a ``data`` config describes.

    ``config`` has the schema of ``recipes/conf/data/*.yaml``: ``source``, ``name``, ``root``,
    ``path``, ``params``, ``preprocessing``, ``split`` and ``rebuild``.
    """
    request = {key: config.get(key) for key in REQUEST_KEYS}
    request["params"] = request["params"] or {}
    request["preprocessing"] = list(request["preprocessing"] or [])
    request["split"] = request["split"] or {}
    name = dataset_name(config)
    return DemonstrationDataset.open_or_build(
        name, request, root=config.get("root"), rebuild=bool(config.get("rebuild", False))
    )
