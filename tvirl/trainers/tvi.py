"""The TVI training loop: π pretrained as a segment VAE, then q, π and η jointly.

The loop owns what a long run needs: calling the recipe's schedule hooks every epoch, gradient
clipping, logging, atomic checkpoints every few epochs, resuming from the last one (same epoch,
update count and data order), a wall-clock budget, and a stop with a clear message when a loss
becomes NaN/inf (the last good checkpoint is kept untouched). It treats the losses as generic
``LossModule`` objects: what a schedule changes inside them is the hook's business.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule
from tqdm import tqdm

from tvirl.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from tvirl.data.sampler import TrajectoryBatcher


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; training stopped."""


def resharded_note(path: Path, saved_ranks: int, ranks: int, epoch: int) -> str:
    """What a resume with another number of data-parallel ranks does."""
    return (f"resume: {path} was written by {saved_ranks} rank(s), this run has {ranks}: the same global "
            f"batches from epoch {epoch} on, re-sharded over {ranks} rank(s); sampling noise is drawn afresh (the "
            "run continues, not bit-identically)")


@dataclass
class SetCoefficient:
    """A schedule hook: ``hook(epoch)`` sets ``target.<name> = schedule(epoch)`` (e.g. q's
    ``epsilon`` from an :class:`~tvirl.modules.EpsilonSchedule`, the joint loss's
    ``option_weight`` from a :class:`~tvirl.modules.WarmupSchedule`)."""

    target: object
    name: str
    schedule: Callable[[int], float]

    def __call__(self, epoch: int) -> None:
        setattr(self.target, self.name, self.schedule(epoch))


