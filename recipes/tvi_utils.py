"""Factories of the tvi_offline recipe: device, dataset, modules, losses, logger, trainer."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger

from tvirl.checkpoint import DatasetRef
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import DemonstrationDataset, load_dataset
from tvirl.modules import (
    EpsilonSchedule,
    LinearSchedule,
    PrimitiveMixture,
    WarmupSchedule,
    make_tvi_modules,
    model_config_from_hydra,
)
from tvirl.objectives import SegmentalTVILoss, SkillVAELoss, TVILoss
from tvirl.trainers import SetCoefficient, TVITrainer


def make_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_dataset(cfg: DictConfig) -> DemonstrationDataset:
    return load_dataset(OmegaConf.to_container(cfg.data, resolve=True))


def make_losses(cfg: DictConfig, q, pi, eta) -> tuple[SkillVAELoss, TVILoss]:
    autocast = {None: None, "bf16": torch.bfloat16}[cfg.autocast]
    pretrain = SkillVAELoss(q, pi, kl_weight=cfg.loss.pretrain_kl_weight, autocast_dtype=autocast,
                            use_segmentation=bool(cfg.loss.pretrain_on_stored_boundaries))
    joint = TVILoss(
        q, pi, eta, kl_weight=cfg.loss.kl_weight, option_weight=cfg.loss.option_weight[0],
        num_samples=cfg.loss.num_samples, baseline=cfg.loss.baseline, credit=cfg.loss.credit,
        option_cost=cfg.loss.option_cost, detach_high_level=bool(cfg.loss.get("detach_high_level", False)),
        autocast_dtype=autocast,
    )
    return pretrain, joint


def make_logger(cfg: DictConfig, run_dir: Path):
    if not cfg.logger.backend:
        return None
    return get_logger(cfg.logger.backend, logger_name=str(run_dir / "logs"), experiment_name="tvi_offline",
                      **({"project": cfg.logger.project} if cfg.logger.backend == "wandb" else {}))


def joint_epochs(cfg: DictConfig, batcher: TrajectoryBatcher) -> int:
    """``train.joint_epochs``, raised so that joint training makes at least ``train.min_updates``
    updates: a schedule in epochs alone gives a small dataset (90 demonstrations: 3 batches) too
    few updates to learn anything, a large one more than it needs."""
    per_epoch = len(batcher) if cfg.train.get("batches_per_epoch") is None else min(len(batcher), cfg.train.batches_per_epoch)
    return max(int(cfg.train.joint_epochs), math.ceil(int(cfg.train.get("min_updates") or 0) / max(per_epoch, 1)))


def type_mixing_schedule(cfg: DictConfig, posterior, epochs: int) -> list:
    """The primitives' type mixing ε: ``loss.type_mixing`` annealed linearly to 0 over the first
    ``loss.type_mixing_until`` of the joint epochs (nothing for the amortised option model)."""
    if not isinstance(posterior.decoder, PrimitiveMixture) or not cfg.loss.get("type_mixing"):
        return []
    span = max(1, round(float(cfg.loss.type_mixing_until) * epochs))
    return [SetCoefficient(posterior.decoder, "type_mixing", LinearSchedule(float(cfg.loss.type_mixing), 0.0, span))]


def make_trainer(cfg: DictConfig, dataset: DemonstrationDataset, run_dir: Path, device: torch.device):
    """Modules on ``device``, their losses and the trainer; returns (trainer, (q, pi, eta))."""
    model = model_config_from_hydra(cfg, dataset.metadata)
    q, pi, eta = (m.to(device) for m in make_tvi_modules(model))
    exact = model.estimator == "exact"
    if exact:
        pretrain, joint = None, SegmentalTVILoss(q, eta)
    else:
        pretrain, joint = make_losses(cfg, q, pi, eta)
    batcher = TrajectoryBatcher(dataset, "train", cfg.train.batch_size, cfg.train.max_length,
                                seed=cfg.seed, device=device)
    trained_on = {**DatasetRef.of(dataset, cfg.data.root).to_dict(), "preprocessing": dataset.metadata["preprocessing"]}
    config = {"model": model.to_dict(), "recipe": OmegaConf.to_container(cfg, resolve=True), "dataset": trained_on}
    trainer = TVITrainer(
        pretrain, joint, batcher, run_dir, {"q": q, "eta": eta} if exact else {"q": q, "pi": pi, "eta": eta}, config,
        pretrain_epochs=0 if exact else cfg.train.pretrain_epochs,
        joint_epochs=joint_epochs(cfg, batcher),
        lr=cfg.optim.lr,
        grad_clip=cfg.optim.grad_clip,
        schedules=type_mixing_schedule(cfg, q, joint_epochs(cfg, batcher)) if exact else [
            SetCoefficient(q, "epsilon", EpsilonSchedule(cfg.exploration.start, cfg.exploration.end,
                                                         cfg.exploration.epochs)),
            SetCoefficient(joint, "option_weight", WarmupSchedule(*cfg.loss.option_weight,
                                                                  cfg.loss.option_warmup_epochs)),
        ],
        batches_per_epoch=cfg.train.get("batches_per_epoch"),
        checkpoint_every=cfg.train.checkpoint_every,
        log_every=cfg.train.log_every,
        max_minutes=cfg.train.max_minutes,
        logger=make_logger(cfg, run_dir),
    )
    return trainer, (q, pi, eta)
