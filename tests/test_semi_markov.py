"""The semi-Markov dynamic program against brute-force enumeration of every segmentation."""

from __future__ import annotations

import itertools

import pytest
import torch

from tvirl.modules.semi_markov import check_feasible, log_partition, segment_marginals, viterbi


def segmentations(n: int, lo: int, hi: int) -> list[list[tuple[int, int]]]:
    """Every tiling of [0, n) by (start, length) segments with lengths in [lo, hi]."""
    if n == 0:
        return [[]]
    out = []
    for length in range(lo, min(hi, n) + 1):
        out += [[(0, length)] + [(s + length, l) for s, l in rest] for rest in segmentations(n - length, lo, hi)]
    return out


def path_score(scores: torch.Tensor, path, lo: int) -> torch.Tensor:
    return sum(scores[s, l - lo] for s, l in path)


LO, HI, T = 2, 4, 11


@pytest.fixture
def problem():
    torch.manual_seed(0)
    lengths = torch.tensor([11, 9, 7, 2])
    scores = torch.randn(len(lengths), T, HI - LO + 1) * 2
    return scores, lengths


def test_log_partition_equals_enumeration(problem):
    scores, lengths = problem
    log_z = log_partition(scores, lengths, LO)
    for row, n in enumerate(lengths.tolist()):
        paths = segmentations(n, LO, HI)
        assert len(paths) > 0
        brute = torch.logsumexp(torch.stack([path_score(scores[row], p, LO) for p in paths]), 0)
        torch.testing.assert_close(log_z[row], brute)


def test_viterbi_equals_argmax_of_enumeration(problem):
    scores, lengths = problem
    starts, option_length = viterbi(scores, lengths, LO)
    for row, n in enumerate(lengths.tolist()):
        paths = segmentations(n, LO, HI)
        best = max(paths, key=lambda p: float(path_score(scores[row], p, LO)))
        assert starts[row].nonzero().flatten().tolist() == [s for s, _ in best]
        assert [int(option_length[row, s]) for s, _ in best] == [l for _, l in best]
        assert not starts[row, n:].any()


def test_marginals_are_posterior_probabilities(problem):
    scores, lengths = problem
    marginals = segment_marginals(scores, lengths, LO)
    for row, n in enumerate(lengths.tolist()):
        paths = segmentations(n, LO, HI)
        weights = torch.softmax(torch.stack([path_score(scores[row], p, LO) for p in paths]), 0)
        expected = torch.zeros_like(scores[row])
        for w, p in zip(weights, paths):
            for s, l in p:
                expected[s, l - LO] += w
        torch.testing.assert_close(marginals[row], expected)
        # every step is covered by exactly one option
        cover = torch.zeros(T)
        for s in range(T):
            for k in range(HI - LO + 1):
                cover[s : s + LO + k] += marginals[row, s, k]
        torch.testing.assert_close(cover[:n], torch.ones(n))


def test_gradient_is_posterior_weighted_gradient():
    """∇θ log Z = Σ_ζ p(ζ | τ) ∇θ score(ζ), with segment scores a nonlinear function of θ."""
    torch.manual_seed(1)
    theta = torch.randn(5, requires_grad=True)
    features = torch.randn(1, T, HI - LO + 1, 5)
    lengths = torch.tensor([T])

    def scores_of(t):
        return torch.tanh(features @ t) * 3

    (grad_dp,) = torch.autograd.grad(log_partition(scores_of(theta), lengths, LO).sum(), theta)
    paths = segmentations(T, LO, HI)
    values = torch.stack([path_score(scores_of(theta)[0], p, LO) for p in paths])
    weights = torch.softmax(values.detach(), 0)
    expected = torch.zeros(5)
    for w, p in zip(weights, paths):
        (g,) = torch.autograd.grad(path_score(scores_of(theta)[0], p, LO), theta)
        expected += w * g
    torch.testing.assert_close(grad_dp, expected)


def test_ignores_candidates_past_the_row_end(problem):
    scores, lengths = problem
    changed = scores.clone()
    for row, n in enumerate(lengths.tolist()):
        for s, k in itertools.product(range(T), range(HI - LO + 1)):
            if s + LO + k > n:
                changed[row, s, k] = 50.0
    torch.testing.assert_close(log_partition(changed, lengths, LO), log_partition(scores, lengths, LO))


def test_infeasible_rows_are_named():
    with pytest.raises(ValueError, match=r"row\(s\) \[1\].*fewer than the minimum option length 4"):
        check_feasible(torch.tensor([10, 3]), 4, 3)
    with pytest.raises(ValueError, match=r"row\(s\) \[0\] \(\[7\] steps\) cannot be split into options of 4..5"):
        check_feasible(torch.tensor([7, 8]), 4, 2)
    check_feasible(torch.tensor([4, 5, 8, 9, 10]), 4, 2)  # all tileable: no error


def test_a_broken_row_is_named_with_its_step():
    from tvirl.modules.semi_markov import first_bad_step

    scores = torch.zeros(2, 12, 3)
    scores[1, 4:, :] = float("nan")
    message = first_bad_step(scores, torch.tensor([12, 10]), 2)
    assert "row 1 (10 steps) breaks at step 6" in message and "non-finite candidate scores" in message


def test_kept_events_are_min_length_from_the_row_ends_and_from_the_previous_event():
    events = torch.zeros(2, 30, dtype=torch.bool)
    events[0, [2, 12, 15, 22, 27]] = True  # 2: too early; 15: 3 after 12; 27: 3 before the end
    events[1, [8, 9, 20, 26]] = True  # 9: 1 after 8; 20: exactly min before the end; 26: past the row
    from tvirl.modules.semi_markov import kept_events
    kept = kept_events(events, torch.tensor([30, 25]), 5)
    assert kept[0].nonzero().flatten().tolist() == [12, 22]
    assert kept[1].nonzero().flatten().tolist() == [8, 20]


def test_event_barrier_makes_every_kept_event_a_start_and_keeps_the_rest_to_the_scores():
    from tvirl.modules.semi_markov import event_barrier
    torch.manual_seed(0)
    lo, hi, n = 3, 7, 24
    lengths = torch.tensor([n, 20])
    events = torch.zeros(2, n, dtype=torch.bool)
    events[0, [7, 16]] = True
    events[1, [9, 10]] = True  # 10 follows 9 by one step: only 9 is kept
    scores = torch.randn(2, n, hi - lo + 1)
    barred = scores + event_barrier(events, lengths, lo, hi - lo + 1)
    starts, _ = viterbi(barred, lengths, lo)
    assert starts[0, [7, 16]].all() and starts[1, 9]
    # the same as the best of the brute-force segmentations that start an option at each kept event
    for row, keep in ((0, {7, 16}), (1, {9})):
        paths = [p for p in segmentations(int(lengths[row]), lo, hi) if keep <= {s for s, _ in p}]
        best = max(paths, key=lambda p: float(path_score(scores[row], p, lo)))
        assert starts[row].nonzero().flatten().tolist() == [s for s, _ in best]
    assert torch.isfinite(log_partition(barred, lengths, lo)).all()
    assert bool((log_partition(barred, lengths, lo) > -1e8).all())  # every row stays tileable
    with pytest.raises(ValueError, match="max >= 2 \\* min - 1"):
        event_barrier(events, lengths, 4, 3)  # options of 4..6 steps cannot tile every piece
