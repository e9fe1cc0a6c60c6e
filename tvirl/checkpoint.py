"""Atomic checkpoints that load with ``torch.load(weights_only=True)``.

A checkpoint is a plain dict of tensors, state dicts, numbers, strings, lists and dicts
(configs are stored as plain containers, never pickled objects). It is written to a
temporary file beside the target and moved into place with ``os.replace``, so a crash while
saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import torch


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


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (safe loading: weights only)."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return torch.load(path, map_location=map_location, weights_only=True)


def load_tvi_modules(path: str | Path, map_location: str | torch.device = "cpu"):
    """Rebuild (q, π, η) from a TVI checkpoint (file or run dir); returns them and the checkpoint.

    The checkpoint's ``config["model"]`` holds the estimator and the build arguments of its
    modules (see :func:`tvirl.modules.build_tvi_modules`). For the exact estimator, π is a
    submodule of q (the segmental posterior) and is stored with it.
    """
    from tvirl.modules import build_tvi_modules

    state = load_checkpoint(path, map_location)
    if "modules" not in state or "model" not in state.get("config", {}):
        raise ValueError(f"{path} is not a TVI checkpoint (expected 'modules' and config['model'])")
    modules = build_tvi_modules(state["config"]["model"])
    for name, module in zip(("q", "pi", "eta"), modules):
        if name in state["modules"]:
            module.load_state_dict(state["modules"][name])
    return modules, state
