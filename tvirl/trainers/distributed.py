"""Data-parallel TVI training under ``torchrun``: DistributedDataParallel over the losses.

Every rank builds the same modules, losses and a sharded :class:`~tvirl.data.sampler.TrajectoryBatcher`
(its disjoint part of every global batch), and :class:`DistributedTVITrainer` runs the
:class:`~tvirl.trainers.TVITrainer` loop with three changes:

- the loss runs inside ``DistributedDataParallel``. A ``LossModule`` returns a TensorDict, which
  DDP's output traversal (it looks for tensors in tuples, lists and dicts to find the parameters
  a step used) does not enter, so DDP wraps a :class:`LossForward` that returns
  ``(total, losses)``: the summed ``loss_*`` terms as a plain tensor, and the TensorDict detached;
- every tvirl loss is a per-valid-step mean, so each rank's total is scaled by
  ``world_size · n_rank / n_global`` (valid steps): DDP's gradient average is then exactly the
  gradient of the global batch's per-step mean, however unevenly the padding falls. The logged
  values are the same weighted means, and the loss's own state (the REINFORCE running
  baseline) is re-averaged with those weights after every step, so every rank holds the state a
  single process would have after the global batch;
- rank 0 alone writes checkpoints (holding every rank's RNG state), logs and progress. A NaN on
  any rank, the time budget, and a lost peer are decided collectively, so no rank is left
  waiting in a collective: every rank stops with the same message and the last checkpoint,
  written atomically, stays intact.
"""

from __future__ import annotations

import functools
import gc
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from tvirl.checkpoint import save_checkpoint
from tvirl.trainers.tvi import NonFiniteLossError, TVITrainer, resharded_note


class RankFailureError(RuntimeError):
    """Another rank died or stopped answering; training stopped."""


@dataclass(frozen=True)
class World:
    """This process's place in the process group: rank, number of ranks, its device."""

    rank: int
    size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_world(device: torch.device, timeout_minutes: float = 30.0) -> World | None:
    """Join the process group ``torchrun`` describes (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``,
    ``MASTER_ADDR``/``PORT`` in the environment): NCCL when ``device`` is CUDA (each rank on
    ``cuda:LOCAL_RANK``), gloo on CPU. ``None`` in a plain single-process run."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return None
    missing = [k for k in ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise RuntimeError(f"WORLD_SIZE={size} but {missing} are not set: launch with torchrun")
    local_rank = int(os.environ["LOCAL_RANK"])
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                timeout=timedelta(minutes=timeout_minutes))
    return World(dist.get_rank(), dist.get_world_size(), local_rank, device)


def sampling_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s sampling noise (z, b draws): distinct per rank, so the
    shards do not share noise."""
    return seed + 100_003 * (rank + 1)


def loss_state_buffers(loss: nn.Module, networks, floating: bool = True) -> list[torch.Tensor]:
    """Buffers of ``loss``'s own submodules (its state, e.g. a running baseline), the
    ``networks`` left out; the floating-point ones (those merged across ranks) by default."""
    skip = {id(m) for m in networks}
    return [b for child in loss.children() if id(child) not in skip for b in child.buffers()
            if b.is_floating_point() or not floating]


