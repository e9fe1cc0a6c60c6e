"""Schedule hooks that move primitive types between skills: splitting a dead type off the heaviest
one, merging the options q cuts in two into a dead type, and cutting the options that hold two
motions (the last two tested against the probe's log Z)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from tvirl.modules.primitives import basis_weights
from tvirl.modules.semi_markov import log_partition, viterbi


def probe_options(posterior, probe: Sequence[TensorDictBase]) -> tuple[float, torch.Tensor, list[list[tuple[int, torch.Tensor]]]]:
    """q's MAP segmentation of a fixed ``probe``, for the type moves: the probe's log Z, the MAP
    options per primitive type ``[K]`` and, per trajectory, its options in time order as (type,
    action segment ``[L, D]``). Evaluation mode, no gradient; the module's mode is restored."""
    decoder = posterior.decoder
    counts = torch.zeros(decoder.num_primitives)
    options: list[list[tuple[int, torch.Tensor]]] = []
    log_z = 0.0
    training = posterior.training
    posterior.eval()
    try:
        with torch.no_grad():
            for batch in probe:
                parts = posterior.segment_scores(batch, sample=False)
                log_z += float(log_partition(parts["score"], parts["rows"], posterior.min_length).sum())
                # q's MAP options and their types, from the same scores (what q's forward writes)
                starts, lengths = viterbi(parts["score"], parts["rows"], posterior.min_length)
                chosen = (lengths - posterior.min_length).clamp_min(0).unsqueeze(-1)
                kinds = decoder.types(parts, chosen).squeeze(-1).cpu()
                starts, lengths = starts.cpu(), lengths.cpu()
                actions = batch.get(posterior.action_key)
                for row in range(starts.shape[0]):
                    at = starts[row].nonzero().flatten().tolist()
                    options.append([(int(kinds[row, i]), actions[row, i : i + int(lengths[row, i])]) for i in at])
                    counts += torch.bincount(kinds[row, at], minlength=decoder.num_primitives)
    finally:
        posterior.train(training)
    return log_z, counts, options


class TypeSplitting:
    """A schedule hook against dead primitive types: from joint epoch ``first`` until ``last``
    (exclusive), every type whose share of the options has fallen below ``threshold`` / K takes half
    of the heaviest type (:meth:`~tvirl.modules.PrimitiveMixture.split_type`: the two divide its span's
    directions), the heaviest recomputed after each split. A mixture fitted by gradient otherwise keeps
    one broad type for several skills (the gripper moves, ``hold`` and ``sweep`` on the synthetic
    benchmark) while the rest die (docs/method.md).

    Each type is refilled at most ``max_refills`` times (the decoder's ``refills`` count, kept in its
    checkpoint): a half that dies again says its source holds one skill, and refilling it every epoch
    would halve the source's prior every epoch.

    The share is ``usage()`` (per type, e.g. MAP option counts from
    :meth:`~tvirl.modules.SegmentalPosterior.type_counts` on a fixed probe of the training data), or
    the prior softmax(type_logits) without it. The prior lags the usage: a type no option has drawn
    for epochs can keep a prior of 0.02–0.03 at K = 8, at the old threshold's edge (docs/method.md).
    The perturbation is drawn from a generator seeded by the epoch and the type, and the probe is
    the same on every rank, so data-parallel ranks make the same splits. ``optimizer`` (set by whoever
    builds the trainer) lets the new half take the source's Adam moments."""

    def __init__(self, decoder, first: int, last: int, threshold: float = 0.25, noise: float = 0.1,
                 usage: Callable[[], torch.Tensor] | None = None, max_refills: int = 1) -> None:
        self.decoder, self.first, self.last = decoder, int(first), int(last)
        self.threshold, self.noise, self.usage = float(threshold), float(noise), usage
        self.max_refills = int(max_refills)
        self.optimizer: torch.optim.Optimizer | None = None
        self.splits: list[tuple[int, int, int]] = []  # (epoch, source, target), for the logs

    def shares(self) -> torch.Tensor:
        """Each type's share of the options ``[K]`` (the usage, or the prior)."""
        if self.usage is None:
            return torch.softmax(self.decoder.type_logits.detach(), 0).cpu()
        counts = self.usage().detach().cpu().double()
        return counts / counts.sum().clamp_min(1.0)

    def __call__(self, epoch: int) -> None:
        if not self.first <= epoch < self.last:
            return
        share = self.shares()
        dead = (share < self.threshold / share.numel()) & (self.decoder.refills.cpu() < self.max_refills)
        for target in dead.nonzero().flatten().tolist():
            source = int(share.argmax())
            generator = torch.Generator().manual_seed(epoch * share.numel() + target)
            self.decoder.split_type(source, target, self.noise, generator, self.optimizer)
            self.splits.append((epoch, source, target))
            gauge = "prior" if self.usage is None else "share of the options"
            tqdm.write(f"type splitting: epoch {epoch}, type {target} ({gauge} {float(share[target]):.3f}) "
                       f"takes half of type {source}")  # above the progress bar, not through it
            if self.usage is None:
                share = self.shares()
            else:  # the halves share the source's options until the next probe
                share[source] = share[target] = share[source] / 2


