"""The segmental model: span encoder indexing, the decoder's basis, per-candidate scores, the
loss's gradients, training on a toy problem and η's behaviour cloning of fixed segmentations."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tvirl.data import contract as C
from tvirl.modules import OptionLengths, TVIModelConfig, high_level_rollout, make_segmental_modules, segment_rollout
from tvirl.modules.segmental import legendre_increments
from tvirl.modules.semi_markov import log_partition
from tvirl.objectives import SegmentalTVILoss


def batch_of(states: torch.Tensor, lengths: list[int]) -> TensorDict:
    """A [B, T] batch of state-difference transitions from states [B, T + 1, D]."""
    B, T = states.shape[0], states.shape[1] - 1
    mask = torch.arange(T) < torch.tensor(lengths)[:, None]
    action = (states[:, 1:] - states[:, :-1]) * mask.unsqueeze(-1)
    return TensorDict({C.OBSERVATION: states[:, :-1] * mask.unsqueeze(-1), C.ACTION: action, C.MASK: mask,
                       C.NEXT: {C.OBSERVATION: states[:, 1:] * mask.unsqueeze(-1)}}, batch_size=[B, T])


def segmental(lengths: tuple[int, int], **kw):
    """(posterior, η) of a 2-D segmental model with the given option lengths (the amortised option
    model unless ``segment_model`` says otherwise; tests/test_primitives.py tests the primitives)."""
    kw.setdefault("segment_model", "amortised")
    return make_segmental_modules(TVIModelConfig(2, 2, option_lengths=OptionLengths(*lengths), **kw))


def tiny_model(**kw):
    return segmental((3, 6), **{**dict(action_rms=0.1, hidden_size=16, z_dim=4, basis_degree=3), **kw})


def test_the_option_length_reaches_the_posterior_decoder_and_eta_from_the_config_alone():
    posterior, eta = tiny_model()
    assert (posterior.min_length, posterior.max_length, posterior.decoder.horizon) == (3, 6, 6)
    assert eta.option_lengths == OptionLengths(3, 6)


def test_legendre_increments_integrate_to_the_polynomials():
    inc = legendre_increments(8, 3)
    tau = torch.linspace(-1, 1, 9)
    path = torch.cat([torch.zeros(1, 3), inc.cumsum(0)])  # P_j(τ_k) - P_j(-1)
    expected = torch.stack([tau + 1, 0.5 * (3 * tau**2 - 1) - 1, 0.5 * (5 * tau**3 - 3 * tau) + 1], -1)
    torch.testing.assert_close(path, expected, atol=1e-5, rtol=0)


def test_span_encoder_candidate_equals_its_features_by_hand():
    torch.manual_seed(0)
    posterior, _ = tiny_model(fit_features=False)  # the LSTM path alone (the fit path: below)
    batch = batch_of(torch.randn(2, 10, 2).cumsum(1), [9, 7])
    enc = posterior.encoder
    lengths = torch.arange(3, 7)
    loc, scale = enc(batch, lengths, 6)
    features = enc.lstm(batch.copy()).get(enc.lstm.out_keys[0]) * batch.get(C.MASK).unsqueeze(-1)
    H = enc.hidden_size
    for row, i, l in [(0, 0, 0), (0, 3, 3), (1, 2, 2), (1, 4, 0)]:
        e = i + int(lengths[l]) - 1
        fwd = features[row, e, :H] - (features[row, i - 1, :H] if i > 0 else 0)
        bwd = features[row, i, H:] - (features[row, e + 1, H:] if e + 1 < 9 else 0)
        x = enc.project(torch.cat([fwd, bwd])) - enc.project.bias * 0  # the head's first layer, once
        x = x + enc.project_start(batch.get(C.OBSERVATION)[row, i]) + enc.project_length(lengths[l : l + 1] / 6.0)
        expected_loc, raw = enc.head(x).chunk(2, -1)
        torch.testing.assert_close(loc[row, i, l], expected_loc, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(scale[row, i, l], torch.nn.functional.softplus(raw) + enc.min_scale,
                                   atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("units", ["shared", "per_dim"])
def test_candidate_score_is_the_options_elbo(units: str):
    """Each action dim is Normal(mean, σ · its unit): one σ for all dims with ``shared``, σ times
    the dim's std / RMS with ``per_dim`` (the decoder's mean is in the data's units either way)."""
    torch.manual_seed(1)
    posterior, _ = tiny_model(kl_weight=0.5, option_cost=2.0, action_std=(0.3, 0.05), action_units=units)
    batch = batch_of(torch.randn(1, 13, 2).cumsum(1) * 0.1, [12])
    parts = posterior.segment_scores(batch, sample=False)
    i, l = 4, 2
    L = 3 + l
    z = parts["z"][0, i, l]
    mean = posterior.decoder(z, batch.get(C.OBSERVATION)[0, i])[:L]
    unit = torch.tensor([1.0, 1.0]) if units == "shared" else torch.tensor([0.3, 0.05]) / math.sqrt((0.09 + 0.0025) / 2)
    torch.testing.assert_close(posterior.decoder.unit, unit)
    sigma = posterior.decoder.scale * unit
    ll = torch.distributions.Normal(mean, sigma).log_prob(batch.get(C.ACTION)[0, i : i + L]).sum()
    loc, scale = parts["loc"], parts["scale"]
    kl = torch.distributions.kl_divergence(torch.distributions.Normal(loc[0, i, l], scale[0, i, l]),
                                           torch.distributions.Normal(0.0, 1.0)).sum()
    expected = ll - 0.5 * kl - math.log(4) - 2.0
    torch.testing.assert_close(parts["score"][0, i, l], expected, atol=1e-4, rtol=1e-5)


