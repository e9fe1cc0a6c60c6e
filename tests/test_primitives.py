"""π as a mixture of linear-Gaussian primitives: the closed-form evidence against the Gaussian it
stands for, the posterior codes, playback, and exact inference on a toy case."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import MultivariateNormal

from tvirl.modules import OptionLengths, PrimitiveMixture, TVIModelConfig, make_tvi_modules
from tvirl.modules.primitives import legendre_values, phase_basis
from tvirl.objectives import SegmentalTVILoss


def windows_of(action: torch.Tensor, horizon: int) -> torch.Tensor:
    B, T, D = action.shape
    padded = torch.cat([action, action.new_zeros(B, horizon, D)], 1)
    return padded.unfold(1, horizon, 1)[:, :T].transpose(-1, -2)


def make_mixture(seed: int = 0, **kwargs) -> PrimitiveMixture:
    torch.manual_seed(seed)
    args = dict(min_length=3, max_length=6, num_primitives=3, parameter_dim=2, degree=4, hidden_size=16,
                init_scale=0.3)
    args.update(kwargs)
    return PrimitiveMixture(3, 3, **args).double()


def random_evidence(mix: PrimitiveMixture):
    """Random actions and start states (B 2, T 9), their evidence, σ² and log p(type)."""
    action = torch.randn(2, 9, 3, dtype=torch.float64) * 0.4
    start = torch.randn(2, 9, 3, dtype=torch.float64)
    parts = mix.segment_evidence(windows_of(action, mix.horizon), start)
    return action, start, parts, float(mix.scale.detach()) ** 2, torch.log_softmax(mix.type_logits, 0)


def test_each_length_s_basis_spans_the_option_s_whole_phase():
    basis = phase_basis(3, 7, 4).double()
    ends = legendre_values(torch.tensor([1.0, -1.0], dtype=torch.float64), 4)
    for row, length in enumerate(range(3, 8)):
        assert torch.allclose(basis[row, :length].sum(0), ends[0] - ends[1], atol=1e-6)  # reaches τ = 1 at L
        assert not basis[row, length:].any()


def test_harmonic_paths_start_at_the_option_s_start_and_draw_whole_cycles():
    basis = phase_basis(4, 9, 2, harmonics=2).double()
    for row, length in enumerate(range(4, 10)):
        path = basis[row, :length].cumsum(0)
        tau = torch.linspace(-1.0, 1.0, length + 1, dtype=torch.float64)[1:]
        for m in (1, 2):  # columns 2 + (m − 1): sin, 2 + 2 + (m − 1): 1 − cos
            assert torch.allclose(path[:, 1 + m], torch.sin(m * math.pi * (tau + 1)), atol=1e-6)
            assert torch.allclose(path[:, 3 + m], 1 - torch.cos(m * math.pi * (tau + 1)), atol=1e-6)
        assert torch.allclose(path[-1, 2:], torch.zeros(4, dtype=torch.float64), atol=1e-6)  # back where it began


def test_two_cycles_need_the_harmonics_at_degree_6():
    length = 16
    target = torch.sin(4 * math.pi * torch.arange(length + 1, dtype=torch.float64) / length).diff()

    def residual(harmonics: int) -> float:
        basis = phase_basis(length, length, 6, harmonics)[0].double()
        weights = torch.linalg.lstsq(basis, target.unsqueeze(-1)).solution
        return float((basis @ weights).squeeze(-1).sub(target).pow(2).sum() / target.pow(2).sum())

    assert residual(0) > 0.1  # a polynomial of degree 6 cannot draw two cycles
    assert residual(2) < 1e-8


@pytest.mark.parametrize("harmonics", [0, 1])
def test_the_closed_form_evidence_is_the_gaussian_with_z_and_the_type_summed_out(harmonics):
    mix = make_mixture(harmonics=harmonics)
    n = mix.num_basis
    action, start, parts, sigma2, log_type = random_evidence(mix)
    for b, i, length in ((0, 0, 3), (1, 2, 6), (0, 5, 4)):
        psi = torch.kron(mix.basis[length - 3, :length], torch.eye(3, dtype=torch.float64))  # [(L·D), (deg·D)]
        target = action[b, i : i + length].reshape(-1)
        means = mix.mean(start[b, i]).view(3, n, 3)
        terms = []
        for k in range(3):
            A = mix.spans[k].reshape(n * 3, 2)
            cov = sigma2 * torch.eye(3 * length, dtype=torch.float64) + psi @ A @ A.T @ psi.T
            terms.append(log_type[k] + MultivariateNormal(psi @ means[k].reshape(-1), cov).log_prob(target))
        expected = torch.logsumexp(torch.stack(terms), 0)
        assert torch.allclose(parts["evidence"][b, i, length - 3], expected, atol=1e-6)
        posterior = torch.stack(terms) - expected
        assert torch.allclose(parts["type_log_posterior"][b, i, length - 3], posterior, atol=1e-6)


def test_the_code_holds_the_map_type_its_parameters_posterior_mean_and_the_length():
    mix = make_mixture(1)
    action = torch.randn(1, 8, 3, dtype=torch.float64) * 0.4
    start = torch.randn(1, 8, 3, dtype=torch.float64)
    parts = mix.segment_evidence(windows_of(action, mix.horizon), start)
    index = torch.randint(0, 4, (1, 8, 2), generator=torch.Generator().manual_seed(0))  # two lengths per start
    codes = mix.codes(parts, index)
    sigma2 = float(mix.scale.detach()) ** 2
    checked = 0
    for i in range(8):
        for n in range(2):
            length = int(index[0, i, n]) + 3
            if i + length > 8:
                continue
            code = codes[0, i, n]
            k = int(parts["type_log_posterior"][0, i, length - 3].argmax())
            assert torch.equal(code[:3], torch.nn.functional.one_hot(torch.tensor(k), 3).double())
            assert code[-1] == pytest.approx(length / 6)
            psi = torch.kron(mix.basis[length - 3, :length], torch.eye(3, dtype=torch.float64))
            A = psi @ mix.spans[k].reshape(12, 2)
            residual = action[0, i : i + length].reshape(-1) - psi @ mix.mean(start[0, i]).view(3, 12)[k]
            mean_z = torch.linalg.solve(sigma2 * torch.eye(2, dtype=torch.float64) + A.T @ A, A.T @ residual)
            assert torch.allclose(code[3:5], mean_z, atol=1e-6)
            checked += 1
    assert checked >= 6
    # playback draws the type's mean path with those parameters, for L steps, then holds
    i, length = 1, 5
    code = mix.codes(parts, torch.full((1, 8, 1), length - 3))[0, i, 0]
    k = int(code[:3].argmax())
    psi = torch.kron(mix.basis[length - 3, :length], torch.eye(3, dtype=torch.float64))
    plan = mix(code, start[0, i])
    expected = psi @ (mix.mean(start[0, i]).view(3, 12)[k] + mix.spans[k].reshape(12, 2) @ code[3:5])
    assert torch.allclose(plan[:length].reshape(-1), expected, atol=1e-6)
    assert not plan[length:].any()


def test_the_amplitude_is_summed_out_exactly_and_its_posterior_mean_is_in_the_code():
    """α ~ N(1, τ_k²) scaling c_k(s): the evidence is the Gaussian with τ_k² Ψc cᵀΨᵀ added to the
    covariance; the code holds the joint posterior mean of (z, α), and playback draws α c + A z."""
    mix = make_mixture(4, amplitude_scale=0.7)
    with torch.no_grad():
        mix.log_amplitude_scale.copy_(torch.tensor([0.7, 0.2, 1.5], dtype=torch.float64).log())
    assert mix.code_dim == 3 + 2 + 1 + 1
    n = mix.num_basis
    action, start, parts, sigma2, log_type = random_evidence(mix)
    tau = mix.log_amplitude_scale.exp()
    for b, i, length in ((0, 0, 3), (1, 2, 6), (0, 5, 4)):
        psi = torch.kron(mix.basis[length - 3, :length], torch.eye(3, dtype=torch.float64))
        target = action[b, i : i + length].reshape(-1)
        means = mix.mean(start[b, i]).view(3, n * 3)
        terms, joint_means = [], []
        for k in range(3):
            loading = torch.cat([psi @ mix.spans[k].reshape(n * 3, 2), (psi @ means[k]).unsqueeze(-1)], 1)
            prior_std = torch.cat([torch.ones(2, dtype=torch.float64), tau[k : k + 1]])
            loading = loading * prior_std  # (z, α − 1) in units of their prior std
            cov = sigma2 * torch.eye(3 * length, dtype=torch.float64) + loading @ loading.T
            terms.append(log_type[k] + MultivariateNormal(psi @ means[k], cov).log_prob(target))
            white = torch.linalg.solve(sigma2 * torch.eye(3, dtype=torch.float64) + loading.T @ loading,
                                       loading.T @ (target - psi @ means[k]))
            joint_means.append((white * prior_std).detach() + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
        expected = torch.logsumexp(torch.stack(terms), 0)
        assert torch.allclose(parts["evidence"][b, i, length - 3], expected, atol=1e-6)
        code = mix.codes(parts, torch.full((2, 9, 1), length - 3))[b, i, 0]
        k = int(code[:3].argmax())
        assert k == int(torch.stack(terms).argmax())
        torch.testing.assert_close(code[3:6], joint_means[k], atol=1e-6, rtol=1e-6)
        plan = mix(code, start[b, i])
        drawn = psi @ (code[5] * means[k] + mix.spans[k].reshape(n * 3, 2) @ code[3:5])
        torch.testing.assert_close(plan[:length].reshape(-1), drawn.detach(), atol=1e-6, rtol=1e-6)
    # a held motion (zero actions) from a state where the type moves: α → 0 makes it likely
    still = torch.zeros(1, 6, 3, dtype=torch.float64)
    begin = torch.randn(1, 6, 3, dtype=torch.float64)
    off = make_mixture(4)
    off.load_state_dict({k: v for k, v in mix.state_dict().items() if k != "log_amplitude_scale"})
    held = mix.segment_evidence(windows_of(still, 6), begin)["evidence"][0, 0, 3]
    fixed = off.segment_evidence(windows_of(still, 6), begin)["evidence"][0, 0, 3]
    assert held > fixed + 1.0
    assert make_mixture(amplitude_scale=0.0).log_amplitude_scale is None  # 0: off, α = 1
    with pytest.raises(ValueError, match="amplitude_scale must be >= 0"):
        make_mixture(amplitude_scale=-1.0)


def test_starts_outside_the_mask_are_not_scored_and_the_rest_are_unchanged():
    mix = make_mixture(2)
    mask = torch.arange(9)[None] < torch.tensor([[5], [9]])  # the padded row first: positions shift
    action = torch.randn(2, 9, 3, dtype=torch.float64) * 0.4 * mask.unsqueeze(-1)
    start = torch.randn(2, 9, 3, dtype=torch.float64)
    full = mix.segment_evidence(windows_of(action, mix.horizon), start)
    masked = mix.segment_evidence(windows_of(action, mix.horizon), start, mask)
    assert masked["whitened"].shape[1] == int(mask.sum())  # only the valid starts were scored
    torch.testing.assert_close(masked["evidence"][mask], full["evidence"][mask])
    assert not masked["evidence"][~mask].any()
    index = torch.randint(0, 4, (2, 9, 3), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(mix.codes(masked, index)[mask], mix.codes(full, index)[mask])


def test_a_path_code_holds_the_motion_its_type_code_draws():
    """code="path": the MAP type's mean path weights c_k(s) + A_k E[z] and the length; playing it
    back gives the same plan as the type code, and the code dim is num_basis · D + 1."""
    type_mix, path_mix = make_mixture(3), make_mixture(3, code="path")
    path_mix.load_state_dict(type_mix.state_dict())
    mask = torch.arange(9)[None] < torch.tensor([[6], [9]])
    action = torch.randn(2, 9, 3, dtype=torch.float64) * 0.4 * mask.unsqueeze(-1)
    start = torch.randn(2, 9, 3, dtype=torch.float64)
    index = torch.randint(0, 4, (2, 9, 2), generator=torch.Generator().manual_seed(2))
    by_type = type_mix.codes(type_mix.segment_evidence(windows_of(action, 6), start, mask), index)
    by_path = path_mix.codes(path_mix.segment_evidence(windows_of(action, 6), start, mask), index)
    assert by_path.shape[-1] == path_mix.code_dim == 4 * 3 + 1
    torch.testing.assert_close(by_path[..., -1], by_type[..., -1])
    starts = start.unsqueeze(2).expand(-1, -1, 2, -1)
    plans = path_mix(by_path, starts)
    torch.testing.assert_close(plans[mask], type_mix(by_type, starts)[mask])
    assert plans[mask].abs().amax() > 0.1  # not a trivially empty plan
    with pytest.raises(ValueError, match="code must be one of"):
        make_mixture(code="weights")


def test_exact_inference_with_primitives_finds_a_toy_segmentation_and_its_types():
    """Two primitive kinds (move dim 0 by a random amount with a min-jerk-like profile; hold),
    alternating in options of 4–7 steps: trained by log Z, the MAP options are the true ones
    and their types separate the kinds."""
    torch.manual_seed(0)
    B, D = 48, 2

    def trajectory():
        lengths = [5, 5, 5, 5]  # a random tiling of 20 steps by options of 4–7 steps
        for _ in range(6):
            i, j = torch.randint(4, (2,)).tolist()
            if i != j and lengths[i] < 7 and lengths[j] > 4:
                lengths[i], lengths[j] = lengths[i] + 1, lengths[j] - 1
        states, bounds, kinds, s, kind = [torch.zeros(D)], [], [], torch.zeros(D), int(torch.randint(2, ()))
        for L in lengths:
            tau = torch.arange(1, L + 1) / L
            profile = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            step = torch.zeros(D)
            step[0] = float(torch.randn(())) + (1.5 if torch.rand(()) < 0.5 else -1.5)
            seg = s + (profile[:, None] * step if kind == 0 else torch.zeros(L, D))
            bounds.append(len(states) - 1)
            kinds += [kind] * L
            states += list(seg)
            s, kind = seg[-1], 1 - kind
        return torch.stack(states), bounds, kinds

    data = [trajectory() for _ in range(B)]
    obs = torch.stack([d[0] for d in data])
    td = TensorDict({"observation": obs[:, :-1], "action": obs[:, 1:] - obs[:, :-1],
                     ("collector", "mask"): torch.ones(B, 20, dtype=torch.bool)}, [B, 20])
    config = TVIModelConfig(D, D, option_lengths=OptionLengths(4, 7), segment_model="primitives", num_primitives=2,
                            basis_degree=5,
                            hidden_size=16, action_rms=float(td.get("action").std()))
    posterior, _, _ = make_tvi_modules(config)
    loss = SegmentalTVILoss(posterior)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(150):
        out = loss(td)
        optim.zero_grad()
        out["loss_segmental"].backward()
        optim.step()
    found = posterior(td.copy())
    starts = found.get(posterior.option_b_key)
    hits = sum(set(starts[r].nonzero().flatten().tolist()) == set(d[1]) for r, d in enumerate(data))
    assert hits >= 0.8 * B
    types = found.get(("option", "type"))
    kinds = torch.tensor([d[2] for d in data])
    agree = (types == kinds).float().mean()
    assert max(agree, 1 - agree) > 0.95  # the two types are the two kinds (up to their order)
    assert float(posterior.decoder.scale) < 0.3 * config.action_rms  # sharper than the data's spread
    # the types' usage, as the splitting rule reads it: MAP options per type, the module's mode kept
    posterior.train()
    counts = posterior.type_counts(td)
    assert posterior.training and counts.shape == (2,)
    assert float(counts.sum()) == float(starts.sum()) and float(counts[1]) == float((types[starts] == 1).sum())
    assert float(counts.min()) > 0.3 * float(counts.max())  # both kinds are drawn


def test_type_mixing_shares_the_gradient_among_the_types_and_keeps_the_value():
    mix = make_mixture(2)
    action = torch.randn(1, 8, 3, dtype=torch.float64) * 0.4
    start = torch.randn(1, 8, 3, dtype=torch.float64)
    windows = windows_of(action, mix.horizon)

    def type_logit_gradient(eps: float) -> tuple[torch.Tensor, torch.Tensor]:
        mix.zero_grad()
        mix.type_mixing = eps
        evidence = mix.segment_evidence(windows, start)["evidence"][0, 0, 0]
        evidence.backward()
        return evidence.detach(), mix.type_logits.grad.clone()

    exact_value, exact_grad = type_logit_gradient(0.0)
    mixed_value, mixed_grad = type_logit_gradient(0.5)
    assert torch.allclose(exact_value, mixed_value)  # the score (and so the DP) is unchanged
    # d/dlogits of Σ_k share_k · log_softmax_k = share − softmax(logits)
    prior = torch.softmax(mix.type_logits.detach(), 0)
    posterior = exact_grad + prior
    torch.testing.assert_close(mixed_grad + prior, 0.5 * posterior + 0.5 / 3)
    mix.eval()
    _, eval_grad = type_logit_gradient(0.5)
    torch.testing.assert_close(eval_grad, exact_grad)  # evaluation is never mixed


def test_per_dim_units_score_each_dim_in_its_own_unit_and_play_back_in_the_data_s():
    """With units u, a = u ⊙ a′ where a′ follows the unit-free mixture: the evidence is the
    Gaussian with mean u ⊙ Ψc and covariance U (σ²I + ΨAAᵀΨᵀ) U, and playback is u ⊙ the
    unit-free path."""
    unit = torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64)
    mix, plain = make_mixture(action_unit=unit.tolist()), make_mixture()
    action, start, parts, sigma2, log_type = random_evidence(mix)
    b, i, length = 1, 2, 5
    psi = torch.kron(mix.basis[length - 3, :length], torch.eye(3, dtype=torch.float64))
    scale = torch.diag(unit.repeat(length))
    means = mix.mean(start[b, i]).view(3, 4, 3)
    terms = []
    for k in range(3):
        A = mix.spans[k].reshape(4 * 3, 2)
        cov = scale @ (sigma2 * torch.eye(3 * length, dtype=torch.float64) + psi @ A @ A.T @ psi.T) @ scale
        terms.append(log_type[k] + MultivariateNormal(scale @ psi @ means[k].reshape(-1), cov).log_prob(
            action[b, i : i + length].reshape(-1)))
    assert torch.allclose(parts["evidence"][b, i, length - 3], torch.logsumexp(torch.stack(terms), 0), atol=1e-6)
    code = mix.codes(parts, torch.full((2, 9, 1), length - 3))[b, i, 0]
    torch.testing.assert_close(mix(code, start[b, i]), plain(code, start[b, i]) * unit)
    with pytest.raises(ValueError, match="3 positive entries"):
        make_mixture(action_unit=[1.0, 0.0, 1.0])


def test_per_dim_units_come_from_the_data_s_std_with_a_floor():
    config = TVIModelConfig(2, 3, action_rms=0.1, action_std=(0.2, 0.001, 0.05), action_units="per_dim")
    rms = math.sqrt((0.04 + 0.001**2 + 0.0025) / 3)
    assert config.action_unit() == pytest.approx((0.2 / rms, 0.1, 0.05 / rms))  # the near-constant dim floored
    assert TVIModelConfig(2, 3, action_rms=0.1, action_std=(0.2, 0.001, 0.05)).action_unit() == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="per_dim needs action_std"):
        TVIModelConfig(2, 3, action_rms=0.1, action_units="per_dim")
    with pytest.raises(ValueError, match="action_std has 2 entries"):
        TVIModelConfig(2, 3, action_rms=0.1, action_std=(0.1, 0.2))
    posterior = make_tvi_modules(TVIModelConfig(2, 3, action_rms=0.1, action_std=(0.2, 0.001, 0.05),
                                                action_units="per_dim", segment_model="amortised"))[0]
    torch.testing.assert_close(posterior.decoder.unit, torch.tensor(config.action_unit(), dtype=torch.float32))


def test_split_type_divides_the_source_s_span_directions_and_shares_its_prior_and_adam_moments():
    mix = make_mixture(3, parameter_dim=3)
    with torch.no_grad():
        mix.type_logits.copy_(torch.tensor([2.0, -6.0, 0.0], dtype=torch.float64))
    optim = torch.optim.Adam(mix.parameters(), lr=1e-2)
    action = torch.randn(1, 8, 3, dtype=torch.float64) * 0.4
    start = torch.randn(1, 8, 3, dtype=torch.float64)
    mix.segment_evidence(windows_of(action, mix.horizon), start)["evidence"].sum().neg().backward()
    optim.step()
    prior = torch.softmax(mix.type_logits.detach(), 0)
    source, third = mix.spans.detach()[0].clone(), mix.spans.detach()[2].clone()
    singular = torch.linalg.svdvals(source.reshape(-1, 3))
    mix.split_type(0, 1, noise=0.0, optimizer=optim)
    after = torch.softmax(mix.type_logits.detach(), 0)
    torch.testing.assert_close(after[0], after[1])  # the two halves share the source's prior ...
    # ... whose mass against the untouched type is unchanged (the dead type's own mass is dropped)
    torch.testing.assert_close((after[0] + after[1]) / after[2], prior[0] / prior[2])
    kept, moved = (mix.spans.detach()[k].reshape(-1, 3) for k in (0, 1))
    torch.testing.assert_close(kept + moved, source.reshape(-1, 3))  # the spans sum to the source's
    torch.testing.assert_close(torch.linalg.svdvals(kept)[:2], singular[[0, 2]])  # 1st and 3rd directions stay
    torch.testing.assert_close(torch.linalg.svdvals(moved)[0], singular[1])  # the 2nd moves
    assert float((kept.T @ moved).abs().max()) < 1e-9  # orthogonal halves
    J, D = mix.num_basis, mix.action_dim
    last = mix.mean[-1]
    torch.testing.assert_close(last.weight[J * D : 2 * J * D], last.weight[:J * D])  # c_1(s) = c_0(s)
    torch.testing.assert_close(last.bias[J * D : 2 * J * D], last.bias[:J * D])
    state = optim.state[mix.spans]
    for moment in ("exp_avg", "exp_avg_sq"):
        torch.testing.assert_close(state[moment][1], state[moment][0])
    torch.testing.assert_close(mix.spans.detach()[2], third)  # the third type is untouched
    before = mix.spans.detach()[0].clone()
    mix.split_type(0, 1, noise=0.5, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(mix.spans.detach()[:2].sum(0), before)  # opposite perturbations: the sum stays
    assert not torch.allclose(mix.spans.detach()[1].reshape(-1, 3) @ mix.spans.detach()[0].reshape(-1, 3).T,
                              torch.zeros(()).double())  # ... but the halves are no longer orthogonal


def test_type_splitting_refills_dead_types_from_the_heaviest_within_its_epochs():
    from tvirl.trainers import TypeSplitting

    mix = make_mixture(4, num_primitives=4)
    with torch.no_grad():
        mix.type_logits.copy_(torch.tensor([3.0, 1.5, -8.0, -8.0], dtype=torch.float64))
    third = mix.spans.detach()[1].clone()
    hook = TypeSplitting(mix, first=2, last=4)
    hook(1)  # before its epochs: nothing happens
    assert hook.splits == []
    hook(2)
    # type 0 is the heaviest: it fills type 2; then type 0 (half of e^3) is still the heaviest and fills type 3
    assert hook.splits == [(2, 0, 2), (2, 0, 3)]
    prior = torch.softmax(mix.type_logits.detach(), 0)
    assert bool((prior > 0.25 / 4).all())  # no dead type is left
    torch.testing.assert_close(prior[0], prior[3])
    torch.testing.assert_close(prior[2], prior[0] * 2)  # type 2 kept the half of type 0 it took first
    torch.testing.assert_close(mix.spans.detach()[1], third)
    hook(4)  # after its epochs
    assert len(hook.splits) == 2


def test_type_splitting_on_the_options_share_refills_each_dead_type_once_and_keeps_the_count():
    """With ``usage`` a type is dead by its share of the options, whatever its prior; a type refilled
    once is not refilled again (its count is a buffer of the decoder, kept in checkpoints)."""
    from tvirl.trainers import TypeSplitting

    mix = make_mixture(5, num_primitives=4)  # uniform prior: no type is dead by it
    usage = torch.tensor([60.0, 38.0, 2.0, 0.0])
    hook = TypeSplitting(mix, first=0, last=10, usage=lambda: usage)
    hook(0)
    # shares 0.60 / 0.38 / 0.02 / 0: types 2 and 3 are below 0.25 / 4; type 0 fills 2, then type 1
    # (0.38 against type 0's remaining 0.30) fills 3
    assert hook.splits == [(0, 0, 2), (0, 1, 3)]
    assert mix.refills.tolist() == [0, 0, 1, 1]
    hook(1)  # the same usage: the refilled halves died again; they are not refilled a second time
    assert len(hook.splits) == 2
    state = mix.state_dict()
    assert state["refills"].tolist() == [0, 0, 1, 1]
    fresh = make_mixture(6, num_primitives=4)
    fresh.load_state_dict({k: v for k, v in state.items() if k != "refills"})  # a checkpoint from before the count
    assert fresh.refills.tolist() == [0, 0, 0, 0]
    fresh.load_state_dict(state)
    assert fresh.refills.tolist() == [0, 0, 1, 1]


def _two_cycle_skills(batch: int = 24, skills: int = 4, length: int = 10) -> TensorDict:
    """Trajectories of skills that each move dim 0 through two cycles of a sine (random amplitude)."""
    torch.manual_seed(3)
    j = torch.arange(length + 1) / length
    paths = []
    for _ in range(batch):
        amplitude = (torch.rand(skills) + 0.5) * torch.where(torch.rand(skills) < 0.5, -1.0, 1.0)
        dim0 = torch.cat([amplitude[k] * torch.sin(4 * math.pi * j[1:]) for k in range(skills)])
        paths.append(torch.stack([torch.cat([torch.zeros(1), dim0]), torch.zeros(skills * length + 1)], -1))
    obs = torch.stack(paths).double()
    T = skills * length
    return TensorDict({"observation": obs[:, :-1], "action": obs[:, 1:] - obs[:, :-1],
                       ("collector", "mask"): torch.ones(batch, T, dtype=torch.bool)}, [batch, T])


def _one_live_type(td: TensorDict, segment: int, max_length: int = 12, harmonics: int = 2):
    """A posterior whose only live type (0) is fitted to the data's consecutive ``segment``-step pieces."""
    config = TVIModelConfig(2, 2, option_lengths=OptionLengths(4, max_length), segment_model="primitives",
                            num_primitives=3, primitive_dim=2, basis_degree=4, basis_harmonics=harmonics,
                            hidden_size=8, action_rms=float(td.get("action").std()))
    posterior = make_tvi_modules(config)[0].double()
    decoder = posterior.decoder
    pieces = [td.get("action")[n, i : i + segment] for n in range(td.shape[0]) for i in range(0, td.shape[1], segment)]
    with torch.no_grad():
        decoder.fit_type(0, pieces, source=0)
        decoder.type_logits.copy_(torch.tensor([0.0, -30.0, -30.0]))
        decoder.log_scale.fill_(math.log(0.01 * config.action_rms))
    decoder.refills.zero_()
    return posterior


