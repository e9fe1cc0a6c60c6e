"""Atomic checkpoints that load with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors, state dicts, numbers, strings, lists and dicts
(configs are stored as plain containers, never pickled objects). It is written to a
temporary file beside the target and moved into place with ``os.replace``, so a crash while
saving leaves the previous checkpoint intact.

A TVI run's checkpoint (``<run_dir>/checkpoint.pt``) also holds ``config["model"]``
(``TVIModelConfig.to_dict()``) and ``config["dataset"]`` (name, request, root and fitted
preprocessing of its data): :func:`load_tvi` is the one reader, for evaluation and downstream use.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import torch

from tvirl.data.storage import DemonstrationDataset, load_dataset
from tvirl.modules import (
    HighLevelPolicy,
    LowLevelPolicy,
    OptionDecoder,
    SegmentalPosterior,
    TVIModelConfig,
    VariationalNetwork,
    make_tvi_modules,
)

CHECKPOINT_NAME = "checkpoint.pt"  # a run dir's checkpoint


def save_checkpoint(state: dict, path: str | Path) -> Path:
    """Write ``state`` to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def checkpoint_file(path: str | Path) -> Path:
    """``path`` itself, or a run dir's :data:`CHECKPOINT_NAME`."""
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() else path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (safe loading: weights only)."""
    path = checkpoint_file(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return torch.load(path, map_location=map_location, weights_only=True)


LEGACY_MODEL_NAMES = {"hidden": "hidden_size", "layers": "num_layers"}  # old make_tvi_modules kwargs


def model_config(state: dict, path: str | Path = "checkpoint") -> TVIModelConfig:
    """The :class:`~tvirl.modules.TVIModelConfig` a TVI checkpoint stores in ``config["model"]``.

    Checkpoints written before the config existed hold the keyword arguments of the old
    ``make_tvi_modules`` (``hidden``, ``layers``, ``min_length``, ``max_length``, ...): they are
    converted (:func:`convert_legacy_model`); anything else unknown is an error naming the keys.
    """
    if "modules" not in state or "model" not in state.get("config", {}):
        raise ValueError(f"{path} is not a TVI checkpoint (expected 'modules' and config['model'])")
    model = dict(state["config"]["model"])
    legacy = "option_lengths" not in model
    if legacy:
        model = convert_legacy_model(model)
    try:
        return TVIModelConfig.from_dict(model)
    except (TypeError, ValueError) as err:
        how = ("it is neither TVIModelConfig.to_dict() nor the old make_tvi_modules kwargs that "
               "tvirl.checkpoint.convert_legacy_model maps (hidden, layers, min_length, max_length): rename its "
               "keys to TVIModelConfig's fields" if legacy else "was it written by another tvirl version?")
        raise ValueError(f"{path}: config['model'] is not a TVIModelConfig ({err}); {how}") from err


def convert_legacy_model(old: dict) -> dict:
    """The ``TVIModelConfig.to_dict()`` form of a pre-config ``config["model"]`` (the old
    ``make_tvi_modules`` kwargs, whose option lengths defaulted to 12/16)."""
    new = {LEGACY_MODEL_NAMES.get(key, key): value for key, value in old.items()
           if key not in ("min_length", "max_length")}
    new["option_lengths"] = {"min": old.get("min_length", 12), "max": old.get("max_length", 16)}
    new.setdefault("estimator", "reinforce")  # the only estimator before the exact one
    return new


@dataclass(frozen=True)
class DatasetRef:
    """The stored dataset a TVI run trained on: its name, build request and data root."""

    name: str
    request: dict
    root: str | None = None

    @classmethod
    def of(cls, dataset: DemonstrationDataset, root: str | Path | None) -> DatasetRef:
        return cls(dataset.dataset_id, dataset.metadata["request"], None if root is None else str(root))

    def to_dict(self) -> dict:
        return {"name": self.name, "request": self.request, "root": self.root}

    def open(self, root: str | Path | None = None) -> DemonstrationDataset:
        """Reopen it (from ``root`` when given, else the run's root; rebuilt if absent, same request)."""
        return load_dataset({**self.request, "name": self.name, "root": root if root is not None else self.root})


@dataclass
class TVICheckpoint:
    """What :func:`load_tvi` rebuilds from a TVI checkpoint.

    ``normalisation`` is the dataset's fitted preprocessing (``metadata["preprocessing"]``,
    the units q, π and η work in); ``None`` for checkpoints written before it was stored
    (``dataset.open().metadata`` has it). ``state`` is the raw checkpoint (optimizer, progress).
    """

    config: TVIModelConfig
    q: VariationalNetwork | SegmentalPosterior
    pi: LowLevelPolicy | OptionDecoder
    eta: HighLevelPolicy
    dataset: DatasetRef
    normalisation: list[dict] | None
    state: dict
    path: Path


def dataset_ref(state: dict, path: str | Path = "checkpoint") -> DatasetRef:
    """The dataset a TVI checkpoint names (older ones: root from the stored recipe config)."""
    config = state.get("config", {})
    if not config.get("dataset"):
        raise ValueError(f"{path}: the checkpoint names no dataset (config['dataset'])")
    stored = config["dataset"]
    root = stored.get("root", (config.get("recipe", {}).get("data") or {}).get("root"))
    return DatasetRef(stored["name"], stored["request"], root)


def load_tvi(path: str | Path, map_location: str | torch.device = "cpu", **key_overrides) -> TVICheckpoint:
    """Rebuild (q, π, η) from a TVI checkpoint (file or run dir) with its config, dataset
    reference and normalisation. ``key_overrides`` rename module keys as in
    :func:`~tvirl.modules.make_tvi_modules` (e.g. ``action_key=...`` for a downstream actor)."""
    path = checkpoint_file(path)
    state = load_checkpoint(path, map_location)
    config = model_config(state, path)
    q, pi, eta = make_tvi_modules(config, **key_overrides)
    for name, module in zip(("q", "pi", "eta"), (q, pi, eta)):
        if name in state["modules"]:  # the exact estimator's π is stored inside q
            module.load_state_dict(state["modules"][name])
    normalisation = state["config"].get("dataset", {}).get("preprocessing")
    return TVICheckpoint(config, q, pi, eta, dataset_ref(state, path), normalisation, state, path)
