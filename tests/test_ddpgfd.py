"""DDPGfD pieces on toy cases: demonstrations mixed into every batch, the critic pretrained on the
demonstrations' returns, an annealed BC term; and demonstrations replayed through the real env."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from tvirl.rl import FlatActor, JointSpaceMap, SequenceDDPGLoss, make_critic
from tvirl.rl.actors import FLAT_STATE
from tvirl.rl.ddpgfd import (
    DEMO_RETURN,
    AnnealedWeight,
    anchor_loss,
    bc_command_loss,
    critic_return_loss,
    discounted_returns,
    mix_batches,
    normalised_actor_loss,
    replay_demonstrations,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
N, L, D = 6, 4, 3


def toy_actor(seed: int = 0) -> FlatActor:
    torch.manual_seed(seed)
    joint_map = JointSpaceMap.identity(state_dim=D, control_freq=20, max_joint_velocity=20.0)  # gain 1
    return FlatActor(D, D, joint_map, hidden_size=8, num_layers=1, prev_action=False)


def toy_critic(seed: int = 0):
    torch.manual_seed(seed)
    return make_critic([D], D, hidden=32, layers=2, in_keys=("observation",))


def demo_slices(seed: int = 0, n: int = N) -> TensorDict:
    """[n, L] demonstration slices of an expert whose command is tanh(s) / 2, in a world where
    s_{t+1} = 0.9 s_t and the reward is s_t[0]: the return-to-go is s_t[0] / (1 - 0.9 γ)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 1, D, generator=g) * 0.9 ** torch.arange(L + 1).view(1, -1, 1)
    expert = obs[:, :L].tanh() * 0.5
    reward = obs[:, :L, :1]
    zeros = torch.zeros(n, L, 1, dtype=torch.bool)
    td = TensorDict({
        "observation": obs[:, :L], "action": expert.clone(), ("expert", "action"): expert,
        FLAT_STATE[0]: torch.zeros(n, L, 1, 8), FLAT_STATE[1]: torch.zeros(n, L, 1, 8),
        "is_init": torch.zeros(n, L, 1, dtype=torch.bool),
        "next": {"observation": obs[:, 1:], "reward": reward, "done": zeros, "terminated": zeros.clone(),
                 "truncated": zeros.clone()},
    }, [n, L])
    td.set(DEMO_RETURN, reward / (1 - 0.9 * 0.9))
    return td


def test_discounted_returns_and_annealed_weight():
    r = torch.tensor([1.0, 0.0, 2.0])
    assert torch.allclose(discounted_returns(r, 0.5), torch.tensor([1.0 + 0.25 * 2.0, 1.0, 2.0]))
    w = AnnealedWeight(2.0, 100)
    assert [w(0), w(50), w(100), w(500)] == [2.0, 1.0, 0.0, 0.0]
    assert AnnealedWeight(0.0, 100)(0) == 0.0 and AnnealedWeight(1.0, 0)(0) == 0.0


def test_every_batch_holds_the_demonstration_slices_after_the_agents():
    agent = demo_slices(1, 4).reshape(-1).exclude(DEMO_RETURN, ("expert", "action"))
    agent.set("_ou_prev_noise", torch.ones(agent.shape[0], D))  # a key only the collector writes
    demo = demo_slices(2, 2).reshape(-1)
    mixed = mix_batches(agent, demo)
    assert mixed.shape == (16 + 8,)
    assert mixed["demo", "is_demo"].sum() == 8 and not mixed["demo", "is_demo"][:16].any()
    assert torch.equal(mixed["observation"][16:], demo["observation"])
    assert torch.equal(mixed["_ou_prev_noise"][16:], torch.zeros(8, D))
    assert DEMO_RETURN not in mixed.keys(True)  # agent-batch keys only
    # the sequence loss reads them as whole slices: 6 slices of L steps
    loss = SequenceDDPGLoss(toy_actor(), toy_critic(), sequence_length=L, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=0.9)
    out = loss(mixed.exclude(("demo", "is_demo"), "_ou_prev_noise"))
    assert torch.isfinite(out["loss_value"]) and torch.isfinite(out["loss_actor"])


def test_critic_pretraining_fits_the_demonstration_returns():
    """Before: a random critic's Q is far from the returns; after 300 return-regression steps its
    error on held-out demonstration steps is a small fraction of the returns' variance."""
    critic, train, test = toy_critic(), demo_slices(0, 64).reshape(-1), demo_slices(1, 32).reshape(-1)
    variance = float(test[DEMO_RETURN].var())
    with torch.no_grad():
        before = float(critic_return_loss(critic, test))
    optim = torch.optim.Adam(critic.parameters(), lr=3e-3)
    for _ in range(300):
        value = critic_return_loss(critic, train)
        optim.zero_grad()
        value.backward()
        optim.step()
    with torch.no_grad():
        after = float(critic_return_loss(critic, test))
    assert before > 0.5 * variance and after < 0.25 * variance, (before, after, variance)  # 15.3, 0.046, 13.8 measured