def _halves_posterior(td: TensorDict):
    """A posterior whose only live type (0) is fitted to the skills' one-cycle halves."""
    return _one_live_type(td, 5)


def test_fit_type_makes_a_type_the_gaussian_of_its_segments():
    td = _two_cycle_skills()
    posterior = _halves_posterior(td)
    decoder = posterior.decoder
    found = posterior(td.copy())
    starts = found.get(posterior.option_b_key)
    assert starts[:, ::5].all() and starts.sum() == starts[:, ::5].numel()  # every half is an option of type 0
    assert bool((found.get(("option", "type"))[starts] == 0).all())
    # its mean path is the halves' mean weights (0: the amplitudes' signs are balanced), its span their spread
    weights = decoder.mean[-1].bias.detach().view(3, decoder.num_basis, 2)[0]
    assert float(weights.abs().max()) < 0.2 * float(decoder.spans.detach()[0].abs().max())
    decoder.fit_type(2, [td.get("action")[n, :10] for n in range(4)], source=0)
    assert decoder.refills.tolist() == [0, 0, 1]  # a fitted type counts as refilled
    with pytest.raises(ValueError, match="outside the option lengths"):
        decoder.fit_type(1, [td.get("action")[0, :20]], source=0)


def test_a_merge_move_joins_options_cut_in_two_and_is_undone_where_log_z_falls():
    from tvirl.trainers import TypeMerging

    td = _two_cycle_skills()
    posterior = _halves_posterior(td)
    hook = TypeMerging(posterior, [td], first=0, last=2)
    hook(0)
    (epoch, source, target, before, after, kept), = hook.moves
    assert (epoch, source, kept) == (0, 0, True) and target in (1, 2) and after > before + 100
    found = posterior(td.copy())
    starts = found.get(posterior.option_b_key)
    assert starts[:, ::10].all() and starts.sum() == starts[:, ::10].numel()  # each skill is one option now
    assert bool((found.get(("option", "type"))[starts] == target).all())
    hook(2)  # after its epochs: nothing
    assert len(hook.moves) == 1
    # a move that lowers the probe's log Z is undone: the decoder is as it was
    posterior = _halves_posterior(td)
    saved = {k: v.clone() for k, v in posterior.decoder.state_dict().items()}

    def ruinous_fit(target, segments, source):
        with torch.no_grad():
            posterior.decoder.type_logits[target] = 30.0  # a type that claims every option, drawing nothing well
    posterior.decoder.fit_type = ruinous_fit
    hook = TypeMerging(posterior, [td], first=0, last=2)
    hook(0)
    assert hook.moves[0][5] is False and hook.moves[0][4] < hook.moves[0][3]
    for key, value in posterior.decoder.state_dict().items():
        torch.testing.assert_close(value, saved[key])


