"""TVILoss and SkillVAELoss: gradient routing, REINFORCE sign, set_keys, learning on a toy batch."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tvirl.modules import OptionLengths, TVIModelConfig, make_tvi_modules
from tvirl.objectives import RunningBaseline, SkillVAELoss, TVILoss, reinforce_loss

S, A, Z = 5, 3, 3


def tiny(seed=0, min_length=2, max_length=6, **kwargs):
    """Small (q, π, η); ``*_key`` arguments rename keys, the rest are TVIModelConfig fields."""
    torch.manual_seed(seed)
    keys = {k: kwargs.pop(k) for k in list(kwargs) if k.endswith("_key")}
    config = TVIModelConfig(S, A, estimator="reinforce", **{"hidden_size": 8, "num_layers": 2, "z_dim": Z, **kwargs},
                            option_lengths=OptionLengths(min_length, max_length))
    return make_tvi_modules(config, **keys)


def toy_batch(lengths=(20, 14, 17, 11), seed=1, keys=None) -> TensorDict:
    """Piecewise-constant-velocity trajectories (a segment structure to learn)."""
    keys = keys or {"observation": "observation", "action": "action", "mask": ("collector", "mask")}
    g = torch.Generator().manual_seed(seed)
    B, T = len(lengths), max(lengths)
    velocity = torch.randn(B, T // 5 + 1, A, generator=g).repeat_interleave(5, 1)[:, :T] * 0.3
    mask = torch.arange(T)[None] < torch.tensor(lengths)[:, None]
    action = velocity * mask[..., None]
    obs = torch.cat([action.cumsum(1), torch.zeros(B, T, S - A)], -1) * mask[..., None]
    return TensorDict({keys["observation"]: obs, keys["action"]: action, keys["mask"]: mask}, [B, T])


def grads_of(loss_value, q, pi, eta):
    named = {
        "q_head": q.head.module.linear.weight,
        "q_encoder": next(q.encoder.parameters()),
        "pi": next(pi.parameters()),
        "eta": next(eta.parameters()),
    }
    grads = torch.autograd.grad(loss_value, list(named.values()), allow_unused=True, retain_graph=True)
    out = {}
    for (name, p), g in zip(named.items(), grads):
        g = torch.zeros_like(p) if g is None else g
        if name == "q_head":
            out["q_b_head"], out["q_z_head"] = g[0].abs().sum(), g[1:].abs().sum()
        else:
            out[name] = g.abs().sum()
    return out


def test_gradient_routing_of_each_term():
    q, pi, eta = tiny()
    q.epsilon = 0.1
    loss = TVILoss(q, pi, eta, kl_weight=0.1, option_weight=0.5)
    loss(toy_batch())  # initialise the running baseline so the next advantage is not zero
    out = loss(toy_batch(seed=2))
    g = {
        k: grads_of(out[k], q, pi, eta)
        for k in ["loss_low_level", "loss_high_level", "loss_kl", "loss_reinforce"]
    }
    nz = lambda v: v > 0  # noqa: E731
    # π's likelihood: π and q's z path, never η or q's termination head
    assert (
        nz(g["loss_low_level"]["pi"])
        and nz(g["loss_low_level"]["q_z_head"])
        and nz(g["loss_low_level"]["q_encoder"])
    )
    assert g["loss_low_level"]["eta"] == 0 and g["loss_low_level"]["q_b_head"] == 0
    # η's likelihood: η and q's z path, never π or q's termination head
    assert nz(g["loss_high_level"]["eta"]) and nz(g["loss_high_level"]["q_z_head"])
    assert g["loss_high_level"]["pi"] == 0 and g["loss_high_level"]["q_b_head"] == 0
    # β log q: q's z path only (the b part is carried by REINFORCE)
    assert nz(g["loss_kl"]["q_z_head"]) and g["loss_kl"]["q_b_head"] == 0
    assert g["loss_kl"]["pi"] == 0 and g["loss_kl"]["eta"] == 0
    # REINFORCE: q's termination head (and the encoder it shares), nothing else
    assert nz(g["loss_reinforce"]["q_b_head"]) and nz(g["loss_reinforce"]["q_encoder"])
    assert (
        g["loss_reinforce"]["q_z_head"] == 0
        and g["loss_reinforce"]["pi"] == 0
        and g["loss_reinforce"]["eta"] == 0
    )


def termination_before_after_reinforce(q, loss, data, updates=15):
    """Mean termination probability of q before and after SGD on loss_reinforce alone."""
    head = q.head.module.linear
    optim = torch.optim.SGD([head.bias, head.weight], lr=0.5)

    def termination():
        return torch.sigmoid(head(q.encoder(data.copy())["q", "features"])[..., 0]).mean()

    before = termination()
    for _ in range(updates):
        out = loss(data)
        optim.zero_grad()
        out["loss_reinforce"].backward()
        optim.step()
    return before, termination(), out


def test_reinforce_estimator_sign_unit():
    theta = torch.zeros((), requires_grad=True)
    dist = torch.distributions.Bernoulli(logits=theta.expand(4000))
    b = dist.sample()
    returns = b  # b = 1 is rewarded
    loss = reinforce_loss(dist.log_prob(b), returns - returns.mean(), b.numel())
    (grad,) = torch.autograd.grad(loss, theta)
    assert grad < 0  # a descent step raises the logit, hence P(b = 1)


@pytest.mark.parametrize(
    "credit, samples", [("trajectory", 1), ("reward_to_go", 1), ("trajectory", 3), ("reward_to_go", 2)]
)
def test_reinforce_raises_termination_when_eta_rewards_it(credit, samples):
    q, pi, eta = tiny(min_length=1, max_length=None)
    with torch.no_grad():
        eta.module[1].module.linear.bias[0] = 6.0  # η: log η(b=1) ≈ 0, log η(b=0) ≈ -6
    baseline = "leave_one_out" if samples > 1 else "running"
    loss = TVILoss(q, pi, eta, kl_weight=0.0, option_weight=1.0, credit=credit,
                   num_samples=samples, baseline=baseline)
    data = toy_batch(lengths=(20,) * 8)
    before, after, out = termination_before_after_reinforce(q, loss, data)
    assert after > before + 0.1
    assert out["termination_rate"] > 0.5


def test_option_cost_lowers_termination_and_only_enters_the_return():
    q, pi, eta = tiny(min_length=1, max_length=None)
    data = toy_batch(lengths=(20,) * 8)
    torch.manual_seed(3)
    plain = TVILoss(q, pi, eta, kl_weight=1.0, option_weight=1.0, credit="reward_to_go")(data.clone())
    torch.manual_seed(3)
    costly = TVILoss(q, pi, eta, kl_weight=1.0, option_weight=1.0, credit="reward_to_go", option_cost=5.0)(data.clone())
    for key in ("loss_low_level", "loss_high_level", "loss_kl"):  # same samples: the pathwise terms agree
        torch.testing.assert_close(plain[key], costly[key])
    starts_per_step = 1 / plain["mean_option_length"]
    torch.testing.assert_close(costly["objective"], plain["objective"] - 5.0 * starts_per_step)
    loss = TVILoss(q, pi, eta, kl_weight=1.0, option_weight=0.0, credit="reward_to_go", option_cost=20.0)
    before, after, _ = termination_before_after_reinforce(q, loss, data)
    assert after < before - 0.1
    with pytest.raises(ValueError, match="option_cost"):
        TVILoss(q, pi, eta, option_cost=-1.0)


def test_running_baseline_and_reward_to_go():
    bl = RunningBaseline(decay=0.5)
    assert bl(torch.tensor(10.0), torch.tensor(5)) == 2.0  # first batch initialises
    assert bl(torch.tensor(40.0), torch.tensor(5)) == 2.0  # then: past batches only
    assert bl.mean == pytest.approx(0.5 * 2.0 + 0.5 * 8.0)
    q, pi, eta = tiny()
    loss = TVILoss(q, pi, eta, credit="reward_to_go", normalize_advantage=True)
    out = loss(toy_batch())
    assert torch.isfinite(out["loss_reinforce"]) and out["advantage_std"] == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(ValueError, match="credit"):
        TVILoss(q, pi, eta, credit="per_step")


def test_set_keys_for_a_project_with_its_own_keys():
    custom = {
        "observation_key": "obs",
        "action_key": "act",
        "mask_key": ("traj", "valid"),
        "option_b_key": ("skill_vars", "b"),
        "option_z_key": ("skill_vars", "z"),
        "prev_action_key": "last_act",
        "prev_b_key": ("skill_vars", "last_b"),
        "prev_z_key": ("skill_vars", "last_z"),
        "option_steps_key": ("skill_vars", "age"),
    }
    q, pi, eta = tiny(**custom)
    loss = TVILoss(q, pi, eta)  # keys come from the modules: no set_keys needed
    data = toy_batch(keys={"observation": "obs", "action": "act", "mask": ("traj", "valid")})
    assert set(loss.in_keys) == {"obs", "act", ("traj", "valid")}
    assert loss.tensor_keys.prev_z == ("skill_vars", "last_z") and loss.tensor_keys.mask == ("traj", "valid")
    torch.manual_seed(5)
    out = loss(data)
    # same weights and randomness with default keys give the same numbers
    q0, pi0, eta0 = tiny()
    torch.manual_seed(5)
    ref = TVILoss(q0, pi0, eta0)(toy_batch())
    for key in ["loss_low_level", "loss_high_level", "loss_kl", "mean_option_length"]:
        assert torch.allclose(out[key], ref[key]), key
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(observations="x")
    with pytest.raises(KeyError, match="'prev_z' is 'z_before' but high_level.prev_z_key"):
        loss.set_keys(prev_z="z_before")  # a written key η does not read: refused once, when set
    assert loss.tensor_keys.prev_z == ("skill_vars", "last_z")  # and the loss keeps its keys
    with pytest.raises(KeyError, match="high_level.observation_key is 'observation'; build the modules"):
        TVILoss(q, pi, tiny()[2])  # modules that disagree: refused at construction


def test_every_key_renamed_through_the_modules_trains_one_step():
    """Both losses on modules with every key renamed (task and context included) train one step."""
    custom = {
        "observation_key": ("robot", "s"), "action_key": ("robot", "a"), "mask_key": ("traj", "valid"),
        "task_key": ("meta", "task_id"), "context_key": ("meta", "ctx"), "prev_action_key": ("robot", "a_prev"),
        "option_b_key": ("skills", "start"), "option_z_key": ("skills", "code"),
        "prev_b_key": ("skills", "start_prev"), "prev_z_key": ("skills", "code_prev"),
        "option_steps_key": ("skills", "age"),
    }
    q, pi, eta = tiny(num_tasks=3, context_dim=2, low_level_phase=True, **custom)
    data = toy_batch(keys={"observation": ("robot", "s"), "action": ("robot", "a"), "mask": ("traj", "valid")})
    data.set(("meta", "task_id"), torch.randint(0, 3, data.shape))
    data.set(("meta", "ctx"), torch.randn(*data.shape, 2))
    pretrain, joint = SkillVAELoss(q, pi), TVILoss(q, pi, eta)
    assert set(joint.in_keys) == {("robot", "s"), ("robot", "a"), ("traj", "valid"), ("meta", "task_id"),
                                  ("meta", "ctx")}
    for loss in (pretrain, joint):
        optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
        before = [p.detach().clone() for p in loss.parameters()]
        out = loss(data.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        assert torch.isfinite(total)
        optim.zero_grad()
        total.backward()
        optim.step()
        changed = [not torch.equal(b, p) for b, p in zip(before, loss.parameters())]
        assert sum(changed) >= len(changed) // 2, type(loss).__name__
    assert data.get(("traj", "valid")).dtype == torch.bool and ("option", "b") not in data.keys(True)


def test_leave_one_out_baseline_and_sign() -> None:
    from tvirl.objectives.utils import LeaveOneOutBaseline

    returns = torch.tensor([1.0, 10.0, 3.0, 20.0, 5.0, 30.0])  # K=3 samples of B=2 trajectories
    baseline = LeaveOneOutBaseline(3)(returns)
    torch.testing.assert_close(baseline, torch.tensor([4.0, 25.0, 3.0, 20.0, 2.0, 15.0]))
    advantage = (returns - baseline).view(3, 2)
    torch.testing.assert_close(advantage.sum(0), torch.zeros(2))  # centred per trajectory
    with pytest.raises(ValueError, match="leave_one_out"):
        TVILoss(*tiny(), baseline="leave_one_out")


def test_both_losses_feed_the_option_phase_to_pi():
    q, pi, eta = tiny(low_level_phase=True, low_level_scale=0.1)
    td = toy_batch()
    for loss in (SkillVAELoss(q, pi), TVILoss(q, pi, eta, kl_weight=1.0)):
        pi.zero_grad()
        loss(td.clone())["loss_low_level"].backward()
        assert pi.core.lstm.weight_ih_l0.grad[:, -1].abs().sum() > 0, type(loss).__name__  # the phase: last input
    loss = SkillVAELoss(q, pi)
    with pytest.raises(KeyError, match="option_steps"):
        loss.set_keys(option_steps=("other", "steps"))


def test_masked_reductions_keep_nan_out_of_masked_steps():
    from tvirl.objectives.utils import masked_mean, masked_sum

    value = torch.tensor([[1.0, 2.0, float("nan")], [4.0, float("inf"), 0.0]])
    mask = torch.tensor([[True, True, False], [True, False, False]])
    assert masked_sum(value, mask) == 7.0 and masked_mean(value, mask) == pytest.approx(7.0 / 3)
    torch.testing.assert_close(masked_mean(value, mask, dim=1), torch.tensor([1.5, 4.0]))
    features = value.unsqueeze(-1).expand(2, 3, 2)  # trailing dims broadcast; steps are counted once
    torch.testing.assert_close(masked_mean(features, mask, dim=1), torch.tensor([[1.5, 1.5], [4.0, 4.0]]))


def test_behaviour_cloning_loss_ignores_nan_in_padding():
    from tvirl.rl import bc_loss

    batch = TensorDict({"action": torch.tensor([[[1.0], [float("nan")]]]),
                        ("collector", "mask"): torch.tensor([[True, False]])}, [1, 2])

    def actor(td):
        td.set("delta", torch.zeros(1, 2, 1))
        return td

    assert bc_loss(actor, "delta", batch) == 1.0


def test_detached_high_level_and_immediate_credit_the_authors_code_setting():
    """detach_high_level: η's loss reaches η only, and η's likelihood leaves q's return;
    credit='immediate': each b_t is scored by its own step's value (minus the running baseline)."""
    q, pi, eta = tiny()
    q.epsilon = 0.1
    loss = TVILoss(q, pi, eta, kl_weight=0.1, detach_high_level=True, credit="immediate")
    loss(toy_batch())  # initialise the running baseline
    torch.manual_seed(5)
    out = loss(toy_batch(seed=2))
    g = grads_of(out["loss_high_level"], q, pi, eta)
    assert g["eta"] > 0 and g["q_z_head"] == 0 and g["q_encoder"] == 0 and g["q_b_head"] == 0
    objective = float(out["log_prob_low_level"]) - 0.1 * float(out["log_prob_variational"])
    assert float(out["objective"]) == pytest.approx(objective, rel=1e-5)  # no η term in q's return
    with pytest.raises(ValueError, match="'trajectory', 'reward_to_go' or 'immediate'"):
        TVILoss(q, pi, eta, credit="per_step")