class TypeMove:
    """A move between primitive types tested on a fixed ``probe`` of the training data, as in
    split-and-merge EM: in joint epochs [``first``, ``last``), about ``calls`` times over the window
    (every epoch of a short one; on a small dataset, with hundreds of epochs, every few), q's MAP
    segmentation of the probe proposes, per source type, segments that a dead type (share of the
    options below ``threshold`` / K, refilled fewer than ``max_refills`` times) is fitted to
    (:meth:`_propose`). The move is kept only if the probe's log Z rises and q's MAP options then
    draw the new type (its share at least the dead rule's); otherwise the decoder is restored. (Log
    Z alone also rises for a type that only adds a little mass to segmentations q does not choose,
    and the same proposal would then take every dead type in turn.) One move is kept per call at
    most; the types with most proposed segments are tried first (dead ones never), ``max_tries`` of
    them at most. ``optimizer`` (set by whoever builds the trainer) gives every type an accepted move
    fitted the source type's Adam moments. Subclasses say what is proposed (:meth:`_evaluate`) and how it is fitted."""

    def __init__(self, posterior, probe: Sequence[TensorDictBase], first: int, last: int,
                 threshold: float = 0.25, max_refills: int = 1, max_tries: int = 3, calls: int = 10) -> None:
        self.posterior, self.probe = posterior, list(probe)
        self.max_tries = int(max_tries)
        self.first, self.last = int(first), int(last)
        self.stride = max(1, round((self.last - self.first) / max(int(calls), 1)))  # ~``calls`` probes per window
        self.threshold, self.max_refills = float(threshold), int(max_refills)
        self.optimizer: torch.optim.Optimizer | None = None
        # (epoch, source, target, probe log Z before, after, kept), for the logs
        self.moves: list[tuple[int, int, int, float, float, bool]] = []
        self.spare: list[int] = []  # the dead types after the call's target, least used first
        self._fitted: list[int] = []  # the dead types the last proposal fitted (they take the source's Adam moments)

    def _evaluate(self) -> tuple[float, torch.Tensor, dict[int, list[torch.Tensor]]]:
        """The probe's log Z, its MAP options per type ``[K]`` and, per source type, its proposed segments."""
        raise NotImplementedError

    def _propose(self, source: int, target: int, segments: list[torch.Tensor]) -> str:
        """Fit the decoder's types to type ``source``'s proposed ``segments``; returns the log line."""
        raise NotImplementedError

    def __call__(self, epoch: int) -> None:
        if not self.first <= epoch < self.last or (epoch - self.first) % self.stride:
            return
        decoder = self.posterior.decoder
        before, counts, proposals = self._evaluate()
        share = counts / counts.sum().clamp_min(1.0)
        dead = (share < self.threshold / share.numel()) & (decoder.refills.cpu() < self.max_refills)
        if not dead.any() or not proposals:
            return
        spare = [int(k) for k in torch.where(dead, share, 2.0).argsort()[: int(dead.sum())]]  # least used first
        target = spare[0]
        self.spare = spare[1:]  # further dead types a proposal may use (the cut move's heads)
        # the types with most proposed segments first, enough of them to fit a span of the parameters' rank
        sources = [kind for kind in sorted(proposals, key=lambda kind: -len(proposals[kind]))
                   if len(proposals[kind]) > decoder.parameter_dim and not dead[kind]][: self.max_tries]
        saved = {name: value.clone() for name, value in decoder.state_dict().items()}
        for source in sources:
            proposal = self._propose(source, target, proposals[source])
            after, drawn, _ = self._evaluate()
            # kept if the data's likelihood rises and q's segmentation uses the new type (alive by the dead rule)
            kept = after > before and float(drawn[target]) >= self.threshold / drawn.numel() * float(drawn.sum())
            if kept:
                for fitted in self._fitted:
                    decoder.copy_moments(source, fitted, self.optimizer)
            else:
                decoder.load_state_dict(saved)
            self.moves.append((epoch, source, target, before, after, kept))
            tqdm.write(f"{proposal} (epoch {epoch}): probe log Z {before:.1f} -> {after:.1f}, {'kept' if kept else 'undone'}")
            if kept:
                return


