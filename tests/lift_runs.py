"""Shared by the hier_ddpg tests: a tiny TVI run on three recorded scripted Lift demonstrations,
and the hier_ddpg recipe's config with the smoke schedule."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from tvirl.envs import collect_demos

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from tvi_utils import make_dataset, make_trainer  # noqa: E402


def train_lift_tvi(root: Path, *overrides: str) -> Path:
    """A TVI run dir under ``root`` (tiny sizes, a few updates; ``overrides`` pick e.g. the preset)
    trained on 3 recorded Lift demonstrations."""
    os.environ["TVIRL_DATA_ROOT"] = str(root / "datasets")
    demos = root / "lift.hdf5"
    collect_demos("Lift", 3, str(demos), seed=0, progress=False, env_kwargs={"max_steps": 200})
    base = ["data=robosuite", f"data.path={demos}", "data.split.test_fraction=0.34", "train=smoke",
            "train.batches_per_epoch=2", "train.batch_size=2", "model.hidden_size=8", "model.z_dim=4",
            "model.option_length=[3,6]", "logger.backend=", f"run_dir={root / 'run'}"]
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        cfg = compose("tvi_offline", overrides=[*overrides, *base])
    trainer, _ = make_trainer(cfg, make_dataset(cfg), root / "run", torch.device("cpu"))
    trainer.progress = False
    trainer.fit()
    return root / "run"


def ddpg_config(run_dir: Path, *overrides: str) -> DictConfig:
    """The hier_ddpg recipe's config (smoke schedule) writing to ``run_dir``."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf" / "hier_ddpg"), version_base="1.3"):
        return compose("hier_ddpg", overrides=["train=smoke", f"run_dir={run_dir}", *overrides])
