"""The flat VAE baseline: one z for a whole trajectory, decoded open-loop by a causal LSTM π.

Encoder: q's bidirectional LSTM over (s_t, a_t) and its Normal z head at the first step (one
z per trajectory). Decoder: :class:`~tvirl.modules.LowLevelPolicy` with z held constant,
i.e. exactly "TVI with one option", with the same sizes as TVI's networks when built from the
same model config. Trained with :class:`~tvirl.objectives.flat_vae.FlatVAELoss` (a torchrl
LossModule), Adam and whole-trajectory batches from :class:`~tvirl.data.TrajectoryBatcher`;
reconstructed from the true start state with the mean z, like TVI.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from tvirl.baselines.base import check_trajectories
from tvirl.baselines.tvi_adapter import PolicyRollout
from tvirl.data.contract import SourceData, Trajectory
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.data.storage import DemonstrationDataset
from tvirl.modules import LowLevelPolicy, OptionLengths, TVIModelConfig, VariationalNetwork
from tvirl.objectives.flat_vae import FlatVAELoss


class FlatVAE(PolicyRollout):
    """LSTM VAE with a single z per trajectory (the paper's flat VAE baseline).

    Args:
        hidden, layers, z_dim, min_scale: network sizes and the floor of the Normal scales;
            defaults: :class:`~tvirl.modules.TVIModelConfig`'s (TVI's).
        kl_weight: β of the KL term (per valid step, as in :class:`SkillVAELoss`).
        lr, grad_clip: Adam step size and gradient-norm clip.
        batch_size: trajectories per update.
        epochs: passes over the training split (``None``: until ``max_minutes``).
        max_minutes: wall-clock budget of :meth:`fit` (checked after every update).
        seed: seeds the initial weights, the batch order and z's samples.
        device: where training and reconstruction run.
    """

    name = "flat_vae"

    def __init__(
        self,
        *,
        hidden: int = TVIModelConfig.hidden_size,
        layers: int = TVIModelConfig.num_layers,
        z_dim: int = TVIModelConfig.z_dim,
        min_scale: float = TVIModelConfig.min_scale,
        kl_weight: float = 0.01,
        lr: float = 1e-3,
        grad_clip: float | None = 10.0,
        batch_size: int = 32,
        epochs: int | None = 50,
        max_minutes: float | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if epochs is None and max_minutes is None:
            raise ValueError("FlatVAE needs a stopping rule: epochs, max_minutes or both")
        self.hidden, self.layers, self.z_dim, self.min_scale = hidden, layers, z_dim, min_scale
        self.kl_weight, self.lr, self.grad_clip = kl_weight, lr, grad_clip
        self.batch_size, self.epochs, self.max_minutes = batch_size, epochs, max_minutes
        self.seed, self.device = seed, torch.device(device)
        self.history_: list[float] = []

    def build(self, state_dim: int) -> FlatVAELoss:
        """Fresh encoder, decoder and loss for ``state_dim``-dim states (actions: differences)."""
        torch.manual_seed(self.seed)
        sizes = dict(hidden_size=self.hidden, num_layers=self.layers, z_dim=self.z_dim, min_scale=self.min_scale)
        self.variational = VariationalNetwork(state_dim, state_dim, **sizes, option_lengths=OptionLengths(1, None)).to(self.device)
        self.low_level = LowLevelPolicy(state_dim, state_dim, **sizes).to(self.device)
        self.loss = FlatVAELoss(self.variational, self.low_level, kl_weight=self.kl_weight)
        self.state_dim_ = state_dim
        return self.loss

    def fit(self, train_trajectories: Sequence[np.ndarray]) -> FlatVAE:
        """Train on [T, D] state arrays (stored in a temporary dataset for the batcher)."""
        trajs = check_trajectories(train_trajectories, "train trajectory", self.min_length)
        source = SourceData(
            [Trajectory(t.astype(np.float32), action=np.diff(t, axis=0).astype(np.float32), source=f"train trajectory {i}")
             for i, t in enumerate(trajs)],
            info={"split": {"train": list(range(len(trajs))), "test": []}},
        )
        with tempfile.TemporaryDirectory(prefix="tvirl-flat-vae-") as root:
            dataset = DemonstrationDataset.from_source_data("train", source, {"source": "memory"}, root=root)
            return self.fit_dataset(dataset)

    def fit_dataset(self, dataset: DemonstrationDataset, split: str = "train") -> FlatVAE:
        """Train on a stored dataset's split (actions must be state differences)."""
        meta = dataset.metadata
        if meta["observation_dim"] != meta["action_dim"]:
            raise ValueError(
                f"dataset {dataset.dataset_id}: actions have {meta['action_dim']} dims, states "
                f"{meta['observation_dim']}; the flat VAE's rollout needs a_t = s_(t+1) - s_t"
            )
        loss = self.build(meta["observation_dim"])
        batcher = TrajectoryBatcher(dataset, split, self.batch_size, max_length=None, seed=self.seed, device=self.device)
        self.train_on(loss, batcher)
        return self

    def train_on(self, loss: FlatVAELoss, batcher: TrajectoryBatcher) -> list[float]:
        """Adam on the loss until ``epochs`` or ``max_minutes``; per-update losses in ``history_``."""
        optimizer = torch.optim.Adam(loss.parameters(), lr=self.lr)
        start, self.history_ = time.monotonic(), []
        epochs = self.epochs if self.epochs is not None else math.inf
        self.variational.train(), self.low_level.train()
        epoch = 0
        while epoch < epochs and not self._out_of_time(start):
            for batch in batcher:
                self.history_.append(self._step(loss, optimizer, batch))
                if self._out_of_time(start):
                    break
            epoch += 1
        self.epochs_done_ = epoch
        self.variational.eval(), self.low_level.eval()
        return self.history_

    def _out_of_time(self, start: float) -> bool:
        return self.max_minutes is not None and (time.monotonic() - start) / 60 > self.max_minutes

    def _step(self, loss: FlatVAELoss, optimizer: torch.optim.Optimizer, batch: TensorDict) -> float:
        out = loss(batch)
        total = out["loss_low_level"] + out["loss_kl"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"flat VAE loss became {total.item()} after {len(self.history_)} updates")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(loss.parameters(), self.grad_clip)
        optimizer.step()
        return float(total.detach())

    @torch.no_grad()
    def options(self, batch: TensorDict) -> tuple[torch.Tensor, None]:
        """The mean z of each row (q's z head at step 0), held over all its steps."""
        self.variational.eval()
        params = self.variational.params_module(batch.copy())
        z = params.get(self.variational.z_loc_key)[:, :1]
        return z.expand(-1, batch.shape[1], -1), None


__all__ = ["FlatVAE"]