class TypeMerging(TypeMove):
    """A schedule hook against skills cut in two (a merge move): the proposals are the joined
    segments of two consecutive MAP options of one type that together fit an option's length;
    :meth:`~tvirl.modules.PrimitiveMixture.fit_type` makes a dead type their Gaussian, kept on
    :class:`TypeMove`'s test. A type learns its span only from the options it already draws, so
    without the move the motions every type cuts in two stay cut (docs/method.md)."""

    def _evaluate(self) -> tuple[float, torch.Tensor, dict[int, list[torch.Tensor]]]:
        """The probe's log Z, its MAP options per type ``[K]`` and, per type, the joined action
        segments of its consecutive pairs of options."""
        log_z, counts, options = probe_options(self.posterior, self.probe)
        pairs: dict[int, list[torch.Tensor]] = {}
        for row in options:
            for (kind, first), (other, second) in zip(row, row[1:]):
                if kind == other and first.shape[0] + second.shape[0] <= self.posterior.decoder.horizon:
                    pairs.setdefault(kind, []).append(torch.cat([first, second]))
        return log_z, counts, pairs

    def _propose(self, source: int, target: int, segments: list[torch.Tensor]) -> str:
        """Fit type ``target`` to the joined ``segments`` of type ``source``'s pairs; returns the log line."""
        self.posterior.decoder.fit_type(target, segments, source)
        self._fitted = [target]
        return f"type merging: {len(segments)} pairs of type {source} options joined into type {target}"


def rest_points(segment: torch.Tensor, min_length: int, max_length: int) -> list[int]:
    """The steps ``c`` (``min_length <= c <= L - min_length``) of the ``[L, D]`` action ``segment``
    (in each dim's units) where it pauses: the energy |a|² over steps c−1 and c is below half of
    sin²(π · min / max) times the segment's peak. One smooth motion (a speed profile like sin(π t))
    spanning an option of at most ``max_length`` steps has at least sin²(π · min / max) of its peak
    at every such step, so it has no pause; a still phase before a motion has one where it ends.
    The bound follows from the option lengths, which the recipe derives from the data."""
    energy = segment.pow(2).sum(-1)
    pause = torch.cat([energy[:1], (energy[1:] + energy[:-1]) / 2])  # the steps c−1 and c
    bound = 0.5 * math.sin(math.pi * min_length / max_length) ** 2 * float(energy.max())
    return [c for c in range(min_length, segment.shape[0] - min_length + 1) if float(pause[c]) < bound]


def best_cut(segment: torch.Tensor, basis: torch.Tensor, min_length: int, candidates: Sequence[int] | None = None) -> int:
    """The step ``c`` among ``candidates`` (default: every ``min_length <= c <= L - min_length``)
    that best cuts the ``[L, D]`` action ``segment`` in two: the least total squared residual of
    each piece fitted on its own in the phase basis at its length (``basis [nL, horizon,
    num_basis]``, per length from ``min_length``), as a type would draw it."""
    length = segment.shape[0]

    def residual(piece: torch.Tensor) -> torch.Tensor:
        design = basis[piece.shape[0] - min_length, : piece.shape[0]]
        piece = piece.to(design)
        return (piece - design @ basis_weights(design, piece)).pow(2).sum()

    cuts = list(range(min_length, length - min_length + 1) if candidates is None else candidates)
    costs = torch.stack([residual(segment[:c]) + residual(segment[c:]) for c in cuts])
    return cuts[int(costs.argmin())]