def test_loss_is_minus_log_partition_per_step_and_reaches_every_module():
    torch.manual_seed(2)
    posterior, eta = tiny_model()
    loss = SegmentalTVILoss(posterior, eta)
    batch = batch_of(torch.randn(3, 15, 2).cumsum(1) * 0.1, [14, 12, 9])
    torch.manual_seed(3)
    out = loss(batch)
    torch.manual_seed(3)
    parts = posterior.segment_scores(batch, sample=True)
    log_z = log_partition(parts["score"], parts["rows"], 3)
    torch.testing.assert_close(out["loss_segmental"], -log_z.sum() / 35)
    (out["loss_segmental"] + out["loss_high_level"]).backward()
    for name, module in (("encoder", posterior.encoder), ("decoder", posterior.decoder), ("eta", eta)):
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0, name
    assert set(loss.in_keys) >= {C.OBSERVATION, C.ACTION, C.MASK}


def toy_trajectories(n: int, seed: int) -> tuple[torch.Tensor, list[list[int]]]:
    """Piecewise-constant-velocity 2-D paths of 24 steps, option lengths 4..8 (the true starts)."""
    g = torch.Generator().manual_seed(seed)
    states, starts = [], []
    for _ in range(n):
        s, t, begins, path = torch.zeros(2), 0, [], [torch.zeros(2)]
        while t < 24:
            L = min(int(torch.randint(4, 9, (1,), generator=g)), 24 - t)
            if 24 - t - L < 4:
                L = 24 - t
            v = torch.randn(2, generator=g) * 0.3
            begins.append(t)
            for _ in range(L):
                s = s + v
                path.append(s)
            t += L
        states.append(torch.stack(path))
        starts.append(begins)
    return torch.stack(states), starts


def test_training_on_a_toy_problem_finds_the_boundaries():
    torch.manual_seed(0)
    posterior, _ = segmental((4, 12), action_rms=0.3, hidden_size=32, z_dim=4, basis_degree=2)
    states, _ = toy_trajectories(64, 0)
    train = batch_of(states, [24] * 64)
    loss = SegmentalTVILoss(posterior)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(150):
        out = loss(train)
        opt.zero_grad()
        out["loss_segmental"].backward()
        opt.step()
    test_states, true_starts = toy_trajectories(16, 1)
    test = batch_of(test_states, [24] * 16)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        found = posterior(test.copy()).get(("option", "b"))
    hits = sum(len(set(found[r].nonzero().flatten().tolist()) & set(s)) for r, s in enumerate(true_starts))
    total = sum(len(s) for s in true_starts)
    assert hits / total > 0.9 and found.sum() <= 1.2 * total  # nearly every true start, few extra
    states_hat = segment_rollout(posterior.decoder, test.get(C.OBSERVATION)[:, 0], found,
                                 posterior(test.copy()).get(("option", "z")))
    assert (states_hat[:, 1:] - test_states[:, 1:]).pow(2).mean() < 0.1 * test_states[:, 1:].pow(2).mean()


