"""Exact inference over option boundaries: a semi-Markov dynamic program over segmentations.

A segmentation of a trajectory of ``n`` steps is a sequence of options (segments) that tile
``[0, n)``, each of a length in ``[min_length, min_length + num_lengths - 1]``. Given a score
``scores[b, i, l]`` for every candidate segment (starting at step ``i``, of length
``min_length + l``), the weight of a segmentation is the sum of its segments' scores, and

- :func:`log_partition` is the log-sum-exp over all segmentations (the forward recursion
  ``α_t = logsumexp_L(α_{t-L} + scores[t-L, L])``); its gradient with respect to ``scores``
  is each candidate's posterior marginal, so autograd *is* the backward pass;
- :func:`segment_marginals` returns those marginals;
- :func:`viterbi` returns the best segmentation (the same recursion with max);
- :func:`event_barrier` bars the candidates that a recorded command event falls inside, so every
  kept event starts an option.

Every recursion is vectorised over the batch and the candidate lengths; its only loop is over
time. Unreachable values are a large finite negative number (:data:`NEG`), not ``-inf``, so
that gradients stay finite where no segmentation can pass.
"""

from __future__ import annotations

import torch

NEG = -1.0e9  # log-weight of an impossible segment or prefix (finite: no NaN in gradients)


def segment_lengths(min_length: int, num_lengths: int, device: torch.device | None = None) -> torch.Tensor:
    """The candidate option lengths ``[num_lengths]``: min_length, min_length + 1, …"""
    return torch.arange(min_length, min_length + num_lengths, device=device)


def valid_segments(lengths: torch.Tensor, num_steps: int, min_length: int, num_lengths: int) -> torch.Tensor:
    """``[B, T, num_lengths]`` bool: the candidate fits inside its trajectory (``i + L ≤ n_b``)."""
    starts = torch.arange(num_steps, device=lengths.device)[:, None]
    ends = starts + segment_lengths(min_length, num_lengths, lengths.device)
    return ends.unsqueeze(0) <= lengths.view(-1, 1, 1)


def _recursion(scores: torch.Tensor, lengths: torch.Tensor, min_length: int, use_max: bool):
    B, T, num_lengths = scores.shape
    seg = segment_lengths(min_length, num_lengths, scores.device)
    scores = torch.where(valid_segments(lengths, T, min_length, num_lengths), scores, NEG)
    # End-aligned layout, built once by shifting each length's column: by_end[t][:, l] scores the
    # option of length seg[l] that ends just before t (slices and unbind: cheap backward passes).
    pad = scores.new_full((B, int(seg[-1]) + 1), NEG)
    by_end = torch.stack(
        [torch.cat([pad[:, : min_length + l], scores[:, :, l]], 1)[:, : T + 1] for l in range(num_lengths)], -1
    ).unbind(1)
    alphas = [scores.new_zeros(B)]
    pointers = [torch.zeros(B, dtype=torch.long, device=scores.device)]
    for t in range(1, T + 1):
        usable = min(num_lengths, t - min_length + 1)  # lengths 0 .. usable-1 start at or after 0
        if usable <= 0:
            alphas.append(scores.new_full((B,), NEG))
            pointers.append(pointers[0])
            continue
        previous = torch.stack(alphas[t - min_length - usable + 1 : t - min_length + 1][::-1], -1)
        candidates = previous + by_end[t][:, :usable]
        if use_max:
            best, arg = candidates.max(-1)
            alphas.append(best)
            pointers.append(arg)
        else:
            alphas.append(torch.logsumexp(candidates, -1))
    return torch.stack(alphas, 1), torch.stack(pointers, 1)


def check_feasible(lengths: torch.Tensor, min_length: int, num_lengths: int) -> None:
    """Raise a clear error when a trajectory is shorter than ``min_length`` or cannot be tiled
    by options of the allowed lengths (the error names the trajectory and the bounds)."""
    max_length = min_length + num_lengths - 1
    short = (lengths < min_length).nonzero().flatten().tolist()
    if short:
        raise ValueError(
            f"trajectory row(s) {short} have {lengths[short].tolist()} steps, fewer than the minimum "
            f"option length {min_length}: lower model.option_length[0] or drop short trajectories"
        )
    reachable = torch.zeros(int(lengths.max()) + 1, dtype=torch.bool)
    reachable[0] = True
    for t in range(1, reachable.numel()):
        lo, hi = max(0, t - max_length), t - min_length
        reachable[t] = hi >= 0 and bool(reachable[lo : hi + 1].any())
    bad = (~reachable[lengths.cpu()]).nonzero().flatten().tolist()
    if bad:
        raise ValueError(
            f"trajectory row(s) {bad} ({lengths[bad].tolist()} steps) cannot be split into options of "
            f"{min_length}..{max_length} steps: widen model.option_length (max >= 2 * min - 1 tiles any length)"
        )