class LossForward(nn.Module):
    """The run's losses by name; ``forward(batch, name)`` is ``losses[name](batch)`` as
    ``(total, losses)``, the form DDP can wrap (see the module docstring). One module for every
    phase: two DDP wrappers over shared parameters would both hook their gradients."""

    def __init__(self, losses: dict[str, nn.Module]) -> None:
        super().__init__()
        self.losses = nn.ModuleDict(losses)

    def forward(self, batch: TensorDictBase, name: str) -> tuple[torch.Tensor, TensorDictBase]:
        losses = self.losses[name](batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        return total, losses.detach()


class DistributedTVITrainer(TVITrainer):
    """:class:`~tvirl.trainers.TVITrainer` on one rank of a data-parallel run.

    Args (besides the base class's, with ``batcher`` this rank's shard and ``logger`` only on
    rank 0):
        world: from :func:`init_world`.
        seed: the run's seed; rank ``r`` draws its sampling noise from :func:`sampling_seed`.
        mask_key: the batch's valid-step mask (the losses' ``tensor_keys.mask``), whose count
            weights every rank's share.
    """

    def __init__(self, *args, world: World, seed: int, mask_key=("collector", "mask"), **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.world, self.seed, self.mask_key = world, seed, mask_key
        self._wrapped: DistributedDataParallel | None = None
        torch.manual_seed(sampling_seed(seed, world.rank))

    def close(self) -> None:
        """Drop the DDP wrapper (its reducer holds the process group): call before
        ``destroy_process_group``, or its teardown at exit can wait on a peer forever."""
        self._wrapped = None
        gc.collect()

    # ------------------------------------------------------------------ collectives
    def _all_reduce(self, values: torch.Tensor) -> torch.Tensor:
        values = values.to(self.world.device)
        try:
            dist.all_reduce(values)
        except RuntimeError as err:
            raise RankFailureError(self._lost(err)) from err
        return values.cpu()

    def _lost(self, err: BaseException) -> str:
        return self._stopped(f"rank {self.world.rank} lost contact with the other ranks (one died or was "
                             f"killed: {str(err).splitlines()[0] if str(err) else type(err).__name__})")

    def _ddp(self) -> DistributedDataParallel:
        """The DDP wrapper of the losses, built at the first step. ``find_unused_parameters``
        when there is a pretraining loss: it leaves q's termination head and η without a
        gradient, which must stay ``None`` (not a reduced zero: Adam would count a step for it).
        No buffer broadcast before each forward: the networks' buffers never change in
        training and the loss's state is merged after every step."""
        if self._wrapped is None:
            losses = {"pretrain": self.pretrain_loss, "joint": self.joint_loss}
            losses = {k: v for k, v in losses.items() if v is not None}
            device_ids = [self.world.device.index] if self.world.device.type == "cuda" else None
            self._wrapped = DistributedDataParallel(LossForward(losses), device_ids=device_ids,
                                                    find_unused_parameters=len(losses) > 1,
                                                    skip_all_reduce_unused_params=len(losses) > 1,
                                                    forward_sync_buffers=False)
        return self._wrapped

    # ------------------------------------------------------------------ one update
    def step(self, loss_module, batch: TensorDictBase) -> dict[str, float]:
        world = self.world
        count = batch.get(self.mask_key).sum().float().cpu()
        name = "pretrain" if loss_module is self.pretrain_loss else "joint"
        error, total, losses = None, None, None
        try:
            total, losses = self._forward(functools.partial(self._ddp(), name=name), batch)
            self._total(losses)  # raises on a NaN/inf term
        except NonFiniteLossError as err:
            error = str(err)
        flags = torch.zeros(1 + world.size)
        flags[0] = count
        flags[1 + world.rank] = error is not None
        flags = self._all_reduce(flags)
        failed = [r for r in range(world.size) if flags[1 + r] > 0]
        if failed:
            raise NonFiniteLossError(error or self._stopped(f"rank(s) {failed} found a non-finite loss"))
        share = count / flags[0]  # this rank's fraction of the global batch's valid steps
        try:
            self._apply(total * (world.size * share).to(total.device))
        except RuntimeError as err:  # the gradient all-reduce
            raise RankFailureError(self._lost(err)) from err
        keys = sorted(k for k, v in losses.items() if v.numel() == 1)
        buffers = loss_state_buffers(loss_module, self.modules.values())
        local = torch.cat([torch.stack([losses.get(k).float().cpu() for k in keys]),
                           *[b.detach().float().cpu().reshape(-1) for b in buffers]]) * share
        merged = self._all_reduce(local)
        offset = len(keys)
        for b in buffers:
            b.copy_(merged[offset:offset + b.numel()].view_as(b).to(b.dtype))
            offset += b.numel()
        return {k: float(v) for k, v in zip(keys, merged[:len(keys)])}

    def _out_of_time(self, start: float) -> bool:
        """Any rank over the budget stops all of them (after the same epoch)."""
        return bool(self._all_reduce(torch.tensor([float(super()._out_of_time(start))]))[0] > 0)

    # ------------------------------------------------------------------ checkpoints
    def save(self):
        """Rank 0 writes the checkpoint, with every rank's RNG state (a collective)."""
        states = [None] * self.world.size
        try:
            dist.all_gather_object(states, torch.get_rng_state())
        except RuntimeError as err:
            raise RankFailureError(self._lost(err)) from err
        if not self.world.is_main:
            return self.checkpoint_path
        state = self.state_dict()
        state["distributed"] = {"world_size": self.world.size, "rng": states}
        return save_checkpoint(state, self.checkpoint_path)

    def _restore_rng(self, state: dict) -> None:
        """Each rank's own RNG state when the world size is the checkpoint's; otherwise the
        ranks are re-seeded (the global batches are the same, re-sharded) and rank 0 says so."""
        saved = state.get("distributed", {"world_size": 1, "rng": [state["rng"]]})
        if saved["world_size"] == self.world.size:
            torch.set_rng_state(saved["rng"][self.world.rank])
            return
        torch.manual_seed(sampling_seed(self.seed + self.epoch, self.world.rank))
        if self.world.is_main:
            print(resharded_note(self.checkpoint_path, saved["world_size"], self.world.size, self.epoch))