def test_recipe_critic_pretraining_also_starts_the_target_critic_there(tmp_path):
    from omegaconf import OmegaConf
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

    from hier_ddpg import pretrain_critic

    loss = SequenceDDPGLoss(toy_actor(), toy_critic(), sequence_length=L, delay_actor=True, delay_value=True)
    demos = demo_slices(0, 16).reshape(-1)
    demos.set(("collector", "traj_ids"), torch.arange(16).repeat_interleave(L))
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(demos.shape[0]), batch_size=16,
                                    sampler=SliceSampler(slice_len=L, traj_key=("collector", "traj_ids")))
    buffer.extend(demos)
    optim = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=3e-3)
    cfg = OmegaConf.create({"ddpgfd": {"critic_pretrain_updates": 50}, "optim": {"grad_clip": 10.0}})
    with torch.no_grad():
        before = float(critic_return_loss(loss.value_network, demos))
    pretrain_critic(cfg, loss, buffer, optim, torch.device("cpu"))
    with torch.no_grad():
        after = float(critic_return_loss(loss.value_network, demos))
    assert after < 0.5 * before, (before, after)
    for key, value in loss.value_network_params.items(True, True):
        assert torch.equal(loss.target_value_network_params.get(key), value), key
    SoftUpdate(loss, tau=0.5)  # the loss still takes its target updater


def test_bc_term_pulls_the_actor_to_the_expert_and_plain_ddpg_does_not():
    """A critic flat in the action gives DDPG no direction; the BC term alone moves the actor's
    commands on the demonstrations' states to the expert's."""
    train, test = demo_slices(0, 32), demo_slices(1, 16)

    def command_error(actor):
        with torch.no_grad():
            return float(bc_command_loss(actor, test))

    results = {}
    for weight in (0.0, 1.0):
        actor = toy_actor()
        loss = SequenceDDPGLoss(actor, _FlatCritic(), sequence_length=L, delay_actor=True, delay_value=True)
        loss.make_value_estimator(gamma=0.9)
        optim = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=1e-2)
        before = command_error(actor)
        for _ in range(200):
            total = loss(train.reshape(-1))["loss_actor"] + weight * bc_command_loss(actor, train, burn_in=1)
            optim.zero_grad()
            total.backward()
            optim.step()
        results[weight] = (before, command_error(actor))
    (b0, a0), (b1, a1) = results[0.0], results[1.0]
    assert b0 == b1 and abs(a0 - b0) < 1e-6 * max(b0, 1e-9) + 1e-9, results  # plain DDPG: no gradient, no move
    assert a1 < 0.2 * b1, results  # measured: 0.108 -> 0.0035 with the BC term, 0.108 -> 0.108 without


class _FlatCritic(torch.nn.Module):
    """Q(s, a) = 0 for every action: no deterministic policy gradient."""

    def __init__(self) -> None:
        super().__init__()
        self.bias = torch.nn.Parameter(torch.zeros(()))
        self.in_keys, self.out_keys = ["observation", "action"], ["state_action_value"]

    def forward(self, tensordict):
        obs = tensordict.get("observation")
        tensordict.set("state_action_value", self.bias.expand(*obs.shape[:-1], 1).clone())
        return tensordict


def test_demonstrations_replayed_through_the_env_reproduce_them():
    pytest.importorskip("robosuite")
    from omegaconf import OmegaConf

    from hier_ddpg_utils import env_kwargs, make_env
    from tvirl.envs import RobosuiteEnv, WaypointExpert, run_episode
    from tvirl.rl import DeterministicActor

    cfg = OmegaConf.create({"env": {"task": "Lift", "robot": "Sawyer", "max_steps": 200, "reward_shaping": True,
                                    "max_joint_velocity": 1.0, "control_freq": 20}})
    base = RobosuiteEnv(**env_kwargs(cfg))
    episode = run_episode(base, WaypointExpert(base), 7, noise=0.2)
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    actor = FlatActor(8, 8, joint_map, hidden_size=8, num_layers=1, prev_action=False)
    env = make_env(env_kwargs(cfg), joint_map, actor.make_tensordict_primer(), base=base)
    commands = [(7, torch.as_tensor(episode.actions), torch.as_tensor(episode.expert_actions))]
    demos = replay_demonstrations(env, DeterministicActor(actor), commands, gamma=0.9, first_traj_id=-5)
    base.close()
    T = episode.num_steps
    assert demos.shape == (T,)
    states = np.concatenate([episode.obs["joint_pos"], episode.obs["gripper"]], 1)
    np.testing.assert_allclose(demos["observation"].numpy(), states[:-1], atol=1e-5)  # the same episode again
    np.testing.assert_allclose(demos["action"].numpy(), episode.actions)
    np.testing.assert_allclose(demos["expert", "action"].numpy(), episode.expert_actions)
    np.testing.assert_allclose(demos["next", "reward"].squeeze(-1).numpy(), episode.rewards, atol=1e-5)
    ret = float(sum(0.9**t * r for t, r in enumerate(episode.rewards)))
    assert abs(float(demos[DEMO_RETURN][0]) - ret) < 1e-3
    assert (demos["collector", "traj_ids"] == -5).all()
    assert demos[FLAT_STATE[0]][1:].abs().sum() > 0  # the actor's own recurrent state along the demo


