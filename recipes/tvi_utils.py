"""Factories of the tvi_offline recipe: device, dataset, modules, losses, logger, trainer."""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger

from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import DemonstrationDataset, load_dataset
from tvirl.modules import EpsilonSchedule, WarmupSchedule, build_tvi_modules
from tvirl.objectives import SegmentalTVILoss, SkillVAELoss, TVILoss
from tvirl.trainers import TVITrainer


def make_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_dataset(cfg: DictConfig) -> DemonstrationDataset:
    return load_dataset(OmegaConf.to_container(cfg.data, resolve=True))


def action_rms(dataset: DemonstrationDataset) -> float:
    """Root-mean-square over dims of the training actions' std (the data's action units)."""
    std = dataset.metadata["train_statistics"]["action"]["std"]
    return float(sum(s * s for s in std) / len(std)) ** 0.5


def model_config(cfg: DictConfig, dataset: DemonstrationDataset) -> dict:
    """The model's build arguments, from the data's dims and the model config: those of
    make_segmental_modules (``estimator: exact``) or make_tvi_modules (``reinforce``), plus the
    estimator's name."""
    meta = dataset.metadata
    min_length, max_length = cfg.data.get("option_length") or cfg.model.option_length
    if cfg.model.estimator == "exact":
        return {
            "estimator": "exact",
            "state_dim": meta["observation_dim"],
            "action_dim": meta["action_dim"],
            "action_rms": action_rms(dataset),
            "hidden_size": cfg.model.hidden_size,
            "num_layers": cfg.model.num_layers,
            "z_dim": cfg.model.z_dim,
            "min_length": int(min_length),
            "max_length": int(max_length),
            "basis_degree": cfg.model.basis_degree,
            "kl_weight": float(cfg.loss.kl_weight),
            "option_cost": float(cfg.loss.option_cost),
            "high_level_hidden_size": cfg.model.high_level_hidden_size or cfg.model.hidden_size,
            "high_level_num_layers": cfg.model.high_level_num_layers or cfg.model.num_layers,
            "context_dim": meta["context_dim"],
            "num_tasks": meta["num_tasks"] if meta["num_tasks"] > 1 else 0,
            "min_scale": float(cfg.model.min_scale),
        }
    if cfg.model.estimator != "reinforce":
        raise ValueError(f"model.estimator must be 'exact' or 'reinforce', got {cfg.model.estimator!r}")
    return {
        "estimator": "reinforce",
        "state_dim": meta["observation_dim"],
        "action_dim": meta["action_dim"],
        "hidden": cfg.model.hidden_size,
        "layers": cfg.model.num_layers,
        "z_dim": cfg.model.z_dim,
        "low_level_prev_action": cfg.model.low_level_prev_action,
        "low_level_memoryless": cfg.model.low_level_memoryless,
        "low_level_phase": cfg.model.low_level_phase,
        "low_level_scale": None if cfg.model.low_level_scale is None else float(cfg.model.low_level_scale),
        "context_dim": meta["context_dim"],
        "num_tasks": meta["num_tasks"] if meta["num_tasks"] > 1 else 0,
        "min_length": int(min_length),
        "max_length": None if max_length is None else int(max_length),
        "min_scale": float(cfg.model.min_scale),
    }


def make_losses(cfg: DictConfig, q, pi, eta) -> tuple[SkillVAELoss, TVILoss]:
    autocast = {None: None, "bf16": torch.bfloat16}[cfg.autocast]
    pretrain = SkillVAELoss(q, pi, kl_weight=cfg.loss.pretrain_kl_weight, autocast_dtype=autocast,
                            use_segmentation=bool(cfg.loss.pretrain_on_stored_boundaries))
    joint = TVILoss(
        q, pi, eta, kl_weight=cfg.loss.kl_weight, option_weight=cfg.loss.option_weight[0],
        num_samples=cfg.loss.num_samples, baseline=cfg.loss.baseline, credit=cfg.loss.credit,
        option_cost=cfg.loss.option_cost,
        autocast_dtype=autocast,
    )
    return pretrain, joint


def make_logger(cfg: DictConfig, run_dir: Path):
    if not cfg.logger.backend:
        return None
    return get_logger(cfg.logger.backend, logger_name=str(run_dir / "logs"), experiment_name="tvi_offline",
                      **({"project": cfg.logger.project} if cfg.logger.backend == "wandb" else {}))


def make_trainer(cfg: DictConfig, dataset: DemonstrationDataset, run_dir: Path, device: torch.device):
    """Modules on ``device``, their losses and the trainer; returns (trainer, (q, pi, eta))."""
    model = model_config(cfg, dataset)
    q, pi, eta = (m.to(device) for m in build_tvi_modules(model))
    exact = model["estimator"] == "exact"
    if exact:
        pretrain, joint = None, SegmentalTVILoss(q, eta)
    else:
        pretrain, joint = make_losses(cfg, q, pi, eta)
    batcher = TrajectoryBatcher(dataset, "train", cfg.train.batch_size, cfg.train.max_length,
                                seed=cfg.seed, device=device)
    config = {"model": model, "recipe": OmegaConf.to_container(cfg, resolve=True),
              "dataset": {"name": dataset.dataset_id, "request": dataset.metadata["request"]}}
    trainer = TVITrainer(
        pretrain, joint, batcher, run_dir, {"q": q, "eta": eta} if exact else {"q": q, "pi": pi, "eta": eta}, config,
        pretrain_epochs=0 if exact else cfg.train.pretrain_epochs,
        joint_epochs=cfg.train.joint_epochs,
        lr=cfg.optim.lr,
        grad_clip=cfg.optim.grad_clip,
        epsilon=None if exact else EpsilonSchedule(cfg.exploration.start, cfg.exploration.end, cfg.exploration.epochs),
        option_weight=None if exact else WarmupSchedule(*cfg.loss.option_weight, cfg.loss.option_warmup_epochs),
        batches_per_epoch=cfg.train.get("batches_per_epoch"),
        checkpoint_every=cfg.train.checkpoint_every,
        log_every=cfg.train.log_every,
        max_minutes=cfg.train.max_minutes,
        logger=make_logger(cfg, run_dir),
    )
    return trainer, (q, pi, eta)
