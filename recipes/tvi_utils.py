"""Factories of the tvi_offline recipe: device, dataset, modules, losses, logger, trainer."""

from __future__ import annotations

import functools
import math
import shutil
import signal
import sys
from pathlib import Path

import torch
import torch.distributed as dist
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
from tvirl.trainers import (DistributedTVITrainer, SetCoefficient, TVITrainer, TypeCutting, TypeMerging, TypeMove,
                            TypeSplitting, World, init_world)


def make_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def join_world(cfg: DictConfig, device: torch.device) -> tuple[World | None, torch.device, Path]:
    """Under torchrun: join the process group (gloo on CPU, NCCL on GPU), this rank's device, and
    rank 0's ``run_dir`` for every rank (a default timestamped one may differ by a second across
    ranks; a rank's own empty Hydra folder is removed). Plain run: ``(None, device, run_dir)``."""
    run_dir = Path(cfg.run_dir)
    world = init_world(device)
    if world is None:
        return None, device, run_dir
    shared = [str(run_dir)]
    dist.broadcast_object_list(shared, src=0)
    if shared[0] != str(run_dir) and run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {".hydra"}:
        shutil.rmtree(run_dir)

    def stopped(signum, frame):  # torchrun stops the other ranks when one fails
        sys.exit(f"error: rank {world.rank} stopped by the launcher (signal {signum}: another rank failed); "
                 f"the last checkpoint in {shared[0]} is intact, resume=true continues")

    signal.signal(signal.SIGTERM, stopped)
    return world, world.device, Path(shared[0])


def make_dataset(cfg: DictConfig, world: World | None = None) -> DemonstrationDataset:
    """The configured dataset (built on first use); under torchrun rank 0 builds it, then the others open it."""
    spec = OmegaConf.to_container(cfg.data, resolve=True)
    if world is None:
        return load_dataset(spec)
    dataset = load_dataset(spec) if world.is_main else None
    dist.barrier()
    return dataset if world.is_main else load_dataset(spec)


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


def exact_schedules(cfg: DictConfig, joint: SegmentalTVILoss, epochs: int,
                    batcher: TrajectoryBatcher | None = None) -> list:
    """The exact estimator's annealing, both linear over a fraction of the joint epochs: the
    temperature ``loss.temperature`` → 1 over ``loss.temperature_until`` (deterministic annealing
    of the posterior over segmentations), with primitives the type mixing ε
    ``loss.type_mixing`` → 0 over ``loss.type_mixing_until``, and the length curriculum: the longest
    allowed option from ``loss.length_start`` × the shortest to the longest over ``loss.length_until``;
    with primitives also the splitting of dead types over the epochs ``loss.type_splitting`` [from, until),
    a type dead by its prior (``loss.type_split_on: prior``) or by its share of q's MAP options on
    a fixed probe of the ``batcher``'s training data (``options``, :func:`type_split_probe`), and the
    merge moves over ``loss.type_merging`` [from, until) on the same probe.
    """
    def span(fraction) -> int:
        return max(1, round(float(fraction) * epochs))

    schedules = []
    if float(cfg.loss.get("temperature") or 1.0) != 1.0:
        schedules.append(SetCoefficient(joint, "temperature", LinearSchedule(
            float(cfg.loss.temperature), 1.0, span(cfg.loss.temperature_until))))
    decoder = joint.posterior.decoder
    if isinstance(decoder, PrimitiveMixture) and cfg.loss.get("type_mixing"):
        schedules.append(SetCoefficient(decoder, "type_mixing", LinearSchedule(
            float(cfg.loss.type_mixing), 0.0, span(cfg.loss.type_mixing_until))))
    posterior = joint.posterior
    if cfg.loss.get("length_start") and float(cfg.loss.length_start) * posterior.min_length < posterior.max_length:
        schedules.append(SetCoefficient(posterior, "length_limit", LinearSchedule(
            float(cfg.loss.length_start) * posterior.min_length, float(posterior.max_length), span(cfg.loss.length_until))))
    if isinstance(decoder, PrimitiveMixture) and cfg.loss.get("type_splitting"):
        window = list(cfg.loss.type_splitting)
        if len(window) != 2 or not 0.0 <= float(window[0]) < float(window[1]) <= 1.0:
            raise ValueError(f"loss.type_splitting must be [from, until], fractions of the joint epochs with "
                             f"0 <= from < until <= 1 (or null: off); got {window}")
        first, last = window
        threshold = float(cfg.loss.get("type_split_threshold", 0.25))
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"loss.type_split_threshold must be in (0, 1) (a type is dead below it / K); got {threshold}")
        split_on = cfg.loss.get("type_split_on", "prior")
        if split_on not in ("options", "prior"):
            raise ValueError(f"loss.type_split_on must be 'options' (a type's share of q's MAP options) or 'prior'; "
                             f"got {split_on!r}")
        usage = None
        if split_on == "options":
            if batcher is None:
                raise ValueError("loss.type_split_on: options needs the training batcher (its probe)")
            usage = functools.partial(_type_usage, posterior, type_split_probe(batcher))
        schedules.append(TypeSplitting(decoder, round(float(first) * epochs), round(float(last) * epochs),
                                       threshold=threshold,
                                       noise=float(cfg.loss.get("type_split_noise", 0.1)), usage=usage))
    for name, move in (("type_merging", TypeMerging), ("type_cutting", TypeCutting)):
        if isinstance(decoder, PrimitiveMixture) and cfg.loss.get(name):
            window = list(cfg.loss[name])
            if len(window) != 2 or not 0.0 <= float(window[0]) < float(window[1]) <= 1.0:
                raise ValueError(f"loss.{name} must be [from, until], fractions of the joint epochs with "
                                 f"0 <= from < until <= 1 (or null: off); got {window}")
            if batcher is None:
                raise ValueError(f"loss.{name} needs the training batcher (its probe)")
            schedules.append(move(posterior, type_split_probe(batcher), round(float(window[0]) * epochs),
                                  round(float(window[1]) * epochs),
                                  threshold=float(cfg.loss.get("type_split_threshold", 0.25))))
    return schedules