class _ScoreCritic(torch.nn.Module):
    """Q(s, a) = score(a): a critic that ranks commands by a fixed rule."""

    def __init__(self, score) -> None:
        super().__init__()
        self.score, self.in_keys, self.out_keys = score, ["observation", "action"], ["state_action_value"]

    def forward(self, tensordict):
        return tensordict.set("state_action_value", self.score(tensordict.get("action")).unsqueeze(-1))


def test_q_filter_clones_only_where_the_critic_ranks_the_expert_higher():
    actor, slices = toy_actor(), demo_slices(0, 8)
    expert = slices.get(("expert", "action"))
    plain = bc_command_loss(actor, slices, burn_in=1)
    # a critic that always prefers the expert's command: every step counts, as without the filter
    prefers_expert = _ScoreCritic(lambda a: -(a - expert).pow(2).sum(-1))
    assert torch.allclose(bc_command_loss(actor, slices, 1, q_filter=prefers_expert), plain)
    # one that always prefers the actor's: no BC at all
    prefers_actor = _ScoreCritic(lambda a: (a - expert).pow(2).sum(-1))
    assert float(bc_command_loss(actor, slices, 1, q_filter=prefers_actor)) == 0.0
    # one that prefers a larger first command: BC exactly on the steps where the expert's is larger
    with torch.no_grad():
        from torchrl.modules import set_recurrent_mode

        with set_recurrent_mode(True):
            command = actor(slices.clone(False)).get("action")
    keep = (expert[..., 0] > command[..., 0]).float()
    assert 0 < float(keep[:, 1:].mean()) < 1  # the toy case has both kinds of steps
    expected = ((command - expert).pow(2).mean(-1) * keep)[:, 1:].mean()
    filtered = bc_command_loss(actor, slices, 1, q_filter=_ScoreCritic(lambda a: a[..., 0]))
    assert torch.allclose(filtered, expected, atol=1e-6)
    filtered.backward()  # the gradient reaches the actor through the kept steps only
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_normalised_actor_loss_scales_ddpgs_gradient_by_alpha_over_the_mean_q():
    """TD3+BC's λ: the same actor gradient direction, its size α / |mean Q|."""
    actor = toy_actor()
    loss = SequenceDDPGLoss(actor, toy_critic(), sequence_length=L, delay_actor=True, delay_value=True)
    values = loss(demo_slices(0, 8).reshape(-1))
    params = [p for p in actor.parameters() if p.requires_grad]
    plain = torch.autograd.grad(values["loss_actor"], params, retain_graph=True, allow_unused=True)
    scaled = torch.autograd.grad(normalised_actor_loss(values["loss_actor"], 2.5), params, allow_unused=True)
    q = float(values["loss_actor"].detach().abs())
    assert q > 0 and any(g is not None and g.abs().sum() > 0 for g in plain)
    for g_plain, g_scaled in zip(plain, scaled):
        if g_plain is not None:
            assert torch.allclose(g_scaled, 2.5 / q * g_plain, rtol=1e-4, atol=1e-8)
    with pytest.raises(ValueError, match="alpha > 0"):
        normalised_actor_loss(torch.tensor(1.0), 0.0)


def test_anchor_loss_is_half_the_squared_distance_to_the_imitation_weights():
    loss = SequenceDDPGLoss(toy_actor(), toy_critic(), sequence_length=L, delay_actor=True, delay_value=True)
    params = loss.actor_network_params
    reference = params.detach().clone()
    assert float(anchor_loss(params, reference)) == 0.0
    trained = [v for v in params.values(True, True) if v.requires_grad]  # buffers stay where they are
    with torch.no_grad():
        for value in trained:
            value.add_(0.1)
    value = anchor_loss(params, reference)
    assert torch.allclose(value, torch.tensor(0.5 * 0.01 * sum(v.numel() for v in trained)), rtol=1e-4)
    grads = torch.autograd.grad(value, trained)
    assert all(torch.allclose(g, torch.full_like(g, 0.1), atol=1e-6) for g in grads)  # the pull: θ − θ₀
