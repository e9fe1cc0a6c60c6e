"""Flat VAE baseline and the TVI adapter: loss, a known-answer reconstruction, the interface."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tvirl.baselines import score_methods
from tvirl.baselines.flat_vae import FlatVAE
from tvirl.baselines.tvi_adapter import TVIReconstruction, states_to_batch
from tvirl.data import contract as C
from tvirl.eval.reconstruction import infer_options, reconstruct_states
from tvirl.modules import OptionLengths, TVIModelConfig, make_tvi_modules
from tvirl.objectives import SkillVAELoss
from tvirl.objectives.flat_vae import FlatVAELoss

DIM = 2


def constant_velocity(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Straight lines s_t = s_0 + t v, 15-20 states, random start and velocity per trajectory."""
    out = []
    for _ in range(count):
        steps = rng.integers(15, 21)
        start, velocity = rng.normal(size=DIM) * 0.5, rng.uniform(-0.15, 0.15, size=DIM)
        out.append(start + np.arange(steps)[:, None] * velocity)
    return out


@pytest.fixture(scope="module")
def fitted() -> tuple[FlatVAE, list[np.ndarray]]:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    train, test = constant_velocity(rng, 64), constant_velocity(rng, 16)
    # min_scale 0.05: π can copy a_{t-1}, so only the first action needs z, and a tighter
    # scale floor lets that one action's error dominate (measured: worse held-out MSE)
    # 200 epochs: at 100, one of 4 seeds (seed 0, on an AMD EPYC host) had not fitted the lines yet (MSE 0.32;
    # the others 0.03-0.05); at 200 all four are below 0.025
    vae = FlatVAE(hidden=16, layers=1, z_dim=2, min_scale=0.05, lr=3e-3, batch_size=16, epochs=200, seed=0)
    return vae.fit(train), test


def test_loss_decreases(fitted) -> None:
    vae, _ = fitted
    history = np.array(vae.history_)
    assert len(history) == 200 * 4  # 64 trajectories in batches of 16, 200 epochs
    assert np.all(np.isfinite(history))
    assert history[-20:].mean() < history[:20].mean() - 2.0


def test_reconstructs_constant_velocity(fitted) -> None:
    """Held-out lines: MSE below 0.12 and below 20% of the MSE of staying at s_0 (0.54)."""
    vae, test = fitted
    mse = score_methods({"vae": vae}, test)["vae"]
    stay = np.mean([np.mean((t - t[0]) ** 2) for t in test])
    assert mse.mean() < 0.12
    assert mse.mean() < 0.2 * stay


def test_flat_vae_interface(fitted) -> None:
    vae, test = fitted
    recs = vae.reconstruct_many(test[:5])
    for rec, traj in zip(recs, test):
        assert rec.states.shape == traj.shape
        assert rec.boundaries is None and rec.segment_codes is None
        np.testing.assert_allclose(rec.states[0], traj[0], atol=1e-6)  # rolled out from s_0
    # padding in a batch does not change a trajectory's reconstruction
    np.testing.assert_allclose(vae.reconstruct(test[3]).states, recs[3].states, atol=1e-5)
    with pytest.raises(ValueError, match="trajectory 0: has 3 state dims; expected 2"):
        vae.reconstruct(np.zeros((10, 3)))
    with pytest.raises(RuntimeError, match="before fit"):
        FlatVAE(epochs=1).reconstruct(test[0])
    with pytest.raises(ValueError, match="stopping rule"):
        FlatVAE(epochs=None, max_minutes=None)


def test_flat_vae_loss_is_skill_vae_with_one_segment() -> None:
    """FlatVAELoss equals SkillVAELoss given a segmentation with a start only at step 0."""
    q, pi, _ = make_tvi_modules(TVIModelConfig(3, 3, estimator="reinforce", hidden_size=8, num_layers=1, z_dim=2, option_lengths=OptionLengths(1, None)))
    batch = states_to_batch([np.cumsum(np.random.default_rng(1).normal(size=(n, 3)), 0) for n in (9, 6)])
    batch.set(C.SKILL_BOUNDARY, torch.zeros(batch.shape, dtype=torch.bool))
    torch.manual_seed(0)
    flat = FlatVAELoss(q, pi, kl_weight=0.1)(batch)
    torch.manual_seed(0)
    given = SkillVAELoss(q, pi, kl_weight=0.1, use_segmentation=True)(batch)
    for key in ("loss_low_level", "loss_kl", "mean_segment_length"):
        torch.testing.assert_close(flat[key], given[key])
    assert float(flat["mean_segment_length"]) == pytest.approx(6.5)  # (8 + 5) steps, one segment per row


def test_tvi_adapter_matches_eval_rollout() -> None:
    """The adapter's states, boundaries and codes are q's greedy options and π's rollout."""
    torch.manual_seed(0)
    q, pi, _ = make_tvi_modules(TVIModelConfig(3, 3, estimator="reinforce", hidden_size=8, num_layers=1, z_dim=2, option_lengths=OptionLengths(2, 5)))
    rng = np.random.default_rng(2)
    trajs = [np.cumsum(rng.normal(size=(n, 3)) * 0.1, 0) for n in (12, 7)]
    tvi = TVIReconstruction(q, pi).fit(trajs)
    recs = tvi.reconstruct_many(trajs)
    batch = states_to_batch(trajs[:1])
    options = infer_options(q, batch)
    b, z = options.get(q.option_b_key)[0], options.get(q.option_z_key)
    expected = reconstruct_states(pi, batch.get(C.OBSERVATION)[:, 0], z)[0].double().numpy()
    np.testing.assert_allclose(recs[0].states, expected, atol=1e-6)
    np.testing.assert_array_equal(recs[0].boundaries, np.flatnonzero(b.numpy())[1:])
    assert recs[0].boundaries.size >= 2  # 11 steps in options of at most 5
    np.testing.assert_allclose(recs[0].segment_codes, z[0][b].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(tvi.reconstruct(trajs[1]).states, recs[1].states, atol=1e-5)
    assert recs[1].states.shape == (7, 3)
    q2, pi2, _ = make_tvi_modules(TVIModelConfig(3, 2, estimator="reinforce", hidden_size=8, num_layers=1, z_dim=2))
    with pytest.raises(ValueError, match="3 state dims but π acts in 2"):
        TVIReconstruction(q2, pi2).fit(trajs)