def test_high_level_cloning_recovers_a_fixed_segmentation():
    """η, behaviour-cloned on a fixed segmentation (options every 5 steps, z by position),
    reproduces its starts and codes in its own rollout."""
    torch.manual_seed(0)
    posterior, eta = segmental((4, 8), action_rms=0.1, hidden_size=32, z_dim=2, basis_degree=2,
                               high_level_hidden_size=64)
    B, T = 4, 20
    starts = (torch.arange(T) % 5 == 0).expand(B, T)
    z = torch.stack([torch.tensor([1.0, -1.0]), torch.tensor([-1.0, 1.0])])[(torch.arange(T) // 5) % 2]
    batch = batch_of(torch.zeros(B, T + 1, 2), [T] * B)
    loss = SegmentalTVILoss(posterior, eta)
    opt = torch.optim.Adam(eta.parameters(), lr=1e-2)
    for _ in range(1200):
        value = loss._high_level_loss(batch, starts, z.expand(B, T, 2), batch.get(C.MASK))
        opt.zero_grad()
        value.backward()
        opt.step()
    with torch.no_grad():
        posterior.decoder.weights[-1].weight.zero_()  # π stands still: η's inputs match the data's
        posterior.decoder.weights[-1].bias.zero_()
    _, eta_starts = high_level_rollout(eta, posterior.decoder, batch)
    assert torch.equal(eta_starts, starts)


def test_too_short_a_trajectory_is_named():
    posterior, _ = tiny_model()
    batch = batch_of(torch.zeros(2, 9, 2), [8, 2])
    with pytest.raises(ValueError, match=r"row\(s\) \[1\] have \[2\] steps, fewer than the minimum option length 3"):
        SegmentalTVILoss(posterior)(batch)


@pytest.mark.parametrize("segment_model", ["primitives", "amortised"])
def test_renamed_keys_train_one_step(segment_model):
    """Every key the segmental model reads or writes, renamed through make_tvi_modules."""
    from tvirl.modules import make_tvi_modules

    keys = dict(observation_key="obs", action_key="act", mask_key="valid", option_b_key=("o", "b"),
                option_z_key=("o", "z"), prev_action_key="act_prev", prev_b_key=("o", "pb"),
                prev_z_key=("o", "pz"), option_steps_key=("o", "age"))
    q, pi, eta = make_tvi_modules(TVIModelConfig(2, 2, action_rms=0.1, hidden_size=8, z_dim=2,
                                                 option_lengths=OptionLengths(3, 6), segment_model=segment_model),
                                  **keys)
    states = torch.randn(2, 13, 2).cumsum(1) * 0.1
    batch = TensorDict({"obs": states[:, :-1], "act": states[:, 1:] - states[:, :-1],
                        "valid": torch.ones(2, 12, dtype=torch.bool)}, [2, 12])
    loss = SegmentalTVILoss(q, eta)
    assert set(loss.in_keys) == {"obs", "act", "valid"}
    before = [p.detach().clone() for p in loss.parameters()]
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    out = loss(batch)
    (out["loss_segmental"] + out["loss_high_level"]).backward()
    opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, loss.parameters()))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        written = q(batch.copy())
    code_dim = 2 if segment_model == "amortised" else pi.code_dim
    assert written.get(("o", "b")).shape == (2, 12) and written.get(("o", "z")).shape == (2, 12, code_dim)


def test_fit_statistics_are_the_least_squares_fit_in_an_orthonormal_basis():
    posterior, _ = tiny_model()
    dec = posterior.decoder
    windows = torch.randn(1, 4, dec.horizon, 2)
    lengths = torch.arange(3, 7)
    stats = dec.segment_statistics(windows, lengths, fit=True)
    for l, L in enumerate(lengths.tolist()):
        basis, actions = dec.basis[:L].double(), windows[0, 1, :L].double()
        q, _ = torch.linalg.qr(basis)
        fitted = basis @ torch.linalg.lstsq(basis, actions).solution  # the best fit, projected
        coords = stats["fit"][0, 1, l].double()
        torch.testing.assert_close(coords.pow(2).sum(), fitted.pow(2).sum(), rtol=1e-3, atol=1e-5)
        torch.testing.assert_close((q.T @ actions).abs(), coords.abs(), rtol=1e-3, atol=1e-4)


def test_fit_features_reach_the_span_encoder():
    torch.manual_seed(0)
    posterior, eta = tiny_model(fit_features=True)
    batch = batch_of(torch.randn(2, 13, 2).cumsum(1) * 0.1, [12, 10])
    out = SegmentalTVILoss(posterior, eta)(batch)
    out["loss_segmental"].backward()
    assert posterior.encoder.project_fit.weight.grad.abs().sum() > 0


