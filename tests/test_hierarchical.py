"""The hierarchical policy in env.rollout / a Collector, and step-by-step == full-sequence."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.modules import HierarchicalPolicy, OptionLengths, PreviousStepInputs, TVIModelConfig, make_tvi_modules

S, A, Z = 5, 3, 4


class PointEnv(EnvBase):
    """s_{t+1} = s_t + [a_t, 0]; terminates after ``horizon`` steps."""

    def __init__(self, horizon: int = 1000) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.horizon = horizon
        self.observation_spec = Composite(
            observation=Unbounded(shape=(S,)), count=Unbounded(shape=(1,), dtype=torch.int64)
        )
        self.action_spec = Unbounded(shape=(A,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict):
        return TensorDict(observation=torch.randn(S) * 0.1, count=torch.zeros(1, dtype=torch.int64))

    def _step(self, tensordict):
        obs = tensordict["observation"].clone()
        obs[:A] += tensordict["action"]
        count = tensordict["count"] + 1
        done = count >= self.horizon
        return TensorDict(
            observation=obs, count=count, reward=-obs.norm().view(1), done=done, terminated=done
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def make_policy(min_length=2, max_length=5, **kwargs):
    torch.manual_seed(0)
    config = TVIModelConfig(S, A, estimator="reinforce", hidden_size=8, num_layers=2, z_dim=Z,
                            option_lengths=OptionLengths(min_length, max_length), **kwargs)
    q, pi, eta = make_tvi_modules(config)
    return HierarchicalPolicy(eta, pi)


def test_rollout_respects_option_lengths_and_carries_state():
    policy = make_policy()
    env = TransformedEnv(PointEnv(), policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.RANDOM):
        ro = env.rollout(40, policy)
    assert ro.shape == (40,)
    b, steps = ro["option", "b"], ro["option", "steps"]
    assert b[0] and steps[0] == 0
    starts = torch.nonzero(b).flatten()
    lengths = torch.diff(starts)
    assert (lengths >= 2).all() and (lengths <= 5).all()
    z = ro["option", "z"]
    assert torch.equal((z[1:] == z[:-1]).all(-1), ~b[1:])  # z held between starts
    assert torch.equal(ro["prev_action"][1:], ro["action"][:-1])
    h = ro["recurrent_state", "pi_h"]
    assert (h[0] == 0).all() and (h[1:] != 0).any()
    assert torch.equal(ro["next", "recurrent_state", "eta_c"][:-1], ro["recurrent_state", "eta_c"][1:])


@pytest.mark.parametrize("pi_kwargs", [{}, {"low_level_phase": True, "low_level_scale": 0.1}])
def test_step_by_step_equals_full_sequence(pi_kwargs):
    policy = make_policy(**pi_kwargs)
    eta, pi = policy.high_level, policy.low_level
    env = TransformedEnv(PointEnv(), policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.RANDOM):
        ro = env.rollout(30, policy)
    td = ro.select("observation", "action", ("option", "b"), ("option", "z")).clone()
    with set_recurrent_mode(True):
        PreviousStepInputs()(td)
        lp_b, lp_z = eta.log_probs(td)
        lp_a = pi.get_dist(td).log_prob(td["action"])
    for key in ["prev_action", ("option", "prev_z"), ("option", "prev_b"), ("option", "steps")]:
        assert torch.equal(td[key], ro[key]), key
    assert torch.allclose(td["eta", "b_logits"], ro["eta", "b_logits"], atol=1e-5)
    assert torch.allclose(td["eta", "z_loc"], ro["eta", "z_loc"], atol=1e-5)
    assert torch.allclose(td["pi", "loc"], ro["pi", "loc"], atol=1e-5)
    assert torch.allclose(lp_b, ro["option", "b_log_prob"], atol=1e-5)
    assert torch.allclose(lp_z, ro["option", "z_log_prob"], atol=1e-5)
    assert torch.allclose(lp_a, ro["action_log_prob"], atol=1e-5)

    # greedy mode: a full-sequence greedy pass reproduces the greedy rollout's choices
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = env.rollout(30, policy)
        seq = greedy.select(
            "observation", "prev_action", ("option", "prev_z"), ("option", "prev_b"), ("option", "steps")
        ).clone()
        with set_recurrent_mode(True):
            eta(seq)
    assert torch.equal(seq["option", "b"], greedy["option", "b"])
    assert torch.allclose(seq["option", "z"], greedy["option", "z"], atol=1e-5)


def test_episode_reset_restarts_options_and_state():
    policy = make_policy()
    env = TransformedEnv(PointEnv(horizon=7), policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.RANDOM):
        ro = env.rollout(21, policy, break_when_any_done=False)
    first = torch.arange(21) % 7 == 0
    assert (ro["option", "steps"][first] == 0).all() and ro["option", "b"][first].all()
    assert (ro["recurrent_state", "eta_h"][first] == 0).all()
    assert (ro["prev_action"][first] == 0).all()


def test_collector_runs_the_policy():
    policy = make_policy()
    env = TransformedEnv(PointEnv(horizon=10), policy.make_tensordict_primer())
    collector = Collector(
        env, policy, frames_per_batch=15, total_frames=30, auto_register_policy_transforms=True
    )
    batches = [data for data in collector]
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 15
    data = torch.cat([b.reshape(-1) for b in batches])
    starts = torch.nonzero(data["option", "steps"] == 0).flatten()
    assert data["option", "b"][starts].all() and starts.numel() >= 3
