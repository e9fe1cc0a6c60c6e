"""Downstream DDPG parts without robosuite: units map, TD targets through truncation, targets,
the sequence loss of recurrent actors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import SoftUpdate

from tvirl.data.contract import Trajectory
from tvirl.data.transforms import Normalize, RescaleGripper
from tvirl.rl import DeltaToCommand, FlatActor, JointSpaceMap, SequenceDDPGLoss, make_critic
from tvirl.rl.actors import FLAT_STATE
from tvirl.rl.normalization import ARM_DOF


def fitted_preprocessing(rng: np.random.Generator) -> tuple[list[dict], np.ndarray]:
    obs = rng.normal(size=(50, 8)) * 0.3
    obs[:, -1] = rng.uniform(-0.9, 0.3, size=50)
    traj = Trajectory(observation=obs.astype(np.float32), action=None, task=0, source="test")
    rescale, norm = RescaleGripper(dims=[-1]), Normalize()
    rescale.fit([traj])
    norm.fit([rescale(traj)])
    fitted = [rescale.config(), norm.config(), {"name": "state_difference_actions"}]
    return fitted, norm(rescale(traj)).observation


def test_joint_map_composes_the_fitted_preprocessing_and_derives_joint_velocities():
    rng = np.random.default_rng(0)
    fitted, expected = fitted_preprocessing(rng)
    m = JointSpaceMap.from_preprocessing(fitted, state_dim=8, control_freq=20, max_joint_velocity=2.0)
    # the raw observations are recovered from the normalised ones with the composed map
    raw = torch.as_tensor(expected) * m.obs_scale + m.obs_loc
    norm = m.observation_norm()
    out = norm._apply_transform(raw)
    assert torch.allclose(out, torch.as_tensor(expected), atol=1e-5)
    # a joint velocity v (rad/s) is a per-step change v / control_freq rad, i.e. v / 20 / scale
    v = torch.tensor([0.1, -0.2, 0.05, 0.0, 0.3, -0.1, 0.2])
    delta = torch.zeros(8)
    delta[:ARM_DOF] = v / 20.0 / m.obs_scale[:ARM_DOF]
    command = DeltaToCommand(m, "delta")(TensorDict({"delta": delta}, []))["action"]
    assert torch.allclose(command[:ARM_DOF] * 2.0, v, atol=1e-6)  # linear below the knee: command = v / v_max
    assert torch.allclose(m.command_to_delta(command), delta, atol=1e-4)
    # gripper: a change of one gripper_step in the env's gripper value commands 1 before the tanh
    assert math.isclose(float(m.gain[-1] * 0.1 / m.obs_scale[-1]), 1.0, rel_tol=1e-5)


def test_joint_map_refuses_downsampled_datasets():
    with pytest.raises(ValueError, match="downsample"):
        JointSpaceMap.from_preprocessing([{"name": "downsample", "factor": 20}], state_dim=8, control_freq=20,
                                         max_joint_velocity=1.0)


class _Critic(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, obs, action):
        return self.scale * (obs * 2.0).sum(-1, keepdim=True) + action.sum(-1, keepdim=True)


def tiny_loss(gamma: float = 0.9) -> SequenceDDPGLoss:
    actor = TensorDictModule(nn.Linear(2, 1), in_keys=["observation"], out_keys=["action"])
    with torch.no_grad():
        actor.module.weight.fill_(1.0)
        actor.module.bias.zero_()
    critic = TensorDictModule(_Critic(), in_keys=["observation", "action"], out_keys=["state_action_value"])
    loss = SequenceDDPGLoss(actor, critic, sequence_length=1, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=gamma)
    return loss


def test_td_target_bootstraps_through_truncation_not_termination():
    loss = tiny_loss(gamma=0.9)
    obs = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    nxt = torch.tensor([[1.0, 2.0], [3.0, 4.0], [0.5, 0.5]])
    terminated = torch.tensor([[False], [True], [False]])
    truncated = torch.tensor([[True], [False], [False]])
    batch = TensorDict({
        "observation": obs, "action": torch.zeros(3, 1),
        "next": {"observation": nxt, "reward": torch.tensor([[1.0], [2.0], [3.0]]),
                 "terminated": terminated, "truncated": truncated, "done": terminated | truncated},
    }, [3])
    target = loss.value_estimator.value_estimate(batch, target_params=loss._cached_target_params).squeeze(-1)
    # Q'(s', mu'(s')) = 2 * sum(s') + sum(s') (actor: a = sum of s')
    q_next = 3.0 * nxt.sum(-1)
    expected = torch.tensor([1.0 + 0.9 * q_next[0], 2.0, 3.0 + 0.9 * q_next[2]])
    assert torch.allclose(target, expected, atol=1e-5), (target, expected)


def test_soft_update_moves_targets_by_tau():
    loss = tiny_loss()
    updater = SoftUpdate(loss, tau=0.25)
    target_before = loss.target_actor_network_params.clone()
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(1.0)
    online = loss.actor_network_params.clone()
    updater.step()
    for key, value in loss.target_actor_network_params.items(True, True):
        want = 0.75 * target_before[key] + 0.25 * online[key]
        assert torch.allclose(value, want), key


def test_critic_warmup_updates_leave_the_actor_alone():
    import sys
    from pathlib import Path

    from omegaconf import OmegaConf

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    from hier_ddpg import update

    loss = tiny_loss()
    actor_optim = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=0.1)
    critic_optim = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=0.1)
    critic_before = loss.value_network_params.clone()
    cfg = OmegaConf.create({"optim": {"grad_clip": 10.0}, "ddpgfd": {"q_alpha": None}})
    batch = TensorDict({"observation": torch.randn(4, 2), "action": torch.randn(4, 1),
                        "next": {"observation": torch.randn(4, 2), "reward": torch.randn(4, 1),
                                 "terminated": torch.zeros(4, 1, dtype=torch.bool),
                                 "truncated": torch.zeros(4, 1, dtype=torch.bool),
                                 "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
    before = loss.actor_network_params.clone()
    update(cfg, loss, batch, actor_optim, critic_optim, train_actor=False)
    assert all(torch.equal(v, before[k]) for k, v in loss.actor_network_params.items(True, True))
    assert not all(torch.equal(v, critic_before[k]) for k, v in loss.value_network_params.items(True, True))
    update(cfg, loss, batch, actor_optim, critic_optim, train_actor=True)
    assert not all(torch.equal(v, before[k]) for k, v in loss.actor_network_params.items(True, True))


def test_sequence_loss_runs_the_recurrent_actor_over_slices_from_their_stored_state():
    torch.manual_seed(0)
    N, L, burn_in, gamma = 3, 4, 1, 0.9
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    actor = FlatActor(8, 8, joint_map, hidden_size=8, num_layers=2)
    critic = make_critic([8, 8], 8, hidden=16, layers=1, in_keys=("observation", "prev_action"))
    loss = SequenceDDPGLoss(actor, critic, sequence_length=L, burn_in=burn_in, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=gamma)
    # N recorded slices: L + 1 observations each, acted step by step from a random stored state
    obs, prev = torch.randn(N, L + 1, 8), torch.randn(N, L + 1, 8)
    state = tuple(torch.randn(N, 2, 8) for _ in FLAT_STATE)
    steps = []
    with torch.no_grad():
        for t in range(L + 1):
            td = TensorDict({"observation": obs[:, t], "prev_action": prev[:, t]}, [N])
            td.set(FLAT_STATE[0], state[0])
            td.set(FLAT_STATE[1], state[1])
            steps.append(actor(td))
            state = (td.get(("next", *FLAT_STATE[0])), td.get(("next", *FLAT_STATE[1])))
        rollout = torch.stack(steps, 1)
        q = critic(rollout.select("observation", "prev_action", "action"))["state_action_value"].squeeze(-1)
    played = torch.randn(N, L, 8)  # the (noisy) commands the collector sent
    reward = torch.randn(N, L, 1)
    batch = rollout[:, :L].select("observation", "prev_action", "recurrent_state").clone()
    batch.set("action", played)
    batch.set("next", TensorDict({"observation": obs[:, 1:], "prev_action": prev[:, 1:], "reward": reward,
                                  "recurrent_state": rollout[:, 1:]["recurrent_state"],
                                  "done": torch.zeros(N, L, 1, dtype=torch.bool),
                                  "terminated": torch.zeros(N, L, 1, dtype=torch.bool),
                                  "truncated": torch.zeros(N, L, 1, dtype=torch.bool)}, [N, L]))
    batch["recurrent_state"][:, 1:] = 50.0  # stale stored states inside a slice must not matter
    batch["next", "recurrent_state"][:, 1:] = 50.0
    out = loss(batch.reshape(-1))
    # actor: -Q(s_t, mu(s_t)) over the steps after burn-in, mu from the step-by-step rollout
    assert torch.allclose(out["loss_actor"], -q[:, burn_in:L].mean(), atol=1e-5)
    # critic: (Q(s_t, a_t) - r_t - gamma Q'(s_{t+1}, mu'(s_{t+1})))^2 over every step (targets = online at start)
    with torch.no_grad():
        pred = critic(batch.select("observation", "prev_action", "action"))["state_action_value"].squeeze(-1)
    target = reward.squeeze(-1) + gamma * q[:, 1:]
    assert torch.allclose(out["loss_value"], (pred - target).pow(2).mean(), atol=1e-4)
    with pytest.raises(ValueError, match="slices of 4 steps"):
        loss(batch.reshape(-1)[:-1])
    with pytest.raises(ValueError, match="burn_in"):
        SequenceDDPGLoss(actor, critic, sequence_length=4, burn_in=4)


def test_hierarchical_actor_on_a_recorded_slice_repeats_its_step_by_step_choices():
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import set_recurrent_mode

    from tvirl.modules import OptionLengths, TVIModelConfig, make_tvi_modules
    from tvirl.rl import PI_DELTA, HierarchicalActor

    torch.manual_seed(0)
    N, T = 2, 9
    joint_map = JointSpaceMap.identity(state_dim=8, control_freq=20, max_joint_velocity=1.0)
    config = TVIModelConfig(8, 8, estimator="reinforce", hidden_size=8, num_layers=2, z_dim=3, context_dim=4,
                            option_lengths=OptionLengths(2, 4))
    _, pi, eta = make_tvi_modules(config, action_key=PI_DELTA)
    actor = HierarchicalActor(eta, pi, joint_map)
    obs, prev, context = torch.randn(N, T, 8), torch.randn(N, T, 8), torch.randn(N, T, 4)
    td = actor.make_tensordict_primer().primers.zero((N,))  # what an env reset gives
    for key in td.keys(True, True):  # a slice from mid-episode: nonzero stored carry
        if td.get(key).is_floating_point():
            td.set(key, torch.randn_like(td.get(key)))
    td.set(("option", "steps"), torch.tensor([2, 1]))
    steps = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(T):
            td.update({"observation": obs[:, t], "prev_action": prev[:, t], "context": context[:, t]})
            td = actor(td)
            steps.append(td.exclude("next").clone())
            td = td["next"].clone()
        recorded = torch.stack(steps, 1)
        replay = recorded.select(*[k for k in actor.in_keys if k != "is_init"])
        with set_recurrent_mode(True):
            replay = actor(replay)
    assert recorded["option", "b"].any() and not recorded["option", "b"].all()
    for key in (("option", "b"), ("option", "z"), PI_DELTA, "action"):
        assert torch.allclose(replay[key].float(), recorded[key].float(), atol=1e-5), key


def test_demo_batch_for_pi_alone_has_z_zero_and_regular_options():
    from tvirl.modules import TVIModelConfig, make_tvi_modules
    from tvirl.rl import FlatActor, prepare_demo_batch

    batch = TensorDict({"observation": torch.randn(2, 7, 3), "action": torch.randn(2, 7, 3)}, [2, 7])
    _, pi, _ = make_tvi_modules(TVIModelConfig(3, 3, estimator="reinforce", hidden_size=4, num_layers=1, z_dim=4))
    out = prepare_demo_batch(batch.clone(), pi, option_length=3)
    assert torch.equal(out["prev_action"][:, 1:], batch["action"][:, :-1]) and not out["prev_action"][:, 0].any()
    assert out["option", "z"].shape == (2, 7, 4) and not out["option", "z"].any()
    assert out["option", "b"][0].tolist() == [True, False, False, True, False, False, True]
    assert out["option", "steps"][1].tolist() == [0, 1, 2, 3, 1, 2, 3]  # steps the option has lasted before t
    joint_map = JointSpaceMap.identity(state_dim=3, control_freq=20, max_joint_velocity=1.0)
    flat = FlatActor(3, 3, joint_map, hidden_size=4, num_layers=1, prev_action_key="a_prev")
    out = prepare_demo_batch(batch.clone(), flat)
    assert ("option", "b") not in out.keys(True) and torch.equal(out["a_prev"][:, 1:], batch["action"][:, :-1])
    _, renamed, _ = make_tvi_modules(TVIModelConfig(3, 3, estimator="reinforce", hidden_size=4, num_layers=1, z_dim=4),
                                     option_z_key="code", option_steps_key="age")
    out = prepare_demo_batch(batch.clone(), renamed, option_length=3)  # π's own keys
    assert out["code"].shape == (2, 7, 4) and out["age"][1].tolist() == [0, 1, 2, 3, 1, 2, 3]
