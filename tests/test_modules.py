"""q, π, η modules, option helpers and distributions (tiny sizes)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from tvirl.modules import (
    ConstrainedBernoulli,
    EpsilonSchedule,
    OptionLengths,
    OptionNormal,
    OptionTermination,
    PreviousStepInputs,
    TVIModelConfig,
    WarmupSchedule,
    constrained_starts,
    hold,
    make_tvi_modules,
    open_loop_rollout,
    option_index,
    steps_in_option,
)

S, A, Z = 5, 3, 4


def tiny(min_length=2, max_length=5, epsilon=0.0, **kwargs):
    """Small (q, π, η); ``*_key`` arguments rename keys, the rest are TVIModelConfig fields."""
    torch.manual_seed(0)
    keys = {k: kwargs.pop(k) for k in list(kwargs) if k.endswith("_key")}
    config = TVIModelConfig(S, A, estimator="reinforce", **{"hidden_size": 8, "num_layers": 2, "z_dim": Z, **kwargs},
                            option_lengths=OptionLengths(min_length, max_length))
    return make_tvi_modules(config, epsilon=epsilon, **keys)


def batch(lengths=(12, 7, 9), seed=1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    B, T = len(lengths), max(lengths)
    mask = torch.arange(T)[None] < torch.tensor(lengths)[:, None]
    obs = torch.randn(B, T, S, generator=g) * mask[..., None]
    act = torch.randn(B, T, A, generator=g) * mask[..., None]
    return TensorDict({"observation": obs, "action": act, ("collector", "mask"): mask}, [B, T])


def reference_starts(decision: torch.Tensor, min_length: int, max_length: int | None) -> torch.Tensor:
    """The constrained process written as the obvious loop over time (test oracle)."""
    out = torch.zeros_like(decision, dtype=torch.bool)
    for row in range(decision.shape[0]):
        steps = 0
        for t in range(decision.shape[1]):
            if steps == 0 or (max_length is not None and steps >= max_length):
                b = True
            elif steps < min_length:
                b = False
            else:
                b = bool(decision[row, t])
            out[row, t] = b
            steps = 1 if b else steps + 1
    return out


@pytest.mark.parametrize("min_length,max_length", [(1, None), (1, 3), (3, 3), (2, 6), (4, None), (12, 16)])
def test_constrained_starts_match_sequential_process(min_length, max_length):
    g = torch.Generator().manual_seed(min_length * 10 + (max_length or 0))
    decision = torch.rand(6, 40, generator=g) < 0.3
    got = constrained_starts(decision, min_length, max_length)
    assert torch.equal(got, reference_starts(decision, min_length, max_length))
    steps = steps_in_option(got)
    assert got[:, 0].all()
    lengths = torch.diff(torch.nonzero(got[0]).flatten())
    assert (lengths >= min_length).all()
    if max_length is not None:
        assert (lengths <= max_length).all()
        assert steps.max() <= max_length


def test_option_helpers():
    start = torch.tensor([[1, 0, 0, 1, 0, 1, 1, 0]], dtype=torch.bool)
    assert option_index(start).tolist() == [[0, 0, 0, 1, 1, 2, 3, 3]]
    assert steps_in_option(start).tolist() == [[0, 1, 2, 3, 1, 2, 1, 1]]
    values = torch.arange(8.0).view(1, 8, 1).expand(1, 8, 2)
    assert hold(values, start)[0, :, 0].tolist() == [0, 0, 0, 3, 3, 5, 6, 6]


def test_option_termination_log_prob_by_hand():
    logits = torch.tensor([[0.3, -1.0, 2.0, 0.5, -0.2, 1.5, 0.1]])
    b = torch.tensor([[1, 0, 1, 0, 0, 1, 0]], dtype=torch.bool)  # min 2, max 3
    dist = OptionTermination(logits, min_length=2, max_length=3, epsilon=0.0)
    bern = D.Bernoulli(logits=logits)
    expected = torch.zeros(1, 7)
    # t=0 forced start; t=1 forced 0 (steps 1 < 2); t=2 free; t=3 forced 0; t=4 free;
    # t=5 forced start (steps 3 >= 3); t=6 forced 0.
    for t in (2, 4):
        expected[0, t] = bern.log_prob(b.float())[0, t]
    assert torch.allclose(dist.log_prob(b), expected)
    eps = 0.2
    mixed = D.Bernoulli(probs=(1 - eps) * torch.sigmoid(logits) + eps / 2)
    lp = OptionTermination(logits, 2, 3, epsilon=eps).log_prob(b)
    assert torch.allclose(lp[0, [2, 4]], mixed.log_prob(b.float())[0, [2, 4]], atol=1e-6)
    assert OptionTermination(logits, 2, 3).deterministic_sample.tolist() == [
        [True, False, True, False, False, True, False]
    ]


def test_constrained_bernoulli_and_option_normal_log_probs():
    logits = torch.tensor([0.4, -0.3, 1.2, 0.8])
    steps = torch.tensor([0, 1, 2, 5])  # forced start, forced continue, free, forced start (max 5)
    dist = ConstrainedBernoulli(logits, steps, min_length=2, max_length=5)
    b = dist.sample()
    assert b[0] and not b[1] and b[3]
    value = torch.tensor([True, False, False, True])
    lp = dist.log_prob(value)
    assert lp[[0, 1, 3]].abs().max() == 0
    assert torch.isclose(lp[2], D.Bernoulli(logits=logits[2]).log_prob(torch.tensor(0.0)))

    loc, scale = torch.randn(2, 6, Z), torch.rand(2, 6, Z) + 0.5
    start = torch.tensor([[1, 0, 0, 1, 0, 0], [1, 1, 0, 0, 0, 1]], dtype=torch.bool)
    normal = OptionNormal(loc, scale, start)
    z = normal.rsample()
    by_hand = D.Normal(loc, scale).log_prob(z).sum(-1) * start
    assert torch.allclose(normal.log_prob(z), by_hand)
    eps = 0.3
    wide = OptionNormal(loc, scale, start, epsilon=eps)
    expected = D.Normal(loc, (scale**2 + eps**2).sqrt()).log_prob(z).sum(-1) * start
    assert torch.allclose(wide.log_prob(z), expected)
    previous = torch.randn(2, 6, Z)
    stepwise = OptionNormal(loc, scale, start, previous=previous).deterministic_sample
    assert torch.equal(stepwise[~start], previous[~start]) and torch.equal(stepwise[start], loc[start])


def test_q_padding_gives_unpadded_result():
    q, _, _ = tiny()
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        padded = q(td.clone())
        for row, length in enumerate((12, 7, 9)):
            single = q(td[row : row + 1, :length].clone())
            for key in [
                ("q", "features"),
                ("q", "b_logits"),
                ("q", "z_loc"),
                ("q", "z_scale"),
                ("option", "b"),
                ("option", "z"),
            ]:
                a, b = padded.get(key)[row, :length], single.get(key)[0]
                assert torch.allclose(a.float(), b.float(), atol=1e-6), key
    # padding content does not matter either
    noisy = td.clone()
    noisy["observation"][~noisy["collector", "mask"]] = 7.0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        other = q(noisy)
    m = td["collector", "mask"]
    assert torch.allclose(other["q", "z_loc"][m], padded["q", "z_loc"][m], atol=1e-6)


def test_q_rejects_holes_in_mask():
    q, _, _ = tiny()
    td = batch()
    td["collector", "mask"][0, 3] = False
    with pytest.raises(RuntimeError) as err:  # tensordict wraps the module's ValueError
        q(td)
    assert isinstance(err.value.__cause__, ValueError)
    assert "padding must be at the end" in str(err.value.__cause__)


def test_q_z_hold_and_log_probs():
    q, _, _ = tiny(min_length=1, max_length=None, epsilon=0.2)
    td = batch()
    with set_exploration_type(ExplorationType.RANDOM):
        q(td)
    b, z = td["option", "b"], td["option", "z"]
    assert b[:, 0].all()
    same_as_previous = (z[:, 1:] == z[:, :-1]).all(-1)
    assert torch.equal(same_as_previous, ~b[:, 1:])  # z changes exactly where b = 1
    assert z.requires_grad  # reparameterised
    dist = D.Normal(td["q", "z_loc"], (td["q", "z_scale"] ** 2 + 0.2**2).sqrt())
    expected = dist.log_prob(z).sum(-1) * b
    assert torch.allclose(td["option", "z_log_prob"], expected, atol=1e-5)
    assert (td["option", "b_log_prob"][:, 0] == 0).all()


def test_q_deterministic_mode_and_epsilon():
    q, _, _ = tiny()
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = q(td.clone())
        b = q(td.clone())
    assert torch.equal(a["option", "b"], b["option", "b"]) and torch.equal(a["option", "z"], b["option", "z"])
    assert torch.allclose(a["option", "z"], hold(a["q", "z_loc"], a["option", "b"]))
    q.epsilon = 0.5
    assert q.epsilon == 0.5 and all(m.distribution_kwargs["epsilon"] == 0.5 for m in q.probabilistic_modules)
    with pytest.raises(ValueError):
        q.epsilon = 1.5


def test_pi_and_eta_log_probs_by_hand():
    q, pi, eta = tiny()
    td = batch()
    with set_exploration_type(ExplorationType.RANDOM), set_recurrent_mode(True):
        q(td)
        PreviousStepInputs()(td)
        lp_a = pi.get_dist(td).log_prob(td["action"])
        lp_b, lp_z = eta.log_probs(td)
    expected_a = D.Normal(td["pi", "loc"], td["pi", "scale"]).log_prob(td["action"]).sum(-1)
    assert torch.allclose(lp_a, expected_a, atol=1e-6)
    b = td["option", "b"]
    expected_z = D.Normal(td["eta", "z_loc"], td["eta", "z_scale"]).log_prob(td["option", "z"]).sum(-1) * b
    assert torch.allclose(lp_z, expected_z, atol=1e-6)
    steps = steps_in_option(b)
    free = (steps >= 2) & (steps < 5)
    expected_b = torch.where(free, D.Bernoulli(logits=td["eta", "b_logits"]).log_prob(b.float()), 0.0)
    assert torch.allclose(lp_b, expected_b, atol=1e-6)
    # the shifted inputs
    assert (
        torch.equal(td["prev_action"][:, 1:], td["action"][:, :-1]) and (td["prev_action"][:, 0] == 0).all()
    )
    assert torch.equal(td["option", "prev_z"][:, 1:], td["option", "z"][:, :-1])


def test_eta_task_and_context_inputs():
    _, _, eta = tiny(num_tasks=3, context_dim=2)
    td = batch()
    B, T = td.shape
    td["task"] = torch.randint(0, 3, (B, T))
    td["context"] = torch.randn(B, T, 2)
    td["prev_action"] = torch.zeros(B, T, A)
    td["option", "prev_z"] = torch.zeros(B, T, Z)
    td["option", "prev_b"] = torch.zeros(B, T, dtype=torch.bool)
    td["option", "steps"] = torch.zeros(B, T, dtype=torch.long)
    with set_recurrent_mode(True):
        out = eta.params_module(td.clone())
        td2 = td.clone()
        td2["task"] = (td["task"] + 1) % 3
        out2 = eta.params_module(td2)
    assert not torch.allclose(out["eta", "b_logits"], out2["eta", "b_logits"])


def test_factory_sizes_and_key_overrides():
    paper = TVIModelConfig(16, 16, estimator="reinforce", hidden_size=128, num_layers=8, z_dim=64)
    q, pi, eta = make_tvi_modules(paper)
    assert len(q.encoder.forward_layers) == 8 and q.encoder.hidden_size == 128 and q.z_dim == 64
    assert pi.core.lstm.num_layers == 8 and pi.core.lstm.hidden_size == 128
    assert q.option_lengths == eta.option_lengths == OptionLengths(10, 26)
    q, pi, _ = tiny(observation_key="obs", option_z_key=("skills", "z"))
    assert "obs" in q.in_keys and ("skills", "z") in pi.in_keys
    with pytest.raises(TypeError, match="unknown key"):
        tiny(obs_key="x")


def test_schedules():
    eps = EpsilonSchedule()
    assert (
        eps(0) == pytest.approx(0.3)
        and eps(15) == pytest.approx(0.175)
        and eps(30) == eps(99) == pytest.approx(0.05)
    )
    w = WarmupSchedule(0.01, 1.0, warmup_steps=5)
    assert w(4) == 0.01 and w(5) == 1.0
    assert math.isclose(EpsilonSchedule(0.3, 0.05, 0)(0), 0.05)


def test_open_loop_rollout_matches_a_full_sequence_pass():
    _, pi, _ = tiny()
    B, T = 3, 15
    z = torch.randn(B, T, Z)
    s0 = torch.randn(B, S)
    # state-difference dynamics on the first A dims
    step = lambda s, a: s + torch.cat([a, torch.zeros(B, S - A)], -1)  # noqa: E731
    out = open_loop_rollout(pi, s0, z, transition=step)
    assert out.shape == (B, T) and torch.equal(out["observation"][:, 0], s0)
    assert torch.allclose(
        out["observation"][:, 1:, :A], out["observation"][:, :-1, :A] + out["action"][:, :-1]
    )
    seq = TensorDict(
        {
            "observation": out["observation"],
            "prev_action": torch.cat([torch.zeros(B, 1, A), out["action"][:, :-1]], 1),
            ("option", "z"): z,
        },
        [B, T],
    )
    with set_recurrent_mode(True):
        pi.get_dist(seq)
    assert torch.allclose(seq["pi", "loc"], out["action"], atol=1e-5)


def test_pi_without_previous_action_ignores_it():
    _, pi, _ = tiny(low_level_prev_action=False)
    assert pi.core.input_keys == ["observation", ("option", "z")]
    B, T = 2, 6
    seq = TensorDict({"observation": torch.randn(B, T, S), ("option", "z"): torch.randn(B, T, Z),
                      "prev_action": torch.randn(B, T, A)}, [B, T])
    with set_recurrent_mode(True):
        first = pi.get_dist(seq.copy()).mean
        seq["prev_action"] = torch.randn(B, T, A)
        assert torch.equal(pi.get_dist(seq.copy()).mean, first)
    out = open_loop_rollout(pi, torch.randn(B, S), torch.randn(B, T, Z), transition=lambda s, a: s)
    assert out.shape == (B, T)


def test_memoryless_pi_has_no_history():
    _, pi, _ = tiny(low_level_prev_action=False, low_level_memoryless=True)
    B, T = 2, 6
    seq = TensorDict({"observation": torch.randn(B, T, S), ("option", "z"): torch.randn(B, T, Z)}, [B, T])
    with set_recurrent_mode(True):
        first = pi.get_dist(seq.copy()).mean
        seq["observation"][:, :3] = torch.randn(B, 3, S)  # change the past only
        second = pi.get_dist(seq.copy()).mean
    assert not torch.allclose(first[:, :3], second[:, :3])
    torch.testing.assert_close(first[:, 3:], second[:, 3:])
    z = seq["option", "z"][:, :1].expand(B, T, Z)
    out = open_loop_rollout(pi, seq["observation"][:, 0], z, transition=lambda s, a: s)
    torch.testing.assert_close(out["action"][:, 1], out["action"][:, 0])  # same state and z, no memory


def test_pi_option_phase_and_fixed_scale():
    _, pi, _ = tiny(low_level_phase=True, low_level_scale=0.05, low_level_memoryless=True, low_level_prev_action=False)
    assert pi.use_phase and not [name for name, _ in pi.named_parameters() if "scale" in name]
    B, T = 2, 9
    starts = torch.zeros(B, T, dtype=torch.bool)
    starts[:, 0] = True
    starts[0, 4] = starts[1, 6] = True
    z = torch.randn(B, 1, Z).expand(B, T, Z)  # one z: only the phase tells the steps apart
    seq = TensorDict({"observation": torch.zeros(B, T, S), ("option", "z"): z, ("option", "b"): starts,
                      ("option", "steps"): steps_in_option(starts)}, [B, T])
    with set_recurrent_mode(True):
        dist = pi.get_dist(seq)
    horizon = 5  # tiny(): max_length 5
    expected = torch.tensor([[0, 1, 2, 3, 0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 5, 0, 1, 2]]) / horizon
    torch.testing.assert_close(seq["pi", "phase"].squeeze(-1), expected)
    loc = seq["pi", "loc"]
    torch.testing.assert_close(loc[0, 4], loc[0, 0])  # same state, z and phase 0: same action
    assert not torch.allclose(loc[0, 1], loc[0, 0])
    assert torch.equal(seq["pi", "scale"], torch.full_like(loc, 0.05))
    a = torch.randn(B, T, A)
    torch.testing.assert_close(dist.log_prob(a), D.Normal(loc, 0.05).log_prob(a).sum(-1))
    # open loop: the phase comes from the given starts, and is required
    out = open_loop_rollout(pi, torch.zeros(B, S), z, transition=lambda s, a: s, option_b=starts)
    torch.testing.assert_close(out["action"], loc)
    with pytest.raises(ValueError, match="option phase"):
        open_loop_rollout(pi, torch.zeros(B, S), z)


def test_recurrent_core_sequences_continue_from_the_stored_first_state():
    from tvirl.modules.recurrent import RecurrentCore

    torch.manual_seed(0)
    keys = (("rs", "h"), ("rs", "c"))
    core = RecurrentCore(["x"], 3, "y", keys, hidden_size=6, num_layers=2)
    B, T = 2, 5
    x = torch.randn(B, T, 3)
    h0, c0 = torch.randn(B, 2, 6), torch.randn(B, 2, 6)
    # the step-by-step rollout from (h0, c0), with the states it acted from stored at every step
    steps, state = [], (h0, c0)
    for t in range(T):
        td = core(TensorDict({"x": x[:, t], "rs": {"h": state[0], "c": state[1]}}, [B]))
        steps.append(td)
        state = (td["next", "rs", "h"], td["next", "rs", "c"])
    stored = torch.stack(steps, 1)
    expected = stored["y"].clone()
    stored["rs"] = stored["rs"].clone()
    stored["rs", "h"][:, 1:] = 100.0  # only the first step's state may matter
    stored.set("is_init", torch.zeros(B, T, 1, dtype=torch.bool))
    with set_recurrent_mode(True):
        out = core(stored.exclude("y", "next"))
    assert torch.allclose(out["y"], expected, atol=1e-5)
    # is_init at a row's first step: that row starts from zeros like a fresh episode
    stored["is_init"][0, 0] = True
    with set_recurrent_mode(True):
        out = core(stored.exclude("y", "next"))
        fresh = core(TensorDict({"x": x[:1]}, [1, T]))
    assert torch.allclose(out["y"][0], fresh["y"][0], atol=1e-6)
    assert torch.allclose(out["y"][1], expected[1], atol=1e-5)
    stored["is_init"][1, 3] = True
    with set_recurrent_mode(True), pytest.raises(ValueError, match="inside a sequence"):
        core(stored.exclude("y", "next"))