def kept_events(events: torch.Tensor, lengths: torch.Tensor, min_length: int) -> torch.Tensor:
    """The events ``[B, T]`` that can each start an option: at least ``min_length`` steps after
    the row's start and before its end, and after the previous event (kept or not). So kept events
    are ``min_length`` apart and cut a row into pieces of ``min_length`` steps or more."""
    B, T = events.shape
    steps = torch.arange(T, device=events.device)
    valid = steps < lengths.view(-1, 1)
    events = events.bool() & valid
    at = torch.where(events, steps, -min_length)  # a missing previous event is far enough away
    previous = torch.cat([at.new_full((B, 1), -min_length), at[:, :-1].cummax(1).values], 1)
    return events & (steps >= min_length) & (steps <= lengths.view(-1, 1) - min_length) & (steps - previous >= min_length)


def event_barrier(events: torch.Tensor, lengths: torch.Tensor, min_length: int, num_lengths: int) -> torch.Tensor:
    """``[B, T, num_lengths]``: :data:`NEG` for each candidate option that a kept event
    (:func:`kept_events`) falls strictly inside, 0 elsewhere. Added to the scores, it makes every
    kept event an option start and leaves the rest of the segmentation to the evidence. Every row
    stays tileable when ``max >= 2 * min - 1`` (each piece between events is ``min`` steps or more)."""
    max_length = min_length + num_lengths - 1
    if max_length < 2 * min_length - 1:
        raise ValueError(f"command events need options of {min_length}..{2 * min_length - 1} steps at least "
                         f"(max >= 2 * min - 1), got {min_length}..{max_length}: widen model.option_length "
                         "or set model.command_events=false")
    B, T = events.shape
    count = kept_events(events, lengths, min_length).long().cumsum(1)  # kept events at or before each step
    ends = (torch.arange(T, device=events.device).view(-1, 1)
            + segment_lengths(min_length, num_lengths, events.device) - 1).clamp(max=T - 1)
    inside = count.gather(1, ends.view(1, -1).expand(B, -1)).view(B, T, num_lengths) - count.unsqueeze(-1)
    return torch.where(inside > 0, NEG, 0.0)


def log_partition(scores: torch.Tensor, lengths: torch.Tensor, min_length: int) -> torch.Tensor:
    """log Σ_segmentations exp(Σ_segments score), per trajectory ``[B]`` (differentiable).

    Args:
        scores: ``[B, T, num_lengths]``; ``scores[b, i, l]`` scores the option covering steps
            ``i .. i + min_length + l - 1`` (candidates past the end of a row are ignored).
        lengths: ``[B]`` valid steps per row.
        min_length: the shortest option.
    """
    alpha, _ = _recursion(scores, lengths, min_length, use_max=False)
    return alpha.gather(1, lengths.view(-1, 1)).squeeze(1)


def segment_marginals(scores: torch.Tensor, lengths: torch.Tensor, min_length: int) -> torch.Tensor:
    """Posterior probability ``[B, T, num_lengths]`` of every candidate segment (∂ log Z / ∂ scores)."""
    with torch.enable_grad():
        leaf = scores.detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(log_partition(leaf, lengths, min_length).sum(), leaf)
    return grad


def viterbi(scores: torch.Tensor, lengths: torch.Tensor, min_length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The best segmentation of each row: ``(starts [B, T] bool, option_length [B, T] long)``,
    with ``option_length`` the length of the option starting at each start (0 elsewhere)."""
    with torch.no_grad():
        _, pointers = _recursion(scores.detach(), lengths, min_length, use_max=True)
    B, T = scores.shape[:2]
    starts = torch.zeros(B, T, dtype=torch.bool, device=scores.device)
    option_length = torch.zeros(B, T, dtype=torch.long, device=scores.device)
    rows = torch.arange(B, device=scores.device)
    t = lengths.clone()
    while bool((t > 0).any()):
        active = t > 0
        length = min_length + pointers[rows, t]
        start = (t - length).clamp_min(0)
        starts[rows[active], start[active]] = True
        option_length[rows[active], start[active]] = length[active]
        t = torch.where(active, start, t)
    return starts, option_length


def first_bad_step(scores: torch.Tensor, lengths: torch.Tensor, min_length: int) -> str:
    """Where the forward recursion first breaks: the row and step whose prefix weight is NaN or
    unreachable, and how many candidate scores of that row are not finite (for error messages)."""
    with torch.no_grad():
        alpha, _ = _recursion(scores.detach(), lengths, min_length, use_max=False)
    for row in range(alpha.shape[0]):
        n = int(lengths[row])
        bad = (~torch.isfinite(alpha[row, : n + 1])) | (alpha[row, : n + 1] < NEG / 2)
        bad[1:min_length] = False  # steps no option can end at are unreachable by construction
        if bool(bad.any()):
            step = int(bad.nonzero()[0])
            broken = int((~torch.isfinite(scores[row, :n])).sum())
            return (f"the option DP of row {row} ({n} steps) breaks at step {step} "
                    f"({broken} non-finite candidate scores in that row)")
    return "log Z is not finite but no step of the recursion is (a non-finite score past a row's end?)"