def _type_usage(posterior, probe: list) -> torch.Tensor:
    """MAP options per primitive type over the probe's batches."""
    return sum(posterior.type_counts(batch) for batch in probe)


def type_split_probe(batcher: TrajectoryBatcher, trajectories: int = 128) -> list:
    """A fixed probe of the training data for the type-splitting rule: the batcher's first
    ``trajectories`` windows (whole trajectories by default), in training-sized batches, the same
    on every rank."""
    count = min(batcher.num_windows, int(trajectories))
    return [batcher.batch(torch.arange(k, min(k + batcher.batch_size, count)))
            for k in range(0, count, batcher.batch_size)]


def train_batch_size(cfg: DictConfig, dataset: DemonstrationDataset) -> int:
    """Trajectories per batch. ``train.batch_size`` counts windows of ``data.max_length`` steps: with
    whole trajectories (``train.max_length: null``) a batch takes that many windows' worth of them,
    the median demonstration counting as the windows it would be cut into (PickPlaceCan's 165 steps
    as 2), so an update holds about as many transitions, and costs about the same, however long the
    demonstrations are."""
    size, window = int(cfg.train.batch_size), cfg.data.get("max_length")
    if cfg.train.max_length is not None or not window:
        return size
    lengths = dataset.episode_bounds[1][torch.as_tensor(dataset.split_ids("train"), dtype=torch.long)]
    return max(1, size // math.ceil(float(lengths.median()) / int(window)))


def make_trainer(cfg: DictConfig, dataset: DemonstrationDataset, run_dir: Path, device: torch.device,
                 world: World | None = None):
    """Modules on ``device``, their losses and the trainer; returns (trainer, (q, pi, eta)).
    With a ``world`` (torchrun), the trainer is this rank's :class:`DistributedTVITrainer`: its
    batcher yields its shard of every ``train.batch_size`` global batch; logs on rank 0 only."""
    model = model_config_from_hydra(cfg, dataset.metadata)
    q, pi, eta = (m.to(device) for m in make_tvi_modules(model))
    exact = model.estimator == "exact"
    if exact:
        pretrain, joint = None, SegmentalTVILoss(q, eta, temperature=float(cfg.loss.get("temperature") or 1.0))
    else:
        pretrain, joint = make_losses(cfg, q, pi, eta)
    shards = {} if world is None else {"num_shards": world.size, "shard": world.rank}
    batcher = TrajectoryBatcher(dataset, "train", train_batch_size(cfg, dataset), cfg.train.max_length,
                                seed=cfg.seed, device=device, **shards)
    trained_on = {**DatasetRef.of(dataset, cfg.data.root).to_dict(), "preprocessing": dataset.metadata["preprocessing"]}
    config = {"model": model.to_dict(), "recipe": OmegaConf.to_container(cfg, resolve=True), "dataset": trained_on}
    main = world is None or world.is_main
    distributed = {} if world is None else {"world": world, "seed": cfg.seed, "mask_key": joint.tensor_keys.mask}
    trainer = (TVITrainer if world is None else DistributedTVITrainer)(
        pretrain, joint, batcher, run_dir, {"q": q, "eta": eta} if exact else {"q": q, "pi": pi, "eta": eta}, config,
        pretrain_epochs=0 if exact else cfg.train.pretrain_epochs,
        joint_epochs=joint_epochs(cfg, batcher),
        lr=cfg.optim.lr,
        grad_clip=cfg.optim.grad_clip,
        schedules=exact_schedules(cfg, joint, joint_epochs(cfg, batcher), batcher) if exact else [
            SetCoefficient(q, "epsilon", EpsilonSchedule(cfg.exploration.start, cfg.exploration.end,
                                                         cfg.exploration.epochs)),
            SetCoefficient(joint, "option_weight", WarmupSchedule(*cfg.loss.option_weight,
                                                                  cfg.loss.option_warmup_epochs)),
        ],
        batches_per_epoch=cfg.train.get("batches_per_epoch"),
        checkpoint_every=cfg.train.checkpoint_every,
        log_every=cfg.train.log_every,
        max_minutes=cfg.train.max_minutes,
        logger=make_logger(cfg, run_dir) if main else None,
        progress=main,
        **distributed,
    )
    for hook in trainer.schedules:
        if isinstance(hook, (TypeSplitting, TypeMove)):
            hook.optimizer = trainer.optimizer
    return trainer, (q, pi, eta)