def test_temperature_flattens_the_posterior_the_gradient_weights_candidates_by():
    """T·log Z_T: at T = 1 the exact objective; the gradient with respect to each candidate's
    score is its posterior marginal under score / T, which flattens (more candidates share the
    weight, the MAP options' share falls) as T grows, and tends to the MAP path as T → 0."""
    torch.manual_seed(0)
    posterior, _ = tiny_model()
    batch = batch_of(torch.randn(2, 13, 2).cumsum(1), [12, 12])
    rows = batch.get(C.MASK).sum(-1)
    torch.manual_seed(3)
    with torch.no_grad():
        score = posterior.segment_scores(batch, sample=True)["score"]
    for temperature in (1.0, 20.0):
        torch.manual_seed(3)  # the same sampled z as ``score``
        out = SegmentalTVILoss(posterior, temperature=temperature)(batch)
        expected = temperature * log_partition(score / temperature, rows, 3).sum() / 24
        torch.testing.assert_close(out["log_partition"], expected)
        torch.testing.assert_close(out["loss_segmental"].detach(), -expected)
        assert float(out["temperature"]) == temperature
    assert float(expected) > float(log_partition(score, rows, 3).sum() / 24)  # T log Z_T >= log Z

    def weights(temperature: float) -> torch.Tensor:
        s = score.clone().requires_grad_(True)
        (temperature * log_partition(s / temperature, rows, 3)).sum().backward()
        return s.grad

    cold, exact_w, hot = weights(0.05), weights(1.0), weights(20.0)
    for w in (cold, exact_w, hot):  # marginals: in [0, 1], each trajectory's T steps covered once
        assert bool((w >= -1e-6).all()) and bool((w <= 1 + 1e-5).all())
        covered = (w * torch.arange(3, 7).float()).sum((1, 2))  # Σ P(option) · its length
        torch.testing.assert_close(covered, rows.float(), atol=1e-3, rtol=0)
    top = cold.flatten(1).max(-1).values
    assert bool((top > 0.99).all())  # T → 0: the MAP path alone
    support = lambda w: (w > 1e-3).sum().item()  # noqa: E731
    assert support(cold) < support(exact_w) < support(hot)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        SegmentalTVILoss(posterior, temperature=0.0)


def test_length_limit_bars_the_longer_candidates_and_keeps_every_row_tileable():
    """A curriculum's ``length_limit``: candidates longer than it score NEG (the MAP options and the
    posterior's marginals keep to it), the shorter ones are unchanged; it is clamped to
    [2·min − 1, max], and ``None`` restores every length."""
    torch.manual_seed(0)
    posterior, _ = segmental((3, 12), action_rms=0.1, hidden_size=16, z_dim=4, basis_degree=3)
    batch = batch_of(torch.randn(2, 25, 2).cumsum(1), [24, 17])
    torch.manual_seed(1)
    with torch.no_grad():
        free = posterior.segment_scores(batch, sample=False)["score"]
    posterior.length_limit = 7.4  # a schedule's float
    assert posterior.length_limit == 7
    with torch.no_grad():
        barred = posterior.segment_scores(batch, sample=False)["score"]
    torch.testing.assert_close(barred[..., :5], free[..., :5])  # lengths 3..7 as before
    assert bool((barred[..., 5:] < -1e8).all())  # 8..12 barred
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = posterior(batch.clone())
    lengths = out.get(("option", "length"))
    b_prob = out.get(("option", "b_prob"))
    assert int(lengths.max()) <= 7 and bool((b_prob <= 1 + 1e-4).all()) and bool((b_prob >= 0).all())
    assert int(lengths.sum()) == 24 + 17  # both rows tiled
    posterior.length_limit = 1
    assert posterior.length_limit == 5  # 2·min − 1: every row of >= 3 steps stays tileable
    posterior.length_limit = 99
    assert posterior.length_limit == 12
    posterior.length_limit = None
    assert posterior.length_limit == 12


@pytest.mark.parametrize("segment_model", ["amortised", "primitives"])
def test_recorded_command_events_start_options_unless_switched_off(segment_model):
    torch.manual_seed(0)
    states = torch.randn(2, 19, 2).cumsum(1) * 0.1
    batch = batch_of(states, [18, 15])
    events = torch.zeros(2, 18, dtype=torch.bool)
    events[0, 7] = events[1, 4] = True
    batch.set(C.COMMAND_EVENT, events)
    for use_events in (True, False):
        posterior, _ = tiny_model(segment_model=segment_model, command_events=use_events)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            starts = posterior(batch.copy()).get(posterior.option_b_key)
            plain = posterior(batch.exclude(C.COMMAND_EVENT)).get(posterior.option_b_key)
        if use_events:
            assert starts[0, 7] and starts[1, 4]
        else:
            assert torch.equal(starts, plain)  # the same model ignores them
    # a batch without events is scored as before (the key is optional, not an input)
    posterior, _ = tiny_model(segment_model=segment_model)
    assert C.COMMAND_EVENT not in posterior.in_keys