class TVITrainer:
    """Runs ``pretrain_epochs`` of ``pretrain_loss`` then ``joint_epochs`` of ``joint_loss``.

    Args:
        pretrain_loss: a :class:`~tvirl.objectives.SkillVAELoss` (π and q's z path), or ``None``
            when ``pretrain_epochs`` is 0 (the exact estimator needs no pretraining).
        joint_loss: a :class:`~tvirl.objectives.TVILoss` or
            :class:`~tvirl.objectives.SegmentalTVILoss` over q, π and η.
        batcher: training batches ([B, T] with a mask), already on the training device.
        run_dir: where ``checkpoint.pt`` is written.
        modules: the networks to checkpoint, by name (``{"q": q, "pi": pi, "eta": eta}``).
        schedules: hooks called before every epoch with the joint-training epoch (0 during
            pretraining), e.g. :class:`SetCoefficient`; on resume they are called again, so a
            schedule is a function of the epoch alone.
        config: a plain dict stored in every checkpoint: ``model`` (``TVIModelConfig.to_dict()``,
            how to rebuild the modules) and ``dataset`` (a ``DatasetRef.to_dict()`` plus the
            dataset's fitted ``preprocessing``), read back by :func:`tvirl.checkpoint.load_tvi`.
        logger: a torchrl logger, or ``None``.
    """

    def __init__(
        self,
        pretrain_loss: LossModule | None,
        joint_loss: LossModule,
        batcher: TrajectoryBatcher,
        run_dir: str | Path,
        modules: dict[str, torch.nn.Module],
        config: dict,
        *,
        pretrain_epochs: int,
        joint_epochs: int,
        lr: float = 1e-4,
        grad_clip: float | None = 10.0,
        schedules: Sequence[Callable[[int], None]] = (),
        batches_per_epoch: int | None = None,
        checkpoint_every: int = 1,
        log_every: int = 10,
        max_minutes: float | None = None,
        logger=None,
        progress: bool = True,
    ) -> None:
        if pretrain_loss is None and pretrain_epochs > 0:
            raise ValueError(f"pretrain_epochs={pretrain_epochs} needs a pretrain_loss")
        self.pretrain_loss, self.joint_loss, self.batcher = pretrain_loss, joint_loss, batcher
        self.run_dir, self.modules, self.config = Path(run_dir), modules, config
        self.pretrain_epochs, self.joint_epochs = pretrain_epochs, joint_epochs
        self.grad_clip, self.batches_per_epoch = grad_clip, batches_per_epoch
        self.schedules = list(schedules)
        self.checkpoint_every, self.log_every = checkpoint_every, log_every
        self.max_minutes, self.logger, self.progress = max_minutes, logger, progress
        losses = [loss for loss in (pretrain_loss, joint_loss) if loss is not None]
        params = {id(p): p for loss in losses for p in loss.parameters()}
        self.optimizer = torch.optim.Adam(params.values(), lr=lr)
        self.epoch, self.update = 0, 0

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME

    @property
    def total_epochs(self) -> int:
        return self.pretrain_epochs + self.joint_epochs

    def state_dict(self) -> dict:
        return {
            "config": self.config,
            "modules": {name: m.state_dict() for name, m in self.modules.items()},
            "losses": {"pretrain": self._loss_state(self.pretrain_loss), "joint": self._loss_state(self.joint_loss)},
            "optimizer": self.optimizer.state_dict(),
            "progress": {"epoch": self.epoch, "update": self.update},
            "rng": torch.get_rng_state(),
        }

    def save(self) -> Path:
        return save_checkpoint(self.state_dict(), self.checkpoint_path)

    def resume(self) -> bool:
        """Load the run's last checkpoint if there is one; True when resumed."""
        if not self.checkpoint_path.is_file():
            return False
        state = load_checkpoint(self.checkpoint_path)
        for name, module in self.modules.items():
            module.load_state_dict(state["modules"][name])
        losses = state.get("losses") or {"pretrain": {}, "joint": {"baseline": state["baseline"]}}  # older runs
        for name, loss in (("pretrain", self.pretrain_loss), ("joint", self.joint_loss)):
            for child, child_state in losses[name].items():
                loss.get_submodule(child).load_state_dict(child_state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch, self.update = state["progress"]["epoch"], state["progress"]["update"]
        self._restore_rng(state)
        return True

    def _restore_rng(self, state: dict) -> None:
        torch.set_rng_state(state["rng"])  # a data-parallel run's rank 0 state
        ranks = state.get("distributed", {}).get("world_size", 1)
        if ranks != 1:
            print(resharded_note(self.checkpoint_path, ranks, 1, self.epoch))

    def _stopped(self, what: str) -> str:
        """The message of a stop: what happened, when, and which checkpoint is left."""
        return (f"{what} at epoch {self.epoch}, update {self.update}; training stopped, the last good checkpoint "
                f"is {self.checkpoint_path}" + ("" if self.checkpoint_path.is_file() else " (none written yet)"))

    def _forward(self, loss_module: torch.nn.Module, batch: TensorDictBase):
        """``loss_module(batch)``; a FloatingPointError (e.g. the exact estimator's DP found no
        finite path) becomes a :class:`NonFiniteLossError`."""
        try:
            return loss_module(batch)
        except FloatingPointError as err:
            raise NonFiniteLossError(self._stopped(str(err))) from err

    def _total(self, losses: TensorDictBase) -> torch.Tensor:
        """The sum of the ``loss_*`` terms; a NaN/inf term or total raises :class:`NonFiniteLossError`."""
        terms = {k: v for k, v in losses.items() if k.startswith("loss_")}
        total = sum(terms.values())
        for name, value in {**terms, "loss": total}.items():
            if not torch.isfinite(value):
                raise NonFiniteLossError(self._stopped(f"{name} became {value.item()}"))
        return total

    def _apply(self, total: torch.Tensor) -> None:
        """Backpropagate ``total``, clip the gradients, step the optimiser."""
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(
                [p for g in self.optimizer.param_groups for p in g["params"]], self.grad_clip
            )
        self.optimizer.step()
        self.update += 1

    def step(self, loss_module: LossModule, batch: TensorDictBase) -> dict[str, float]:
        """One update of ``loss_module`` on ``batch``; returns its scalar values (as logged)."""
        losses = self._forward(loss_module, batch)
        self._apply(self._total(losses))
        return {k: float(v.detach()) for k, v in losses.items() if v.numel() == 1}

    def _out_of_time(self, start: float) -> bool:
        return self.max_minutes is not None and (time.monotonic() - start) / 60 > self.max_minutes

    def _loss_state(self, loss: LossModule | None) -> dict:
        """State of the loss's own submodules (e.g. a running baseline), the networks left out:
        they are checkpointed once, under ``modules``."""
        if loss is None:
            return {}
        networks = {id(m) for m in self.modules.values()}
        return {name: child.state_dict() for name, child in loss.named_children() if id(child) not in networks}

    def _set_schedules(self) -> None:
        joint_epoch = max(self.epoch - self.pretrain_epochs, 0)
        for hook in self.schedules:
            hook(joint_epoch)

    def fit(self) -> dict[str, float]:
        """Train until the last epoch (or the time budget); returns the last logged values."""
        start, last = time.monotonic(), {}
        self.batcher.epoch = self.epoch  # the same data order as an uninterrupted run
        for module in self.modules.values():
            module.train()
        while self.epoch < self.total_epochs:
            phase = "pretrain" if self.epoch < self.pretrain_epochs else "joint"
            loss_module = self.pretrain_loss if phase == "pretrain" else self.joint_loss
            self._set_schedules()
            batches = len(self.batcher) if self.batches_per_epoch is None else min(len(self.batcher), self.batches_per_epoch)
            bar = tqdm(total=batches, desc=f"{phase} epoch {self.epoch + 1}/{self.total_epochs}",
                       disable=not self.progress, leave=False)
            sums: dict[str, float] = {}
            for k, batch in enumerate(self.batcher):
                if k == batches:
                    break
                values = self.step(loss_module, batch)
                for key, value in values.items():
                    sums[key] = sums.get(key, 0.0) + value
                if self.logger is not None and self.update % self.log_every == 0:
                    for key, value in values.items():
                        self.logger.log_scalar(f"{phase}/{key}", value, step=self.update)
                postfix = {k: f"{v:.3g}" for k, v in values.items() if k.startswith("loss_")}
                if self.max_minutes is not None:  # the time left in the budget
                    postfix["left"] = f"{max(self.max_minutes - (time.monotonic() - start) / 60, 0):.1f}min"
                bar.set_postfix(postfix)
                bar.update()
            bar.close()
            last = {f"{phase}/{k}": v / max(batches, 1) for k, v in sums.items()}
            self.epoch += 1
            if self.logger is not None:
                for key, value in last.items():
                    self.logger.log_scalar(f"epoch/{key}", value, step=self.epoch)
            out_of_time = self._out_of_time(start)
            if self.epoch % self.checkpoint_every == 0 or self.epoch == self.total_epochs or out_of_time:
                self.save()
            if out_of_time:
                break
        return {k: v for k, v in last.items() if math.isfinite(v)}