def _still_then_motion_skills(batch: int = 6, skills: int = 3, half: int = 6, seed: int = 0) -> TensorDict:
    """Each skill: a gripper-like bump on dim 1 with dim 0 still, then a bump on dim 0 with dim 1
    still (``half`` steps each, random amplitudes): two motions that one option of 2·half steps can hold."""
    generator = torch.Generator().manual_seed(seed)
    bump = torch.sin(math.pi * (torch.arange(half) + 0.5) / half)
    actions = torch.zeros(batch, skills * 2 * half, 2)
    for n in range(batch):
        for k in range(skills):
            first, second = 0.5 + torch.rand(2, generator=generator)
            actions[n, 2 * k * half : (2 * k + 1) * half, 1] = first * bump
            actions[n, (2 * k + 1) * half : (2 * k + 2) * half, 0] = second * bump
    obs = torch.cat([torch.zeros(batch, 1, 2), actions.cumsum(1)], 1).double()
    T = actions.shape[1]
    return TensorDict({"observation": obs[:, :-1], "action": obs[:, 1:] - obs[:, :-1],
                       ("collector", "mask"): torch.ones(batch, T, dtype=torch.bool)}, [batch, T])


def _joined_posterior(td: TensorDict, half: int = 6):
    """A posterior whose only live type (0) is fitted to the joined skills (2·half steps each)."""
    return _one_live_type(td, 2 * half, max_length=2 * half, harmonics=0)


