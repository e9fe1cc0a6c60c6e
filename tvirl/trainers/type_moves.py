"""Schedule hooks that move primitive types between skills: splitting a dead type off the heaviest
one, and merging the options q cuts in two into a dead type (tested against the probe's log Z)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from tvirl.modules.semi_markov import log_partition, viterbi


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


class TypeMerging:
    """A schedule hook against skills cut in two (a merge move, as in split-and-merge EM): in joint
    epochs [``first``, ``last``), on a fixed ``probe`` of the training data, q's MAP segmentation is
    searched for two consecutive options of one type that together fit an option's length. The
    type with most such pairs gives its joined segments to a dead type (share of the options below
    ``threshold`` / K, refilled fewer than ``max_refills`` times), which
    :meth:`~tvirl.modules.PrimitiveMixture.fit_type` makes their Gaussian. The move is kept only if
    the probe's log Z rises and q's MAP options then draw the new type (its share at least the dead
    rule's); otherwise the decoder is restored. (Log Z alone also rises for a type that only adds
    a little mass to segmentations q does not choose, and the same pairs would then take every dead
    type in turn.) A type learns its span only from the options it already draws, so without the
    move the motions every type cuts in two stay cut (docs/method.md).

    It runs about ``calls`` times over its window (every epoch of a short one; on a small dataset,
    with hundreds of epochs, every few), and keeps one move per call at most; the types with most
    pairs are tried first, ``max_tries`` of them at most. ``optimizer`` (set by whoever builds the
    trainer) gives an accepted type the source type's Adam moments."""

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

    def _evaluate(self) -> tuple[float, torch.Tensor, dict[int, list[torch.Tensor]]]:
        """The probe's log Z, its MAP options per type ``[K]`` and, per type, the joined action
        segments of its consecutive pairs of options."""
        posterior, decoder = self.posterior, self.posterior.decoder
        counts = torch.zeros(decoder.num_primitives)
        pairs: dict[int, list[torch.Tensor]] = {}
        log_z = 0.0
        training = posterior.training
        posterior.eval()
        try:
            with torch.no_grad():
                for batch in self.probe:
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
                        for i, j in zip(at, at[1:]):
                            kind, joined = int(kinds[row, i]), int(lengths[row, i] + lengths[row, j])
                            if kind == int(kinds[row, j]) and joined <= decoder.horizon:
                                pairs.setdefault(kind, []).append(actions[row, i : i + joined])
                        counts += torch.bincount(kinds[row, at], minlength=decoder.num_primitives)
        finally:
            posterior.train(training)
        return log_z, counts, pairs

    def __call__(self, epoch: int) -> None:
        if not self.first <= epoch < self.last or (epoch - self.first) % self.stride:
            return
        decoder = self.posterior.decoder
        before, counts, pairs = self._evaluate()
        share = counts / counts.sum().clamp_min(1.0)
        dead = (share < self.threshold / share.numel()) & (decoder.refills.cpu() < self.max_refills)
        if not dead.any() or not pairs:
            return
        target = int(torch.where(dead, share, 2.0).argmin())
        # the types with most pairs first, enough of them to fit a span of the parameters' rank
        sources = [kind for kind in sorted(pairs, key=lambda kind: -len(pairs[kind]))
                   if len(pairs[kind]) > decoder.parameter_dim][: self.max_tries]
        saved = {name: value.clone() for name, value in decoder.state_dict().items()}
        for source in sources:
            decoder.fit_type(target, pairs[source], source)
            after, drawn, _ = self._evaluate()
            # kept if the data's likelihood rises and q's segmentation uses the new type (alive by the dead rule)
            kept = after > before and float(drawn[target]) >= self.threshold / drawn.numel() * float(drawn.sum())
            if kept:
                decoder.copy_moments(source, target, self.optimizer)
            else:
                decoder.load_state_dict(saved)
            self.moves.append((epoch, source, target, before, after, kept))
            tqdm.write(f"type merging: epoch {epoch}, {len(pairs[source])} pairs of type {source} options joined into "
                       f"type {target}: probe log Z {before:.1f} -> {after:.1f}, {'kept' if kept else 'undone'}")
            if kept:
                return