def test_skill_vae_learned_prior_sees_each_segment_s_start_and_the_z_before_it():
    """``prior``: called once per segment with its first observation and the previous segment's z
    (zeros at a row's first); a prior equal to N(0, I) gives the default loss, a sharper one a larger KL."""
    q, pi, _ = tiny()
    data = toy_batch(lengths=(12, 9))
    starts = torch.zeros(2, 12, dtype=torch.bool)
    starts[0, [0, 4, 8]] = True
    starts[1, [0, 5]] = True
    data.set(("skill", "boundary"), starts)
    calls = []

    def standard(observation, previous):
        calls.append((observation.clone(), previous.clone()))
        return torch.distributions.Normal(torch.zeros_like(previous), torch.ones_like(previous))

    torch.manual_seed(0)
    reference = SkillVAELoss(q, pi, kl_weight=1.0, use_segmentation=True)(data.clone())
    torch.manual_seed(0)
    with_prior = SkillVAELoss(q, pi, kl_weight=1.0, use_segmentation=True, prior=standard)(data.clone())
    torch.testing.assert_close(with_prior["loss_kl"], reference["loss_kl"])
    observation, previous = calls[0]
    obs = data.get("observation")
    torch.testing.assert_close(observation, torch.stack([obs[0, 0], obs[0, 4], obs[0, 8], obs[1, 0], obs[1, 5]]))
    assert previous.shape == (5, q.z_dim)
    assert not previous[[0, 3]].any() and previous[[1, 2, 4]].abs().sum(-1).gt(0).all()  # rows' firsts get zeros

    def sharp(observation, previous):
        return torch.distributions.Normal(torch.zeros_like(previous), 0.01 * torch.ones_like(previous))

    torch.manual_seed(0)
    sharper = SkillVAELoss(q, pi, kl_weight=1.0, use_segmentation=True, prior=sharp)(data.clone())
    assert sharper["loss_kl"] > reference["loss_kl"] + 1.0