class TypeCutting(TypeMove):
    """A schedule hook against two skills drawn as one option (a cut move, the merge move's inverse):
    on the same probe and schedule as :class:`TypeMerging`, the type with most MAP options long
    enough to hold two (``2 · min`` steps or more) and pausing inside (:func:`rest_points`) has each
    of them cut at the pause where two pieces fit it best (:func:`best_cut`); dead types are fitted
    to the tails and the heads (:meth:`~tvirl.modules.PrimitiveMixture.fit_type`; the source type
    itself to the heads where only one type is dead), kept on :class:`TypeMove`'s test. Gradient
    training cannot make this cut by itself: no type learns a motion that starts where no MAP option has started yet
    (the retreat after a still release on PickPlaceCan, docs/method.md). ``rounds``: the refinements
    of the cuts under the fitted pair of types (:meth:`_best_cuts`)."""

    rounds = 2

    def _evaluate(self) -> tuple[float, torch.Tensor, dict[int, list[torch.Tensor]]]:
        """The probe's log Z, its MAP options per type ``[K]`` and, per type, its options long enough
        to cut that pause inside. (Without the pause, the probe's log Z also rose for cuts of one
        motion in two: Lift's `lift` and `grasp`, docs/method.md.)"""
        log_z, counts, options = probe_options(self.posterior, self.probe)
        long: dict[int, list[torch.Tensor]] = {}
        unit, low = self.posterior.decoder.unit, self.posterior.min_length
        for row in options:
            for kind, segment in row:
                if segment.shape[0] >= 2 * low and rest_points(segment / unit, low, self.posterior.decoder.horizon):
                    long.setdefault(kind, []).append(segment)
        return log_z, counts, long

    def _propose(self, source: int, target: int, segments: list[torch.Tensor]) -> str:
        """Cut each of ``segments`` (type ``source``'s long options), fit ``target`` to the tails and
        a second dead type to the heads (``source`` itself where there is none, which then no longer
        draws its other options), then move each cut to where the two fitted types score it best and
        refit (``rounds`` times: hard EM over one cut per option); returns the log line."""
        decoder = self.posterior.decoder
        heads = self.spare[0] if self.spare else source
        low = decoder.min_length
        cuts = [best_cut(segment / decoder.unit, decoder.basis, low, rest_points(segment / decoder.unit, low, decoder.horizon))
                for segment in segments]
        for round_ in range(self.rounds + 1):
            if round_:
                cuts = self._best_cuts(segments, heads, target)
            decoder.fit_type(heads, [segment[:c] for segment, c in zip(segments, cuts)], source)
            decoder.fit_type(target, [segment[c:] for segment, c in zip(segments, cuts)], source)
        decoder.refills[heads] -= self.rounds + (heads == source)  # refitted, not refilled again
        self._fitted = [target] + ([heads] if heads != source else [])
        decoder.refills[target] -= self.rounds
        return (f"type cutting: {len(segments)} type {source} options cut (median head "
                f"{sorted(cuts)[len(cuts) // 2]} steps), the heads to type {heads}, the tails to type {target}")

    def _best_cuts(self, segments: list[torch.Tensor], heads: int, target: int) -> list[int]:
        """Each segment's cut that maximises log p(head, type ``heads``) + log p(tail, type ``target``)
        under the decoder (its types fitted state-independently, so the start state is immaterial)."""
        decoder, low = self.posterior.decoder, self.posterior.decoder.min_length
        horizon, dim = decoder.horizon, segments[0].shape[-1]
        padded = torch.zeros(len(segments), 2 * horizon, dim, dtype=segments[0].dtype, device=segments[0].device)
        for n, segment in enumerate(segments):
            padded[n, : segment.shape[0]] = segment
        windows = padded.unfold(1, horizon, 1)[:, :horizon].transpose(-1, -2)  # [N, horizon, horizon, D]
        training = decoder.training
        decoder.eval()
        try:
            with torch.no_grad():
                parts = decoder.segment_evidence(windows, padded.new_zeros(len(segments), horizon, dim))
        finally:
            decoder.train(training)
        joint = parts["evidence"].unsqueeze(-1) + parts["type_log_posterior"]  # [N, start, length index, K]
        cuts = []
        for n, segment in enumerate(segments):
            length = segment.shape[0]
            at = torch.arange(low, length - low + 1, device=joint.device)
            score = joint[n, 0, at - low, heads] + joint[n, at, length - at - low, target]
            cuts.append(int(at[int(score.argmax())]))
        return cuts