def test_best_cut_finds_where_a_still_phase_ends():
    from tvirl.trainers.type_moves import best_cut, rest_points

    td = _still_then_motion_skills()
    decoder = _joined_posterior(td).decoder
    cuts = [best_cut(td.get("action")[n, i : i + 12], decoder.basis, decoder.min_length)
            for n in range(6) for i in (0, 12, 24)]
    assert cuts == [6] * 18
    joined = td.get("action")[0, :12]
    assert 6 in rest_points(joined, 4, 12)  # the pause between the two bumps
    assert best_cut(joined, decoder.basis, 4, rest_points(joined, 4, 12)) == 6
    one_motion = torch.sin(math.pi * (torch.arange(12) + 0.5) / 12).unsqueeze(-1).expand(12, 2)
    assert rest_points(one_motion, 4, 12) == []  # a single smooth motion never pauses inside
    longer = _still_then_motion_skills(half=8, seed=1)  # the same at another length
    decoder = _joined_posterior(longer, half=8).decoder
    assert {best_cut(longer.get("action")[n, i : i + 16], decoder.basis, decoder.min_length)
            for n in range(6) for i in (0, 16, 32)} == {8}


def test_a_cut_move_splits_options_that_hold_two_motions():
    from tvirl.trainers import TypeCutting

    td = _still_then_motion_skills()
    posterior = _joined_posterior(td)
    found = posterior(td.copy())
    assert found.get(posterior.option_b_key)[:, ::12].all()  # before: one option per joined skill
    assert found.get(posterior.option_b_key).sum() == 18
    hook = TypeCutting(posterior, [td], first=0, last=2)
    decoder = posterior.decoder
    hook.optimizer = torch.optim.Adam(decoder.parameters())
    decoder.spans.pow(2).mul(torch.arange(1.0, 4.0, dtype=torch.float64).view(3, 1, 1, 1)).sum().backward()
    hook.optimizer.step()  # a moment estimate per type
    hook(0)
    (epoch, source, target, before, after, kept), = hook.moves
    assert (epoch, source, kept) == (0, 0, True) and target in (1, 2) and after > before + 100
    found = posterior(td.copy())
    starts, kinds = found.get(posterior.option_b_key), found.get(("option", "type"))
    assert starts[:, ::6].all() and starts.sum() == starts[:, ::6].numel()  # each motion its own option
    heads = 3 - target  # the other dead type: type 0 keeps its joined fit
    assert bool((kinds[:, 0::12] == heads).all()) and bool((kinds[:, 6::12] == target).all())
    moments = hook.optimizer.state[decoder.spans]["exp_avg_sq"]
    for fitted in (heads, target):  # both new types start with the source's Adam moments
        torch.testing.assert_close(moments[fitted], moments[0])
    # with a single dead type the source itself is refitted to the heads
    posterior = _joined_posterior(td)
    with torch.no_grad():
        posterior.decoder.type_logits.copy_(torch.tensor([0.0, 0.0, -30.0]))  # type 1 alive (it draws nothing well)
    posterior.decoder.fit_type(1, [td.get("action")[n, :12] for n in range(6)], source=0)
    posterior.decoder.refills.zero_()
    hook = TypeCutting(posterior, [td], first=0, last=2)
    hook(0)
    kept = [move for move in hook.moves if move[5]]
    assert kept and kept[0][2] == 2
    found = posterior(td.copy())
    starts, kinds = found.get(posterior.option_b_key), found.get(("option", "type"))
    assert starts[:, ::6].all() and bool((kinds[:, 6::12] == 2).all())


def test_a_cut_move_is_undone_where_each_option_holds_one_motion():
    from tvirl.trainers import TypeCutting

    td = _two_cycle_skills()
    posterior = _one_live_type(td, 10)  # one type, one option per two-cycle skill
    decoder = posterior.decoder
    saved = {k: v.clone() for k, v in decoder.state_dict().items()}
    hook = TypeCutting(posterior, [td], first=0, last=2)
    hook(0)
    (_, source, _, before, after, kept), = hook.moves
    assert source == 0 and not kept and after < before - 100  # two halves cost more than they explain
    for key, value in decoder.state_dict().items():
        torch.testing.assert_close(value, saved[key])
