"""TVI (a trained q and π) as a :class:`ReconstructionBaseline`, scored like every baseline.

A held-out trajectory of states s_1..s_T becomes a one-row batch of transitions (a_t =
s_{t+1} − s_t, the training data's actions), q segments it deterministically (greedy b,
mean z held within options) and π is rolled out open-loop from the true start state
(:mod:`tvirl.eval.reconstruction`). The reconstruction holds all T states (the first is the
given start state), like the DMP baselines', so :func:`~tvirl.baselines.base.score_methods`
compares every method on the same steps and dims.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from tvirl.baselines.base import Reconstruction, ReconstructionBaseline
from tvirl.data import contract as C
from tvirl.eval.reconstruction import infer_options, reconstruct_states
from tvirl.modules import LowLevelPolicy, VariationalNetwork


def states_to_batch(trajectories: Sequence[np.ndarray], device: torch.device | str = "cpu") -> TensorDict:
    """A right-padded [B, T_max − 1] batch of transitions from [T, D] state arrays.

    Row t holds ``observation`` s_t, ``action`` s_{t+1} − s_t, ``("next", "observation")``
    s_{t+1}, ``is_init`` (step 0) and the validity mask ``("collector", "mask")``.
    """
    steps = [len(t) - 1 for t in trajectories]
    width, dim = max(steps), trajectories[0].shape[1]
    obs = torch.zeros(len(trajectories), width + 1, dim)
    mask = torch.zeros(len(trajectories), width, dtype=torch.bool)
    for row, (traj, n) in enumerate(zip(trajectories, steps)):
        obs[row, : n + 1] = torch.as_tensor(traj, dtype=torch.float32)
        mask[row, :n] = True
    action = (obs[:, 1:] - obs[:, :-1]) * mask.unsqueeze(-1)
    is_init = torch.zeros_like(mask)
    is_init[:, 0] = True
    return TensorDict(
        {C.OBSERVATION: obs[:, :-1] * mask.unsqueeze(-1), C.ACTION: action, C.IS_INIT: is_init,
         C.MASK: mask, C.NEXT: {C.OBSERVATION: obs[:, 1:] * mask.unsqueeze(-1)}},
        batch_size=[len(trajectories), width],
    ).to(device)


class PolicyRollout(ReconstructionBaseline):
    """Shared part of the learned baselines: options per step → open-loop π rollout, in batches.

    Subclasses implement :meth:`options` (per-step z [B, T−1, Dz], start flags [B, T−1]
    or ``None`` for a method without segments).
    """

    min_length = 2
    low_level: LowLevelPolicy
    device: torch.device
    batch_size: int = 64

    def options(self, batch: TensorDict) -> tuple[torch.Tensor, torch.Tensor | None]:
        raise NotImplementedError

    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        return self.reconstruct_many([trajectory])[0]

    @torch.no_grad()
    def reconstruct_many(self, trajectories: Sequence[np.ndarray]) -> list[Reconstruction]:
        trajs = [self._check_fitted(t, i) for i, t in enumerate(trajectories)]
        self.low_level.eval()
        out: list[Reconstruction] = []
        for first in range(0, len(trajs), self.batch_size):
            chunk = trajs[first : first + self.batch_size]
            batch = states_to_batch(chunk, self.device)
            z, starts = self.options(batch)
            predicted = reconstruct_states(self.low_level, batch.get(C.OBSERVATION)[:, 0], z, starts).cpu().double()
            for row, traj in enumerate(chunk):
                n = len(traj) - 1
                states = predicted[row, : n + 1].numpy()
                if starts is None:
                    out.append(Reconstruction(states))
                    continue
                flags = starts[row, :n].cpu().numpy().astype(bool)
                flags[0] = True
                codes = z[row, :n][torch.as_tensor(flags, device=z.device)].cpu().double().numpy()
                out.append(Reconstruction(states, np.flatnonzero(flags)[1:], codes))
        return out


class TVIReconstruction(PolicyRollout):
    """A trained TVI model (q and π) behind the baselines' interface.

    :meth:`fit` does not train (train with :class:`~tvirl.trainers.TVITrainer` or the
    ``tvi_offline`` recipe first); it checks the data's state dim against π's. Boundaries are
    q's greedy option starts; segment codes are the options' mean z.
    """

    name = "tvi"

    def __init__(
        self,
        variational: VariationalNetwork,
        low_level: LowLevelPolicy,
        *,
        state_dim: int | None = None,
        device: torch.device | str = "cpu",
        batch_size: int = 64,
    ) -> None:
        self.variational, self.low_level = variational, low_level
        self.device, self.batch_size = torch.device(device), batch_size
        self.state_dim_ = state_dim

    def fit(self, train_trajectories: Sequence[np.ndarray]) -> TVIReconstruction:
        """Validate the training data's dims; the model is already trained."""
        super().fit(train_trajectories)
        action_dim = self.low_level.action_dim
        if self.state_dim_ != action_dim:
            raise ValueError(
                f"the trajectories have {self.state_dim_} state dims but π acts in {action_dim} "
                "dims; the open-loop rollout needs actions that are state differences"
            )
        return self

    def options(self, batch: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        self.variational.eval()
        options = infer_options(self.variational, batch)
        return options.get(self.variational.option_z_key), options.get(self.variational.option_b_key)
