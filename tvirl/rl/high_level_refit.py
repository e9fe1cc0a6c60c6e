"""Re-fit η on q's final MAP options with standardised inputs, before it drives the robot.

The exact estimator trains η jointly with q, behaviour-cloning options that move while q learns,
on raw inputs: the context spans orders of magnitude (a cube position varies by ~0.02 m, joint
velocities by ~1), so η's code at an option start barely depends on where the object is (on
Lift, teacher-forced on held-out demos, its code error was 0.84 of the codes' spread: little
better than the mean code; ``benchmarks/tvi_actor.py --oracle-demos``). :func:`refit_high_level`
minimises the same objective, −log η(b, z) of q's MAP options (q frozen, its mean codes), on
fixed targets with each input standardised by the demonstrations' statistics, then folds the
standardisation into η's first LSTM layer: the result is an ordinary
:class:`~tvirl.modules.HighLevelPolicy` of the same shape, reading raw inputs, that can be saved
in place of the checkpoint's η.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.data.contract import MASK
from tvirl.data.sampler import TrajectoryBatcher
from tvirl.modules import HighLevelPolicy
from tvirl.modules.hierarchical import PreviousStepInputs
from tvirl.modules.segmental import SegmentalPosterior
from tvirl.rl.bc import demo_statistics


def _standardised_inputs(eta: HighLevelPolicy, stats: dict) -> dict:
    """η's standardised input keys → (mean, std): s_t, a_{t−1} (the action's statistics), context."""
    obs_key, prev_key = eta.core.input_keys[:2]
    out = {obs_key: stats["observation"], prev_key: stats["action"]}
    context = [k for k in eta.core.input_keys if k == "context"]
    if context and "context" in stats:
        out[context[0]] = stats["context"]
    return {k: (m, torch.where(s > 1e-6, s, torch.ones_like(s))) for k, (m, s) in out.items()}


def fold_standardisation(eta: HighLevelPolicy, inputs: dict, sample: TensorDictBase) -> None:
    """Make η read raw inputs where it was trained on ``(x − mean) / std``: W ← W / std and
    b ← b − W (mean / std) on those columns of its first LSTM layer (exactly the same outputs)."""
    lstm, offset = eta.core.lstm, 0
    with torch.no_grad():
        for key in eta.core.input_keys:
            value = sample.get(key)
            width = 1 if value.dim() == sample.batch_dims else value.shape[-1]
            if key in inputs:
                mean, std = (v.to(lstm.weight_ih_l0) for v in inputs[key])
                cols = slice(offset, offset + width)
                weight = lstm.weight_ih_l0[:, cols] / std
                lstm.bias_ih_l0 -= weight @ mean
                lstm.weight_ih_l0[:, cols] = weight
            offset += width
    if offset != lstm.input_size:
        raise RuntimeError(f"η's inputs have {offset} features, its LSTM reads {lstm.input_size}")


def refit_high_level(eta: HighLevelPolicy, posterior: SegmentalPosterior, dataset, *, updates: int,
                     batch_size: int = 16, lr: float = 1e-3, seed: int = 0, grad_clip: float = 10.0,
                     device: torch.device | str = "cpu") -> list[float]:
    """Re-initialise and re-train ``eta`` in place on q's MAP options of the dataset's train split
    (whole demonstrations from a zero state, standardised inputs, then folded back); returns the
    loss per update (−log η(b, z) per valid step)."""
    if updates < 1:
        raise ValueError(f"refit_high_level needs updates >= 1, got {updates}")
    torch.manual_seed(seed)
    for module in eta.modules():
        if module is not eta and hasattr(module, "reset_parameters"):
            module.reset_parameters()
    inputs = _standardised_inputs(eta, demo_statistics(dataset))
    previous = PreviousStepInputs(posterior.action_key, eta.option_b_key, eta.option_z_key,
                                  prev_action_key=eta.core.input_keys[1], prev_b_key=eta.prev_b_key,
                                  prev_z_key=eta.prev_z_key, option_steps_key=eta.option_steps_key)
    batcher = TrajectoryBatcher(dataset, "train", batch_size, None, seed=seed, device=device)
    optim = torch.optim.Adam(eta.parameters(), lr=lr)
    losses, batches, sample = [], iter(batcher), None
    posterior.eval()
    while len(losses) < updates:
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(batcher)
            continue
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            batch = previous(posterior(batch))  # MAP starts and mean codes; a_{t−1}, b_{t−1}, z_{t−1}, counter
        scaled = batch.clone(False)
        for key, (mean, std) in inputs.items():
            scaled.set(key, (batch.get(key) - mean.to(device)) / std.to(device))
        with set_recurrent_mode(True):
            lp_b, lp_z = eta.log_probs(scaled)
        sample = scaled  # every η input, its own features (the age) included
        mask = batch.get(MASK)
        loss = -((lp_b + lp_z) * mask).sum() / mask.sum().clamp_min(1)
        optim.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(eta.parameters(), grad_clip)
        optim.step()
        losses.append(float(loss.detach()))
    fold_standardisation(eta, inputs, sample)
    return losses
