"""Segmentation metrics against ground truth: boundary precision/recall/F1 and NMI/ARI.

Boundaries are step indices where a segment starts. The trajectory start (step 0) is a
segment start for every method and every ground truth, so it is never counted. A predicted
boundary is a true positive when it is matched one-to-one to a true boundary at most
``tolerance`` steps away. The matching is a maximum-cardinality assignment (Hungarian
algorithm, ``scipy.optimize.linear_sum_assignment``), with ties broken by the smallest total
distance. Greedy nearest-first matching can miss matches: for pred [5, 8], true [3, 6] and
tolerance 2 it pairs 5-6 first and leaves 8 and 3 unmatched; the assignment finds 5-3, 8-6.

Empty cases follow F1 = 2 TP / (2 TP + FP + FN) with 0 / 0 read as 1: no predictions and no
true boundaries is a perfect score; precision is 1 when nothing was predicted, recall 1
when there was nothing to find. Over many trajectories the scores are micro-averaged
(TP, FP and FN summed before the ratios), so long trajectories weigh more than short ones.

Clustering: per-step labels (the cluster id of the option active at each step, e.g. from
:func:`cluster_options` on the options' z) against the true skill ids, scored with
scikit-learn's normalized mutual information (arithmetic normalisation) and adjusted Rand
index, both invariant to relabelling.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

__all__ = [
    "BoundaryScores",
    "ClusterScores",
    "aggregate_boundary_scores",
    "boundaries_by_transition",
    "boundaries_from_flags",
    "boundaries_from_labels",
    "boundary_scores",
    "boundary_scores_many",
    "cluster_options",
    "cluster_segments",
    "cluster_scores",
    "labels_from_boundaries",
    "segments_from_boundaries",
]


def _ratio(num: int, den: int) -> float:
    return 1.0 if den == 0 else num / den


@dataclass(frozen=True)
class BoundaryScores:
    """Counts of matched (TP), spurious (FP) and missed (FN) boundaries, and their ratios."""

    tp: int
    fp: int
    fn: int

    @property
    def precision(self) -> float:
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> float:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def f1(self) -> float:
        return _ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn)

    def as_dict(self) -> dict[str, float]:
        return {
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
        }


@dataclass(frozen=True)
class ClusterScores:
    nmi: float
    ari: float

    def as_dict(self) -> dict[str, float]:
        return {"nmi": self.nmi, "ari": self.ari}


def _clean_boundaries(boundaries, what: str, length: int | None) -> np.ndarray:
    """Sorted unique interior boundaries; step 0 dropped; out-of-range steps are errors."""
    b = np.asarray(boundaries if boundaries is not None else [], dtype=np.float64).ravel()
    if b.size and not np.all(np.isfinite(b) & (b == np.round(b))):
        raise ValueError(f"{what} boundaries must be integer step indices; got {b.tolist()}")
    b = np.unique(b.astype(np.int64))
    if b.size and b[0] < 0:
        raise ValueError(f"{what} boundaries must be >= 0; got {b[0]}")
    if length is not None and b.size and b[-1] >= length:
        raise ValueError(f"{what} boundary {b[-1]} is outside a trajectory of {length} steps")
    return b[b > 0]


def boundary_scores(
    pred_boundaries, true_boundaries, tolerance: int = 2, length: int | None = None
) -> BoundaryScores:
    """Precision/recall/F1 of predicted against true segment starts of one trajectory.

    ``length`` (the trajectory's number of steps), when given, makes boundaries outside
    [0, length) an error.
    """
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0; got {tolerance}")
    pred = _clean_boundaries(pred_boundaries, "predicted", length)
    true = _clean_boundaries(true_boundaries, "true", length)
    pred_hit, _ = _match(pred, true, tolerance)
    tp = int(pred_hit.sum())
    return BoundaryScores(tp=tp, fp=int(pred.size) - tp, fn=int(true.size) - tp)


def _match(pred: np.ndarray, true: np.ndarray, tolerance: int) -> tuple[np.ndarray, np.ndarray]:
    """Which predicted and which true boundaries the one-to-one assignment matches (module doc)."""
    pred_hit, true_hit = np.zeros(pred.size, dtype=bool), np.zeros(true.size, dtype=bool)
    if pred.size and true.size:
        dist = np.abs(pred[:, None] - true[None, :])
        allowed = dist <= tolerance
        # any unmatched-allowed pair costs more than all allowed distances together
        big = float(tolerance * min(pred.size, true.size) + 1)
        rows, cols = linear_sum_assignment(np.where(allowed, dist, big))
        keep = allowed[rows, cols]
        pred_hit[rows[keep]], true_hit[cols[keep]] = True, True
    return pred_hit, true_hit


def aggregate_boundary_scores(scores: Sequence[BoundaryScores]) -> BoundaryScores:
    """Micro-average: the sums of TP, FP and FN over trajectories."""
    return BoundaryScores(
        tp=sum(s.tp for s in scores), fp=sum(s.fp for s in scores), fn=sum(s.fn for s in scores)
    )


def boundary_scores_many(
    pred_boundaries: Sequence,
    true_boundaries: Sequence,
    tolerance: int = 2,
    lengths: Sequence[int] | None = None,
) -> BoundaryScores:
    """Micro-averaged scores over trajectories (one boundary list per trajectory)."""
    if len(pred_boundaries) != len(true_boundaries):
        raise ValueError(
            f"{len(pred_boundaries)} predicted but {len(true_boundaries)} true boundary lists"
        )
    lengths = [None] * len(pred_boundaries) if lengths is None else list(lengths)
    return aggregate_boundary_scores(
        [
            boundary_scores(p, t, tolerance, n)
            for p, t, n in zip(pred_boundaries, true_boundaries, lengths)
        ]
    )


def boundary_offsets(pred_boundaries: Sequence, true_boundaries: Sequence) -> np.ndarray:
    """Signed offset (predicted − true) of the nearest predicted boundary to every true one, over
    all trajectories; trajectories without predicted boundaries add nothing. A systematic
    offset (e.g. starts placed a few steps late) shows here, while F1 at ±tolerance only drops."""
    if len(pred_boundaries) != len(true_boundaries):
        raise ValueError(f"{len(pred_boundaries)} predicted but {len(true_boundaries)} true boundary lists")
    offsets = []
    for pred, true in zip(pred_boundaries, true_boundaries):
        pred, true = np.asarray(pred, dtype=int), np.asarray(true, dtype=int)
        if pred.size and true.size:
            nearest = np.abs(pred[None, :] - true[:, None]).argmin(1)
            offsets.append(pred[nearest] - true)
    return np.concatenate(offsets) if offsets else np.zeros(0, dtype=int)


def boundaries_by_transition(
    pred_boundaries: Sequence,
    true_boundaries: Sequence,
    true_ids: Sequence,
    tolerance: int = 2,
    names: Sequence[str] | None = None,
) -> dict:
    """Where the boundary errors are, by skill: for every true transition ``"a -> b"`` (skill names
    from ``names``, else ids) how many there are, the share found within ``tolerance`` (matched as
    in :func:`boundary_scores`) and the median signed offset of the nearest predicted start; and
    the false starts (predicted, unmatched) counted by the true skill they fall in. A phase that one
    option draws with its neighbour shows as a transition never found, one that options cut in two
    as false starts in it. ``true_ids``: per trajectory, the skill id of every step."""
    if not len(pred_boundaries) == len(true_boundaries) == len(true_ids):
        raise ValueError(f"{len(pred_boundaries)} predicted, {len(true_boundaries)} true boundary lists and "
                         f"{len(true_ids)} skill-id sequences: expected one of each per trajectory")
    name = (lambda k: str(names[k])) if names is not None else str  # noqa: E731
    counts: dict[str, int] = {}
    found: dict[str, int] = {}
    offsets: dict[str, list[int]] = {}
    false_starts: dict[str, int] = {}
    for pred, true, ids in zip(pred_boundaries, true_boundaries, true_ids):
        ids = np.asarray(ids, dtype=int)
        pred, true = _clean_boundaries(pred, "predicted", ids.size), _clean_boundaries(true, "true", ids.size)
        pred_hit, true_hit = _match(pred, true, tolerance)
        for t, hit in zip(true, true_hit):
            key = f"{name(ids[t - 1])} -> {name(ids[t])}"
            counts[key] = counts.get(key, 0) + 1
            found[key] = found.get(key, 0) + int(hit)
            if pred.size:
                offsets.setdefault(key, []).append(int(pred[np.abs(pred - t).argmin()] - t))
        for p in pred[~pred_hit]:
            false_starts[name(ids[p])] = false_starts.get(name(ids[p]), 0) + 1
    transitions = {key: {"count": n, "found": found[key] / n,
                         "median_offset": float(np.median(offsets[key])) if key in offsets else None}
                   for key, n in counts.items()}
    return {"tolerance": tolerance, "transitions": transitions, "false_starts": false_starts}


def segments_from_boundaries(boundaries, length: int) -> list[tuple[int, int]]:
    """Half-open spans [start, end) of the segments that the boundaries cut [0, length) into."""
    b = _clean_boundaries(boundaries, "segment", length)
    edges = np.concatenate([[0], b, [length]]).astype(int)
    return [(int(s), int(e)) for s, e in zip(edges[:-1], edges[1:])]


def labels_from_boundaries(boundaries, length: int, segment_labels=None) -> np.ndarray:
    """Per-step labels [length]: the segment index, or ``segment_labels[k]`` for segment k."""
    b = _clean_boundaries(boundaries, "segment", length)
    index = np.searchsorted(b, np.arange(length), side="right")
    if segment_labels is None:
        return index
    segment_labels = np.asarray(segment_labels)
    if segment_labels.shape[0] != b.size + 1:
        raise ValueError(
            f"{b.size + 1} segments but {segment_labels.shape[0]} segment labels were given"
        )
    return segment_labels[index]


def boundaries_from_labels(labels) -> np.ndarray:
    """Steps where a per-step label sequence changes value (the starts of its runs but 0)."""
    labels = np.asarray(labels)
    return (np.flatnonzero(labels[1:] != labels[:-1]) + 1).astype(np.int64)


def boundaries_from_flags(flags) -> np.ndarray:
    """Steps flagged as segment starts (e.g. the ("skill", "boundary") column), step 0 dropped."""
    idx = np.flatnonzero(np.asarray(flags, dtype=bool)).astype(np.int64)
    return idx[idx > 0]


def cluster_options(z_per_segment: np.ndarray, n_clusters: int, seed: int = 0) -> np.ndarray:
    """KMeans cluster ids [N] of option latents z [N, Dz] (one row per segment)."""
    z = np.asarray(z_per_segment, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"z_per_segment has shape {z.shape}; expected [N segments, Dz]")
    if not 1 <= n_clusters <= z.shape[0]:
        raise ValueError(
            f"n_clusters must be in [1, {z.shape[0]}] (the number of segments); got {n_clusters}"
        )
    return KMeans(n_clusters=n_clusters, n_init=10, random_state=seed).fit_predict(z)


def cluster_segments(
    boundaries: Sequence,
    segment_codes: Sequence[np.ndarray],
    lengths: Sequence[int],
    n_clusters: int,
    seed: int = 0,
) -> list[np.ndarray]:
    """Per-step cluster labels of many trajectories from their segments' codes.

    All segments of all trajectories are clustered together (so a skill gets the same label
    wherever it occurs); each step then carries its segment's cluster id.
    """
    if not len(boundaries) == len(segment_codes) == len(lengths):
        raise ValueError(
            f"{len(boundaries)} boundary lists, {len(segment_codes)} code arrays and "
            f"{len(lengths)} lengths; expected one of each per trajectory"
        )
    counts = [np.asarray(c).shape[0] for c in segment_codes]
    ids = cluster_options(np.concatenate(segment_codes), n_clusters, seed)
    splits = np.split(ids, np.cumsum(counts)[:-1])
    return [labels_from_boundaries(b, n, c) for b, n, c in zip(boundaries, lengths, splits)]


def cluster_scores(pred_labels, true_labels) -> ClusterScores:
    """NMI and ARI of per-step predicted against true labels.

    Each argument is one label array or a list of per-trajectory arrays (concatenated).
    """

    def flat(x) -> np.ndarray:
        if isinstance(x, (list, tuple)):
            x = np.concatenate([np.asarray(a).ravel() for a in x]) if len(x) else np.array([])
        return np.asarray(x).ravel()

    pred, true = flat(pred_labels), flat(true_labels)
    if pred.shape != true.shape:
        raise ValueError(
            f"{pred.size} predicted labels but {true.size} true labels; they must match"
        )
    if pred.size == 0:
        raise ValueError("cluster_scores needs at least one labelled step")
    return ClusterScores(
        nmi=float(normalized_mutual_info_score(true, pred)),
        ari=float(adjusted_rand_score(true, pred)),
    )
