"""Hierarchical DMP: segment a trajectory at changepoints, fit one DMP per segment, chain them.

Segmentation (the TVI paper's H-DMP baseline segments at peaks of the acceleration norm
||Δ²s||): a per-step changepoint score is computed and its peaks are picked with
``scipy.signal.find_peaks`` under a minimum segment length (``distance``, also kept from
either end) and a minimum prominence. The score is built from two components, each
divided by a scale (in :class:`HierarchicalDMP`, learned in :meth:`~HierarchicalDMP.fit`
as the median over the training trajectories of the component's maximum), so that one
relative ``prominence`` serves every held-out trajectory and a trajectory without clear
changepoints is not forced to have some:

- acceleration ||s_{t+1} - 2 s_t + s_{t-1}||: peaks where the velocity changes abruptly,
  at the switch between primitives that do not stop in between;
- speed ||s_{t+1} - s_{t-1}|| / 2, whose minima mark where the motion comes to rest.
  Rest-to-rest primitives such as minimum-jerk reaches have *zero* acceleration at their
  ends and acceleration peaks at about 21% and 79% of each segment, so on such data the
  acceleration criterion lands inside segments and the speed minima on their ends.

Criteria: ``"acceleration"`` (the paper's), ``"speed_minima"`` (the negated speed) and
``"combined"`` (scaled acceleration minus scaled speed: a peak wherever the velocity jumps
or the motion stops), which suits data that mixes both kinds of switch.

Each segment's code (for clustering segments into skills) is its DMP's weights and its
displacement goal - start.

Chaining: segment k spans the states from its start b_k to the next start b_{k+1} inclusive
and its DMP encodes that segment's start state, start velocity, goal (= s_{b_{k+1}}) and
weights, as the paper's H-DMP encodes each segment's start and goal. Each segment is rolled
out from its encoded start (not from where the previous rollout ended), so reconstruction
errors do not accumulate across segments; the reconstruction may jump at a boundary by the
previous segment's error at its goal, which the DMP's goal attractor keeps small.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

from tvirl.baselines.base import Reconstruction, ReconstructionBaseline
from tvirl.baselines.dmp import DMP

__all__ = ["HierarchicalDMP", "changepoint_score", "find_changepoints", "score_components"]

Criterion = Literal["acceleration", "speed_minima", "combined"]
CRITERIA = ("acceleration", "speed_minima", "combined")


def score_components(trajectory: np.ndarray, smooth_sigma: float = 0.0) -> np.ndarray:
    """Acceleration and speed norms per step, [2, T] (central differences, ends copied).

    ``smooth_sigma`` > 0 first smooths the states in time with a Gaussian of that many
    steps, for noisy data (finite differences amplify noise).
    """
    y = np.asarray(trajectory, dtype=np.float64)
    if smooth_sigma > 0:
        y = gaussian_filter1d(y, smooth_sigma, axis=0, mode="nearest")
    out = np.zeros((2, y.shape[0]))
    out[0, 1:-1] = np.linalg.norm(y[2:] - 2.0 * y[1:-1] + y[:-2], axis=1)
    out[1, 1:-1] = np.linalg.norm(y[2:] - y[:-2], axis=1) / 2.0
    out[1, 0], out[1, -1] = out[1, 1], out[1, -2]  # the acceleration stays 0 at the ends
    return out


def changepoint_score(
    trajectory: np.ndarray,
    criterion: Criterion = "acceleration",
    smooth_sigma: float = 0.0,
    scales: tuple[float, float] | None = None,
) -> np.ndarray:
    """Per-step score [T] whose peaks are candidate segment starts (see the module docstring).

    ``scales`` (acceleration, speed) divide the components; by default each component's
    maximum over this trajectory.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}; got {criterion!r}")
    comps = score_components(trajectory, smooth_sigma)
    if scales is None:
        scales = tuple(comps.max(axis=1))
    acc, speed = (c / max(float(sc), 1e-12) for c, sc in zip(comps, scales))
    if criterion == "acceleration":
        return acc
    if criterion == "speed_minima":
        return -speed
    return acc - speed


def find_changepoints(
    trajectory: np.ndarray,
    criterion: Criterion = "acceleration",
    min_segment_length: int = 5,
    prominence: float | None = None,
    smooth_sigma: float = 0.0,
    scales: tuple[float, float] | None = None,
) -> np.ndarray:
    """Sorted interior segment starts: peaks of the score at least ``min_segment_length``
    steps apart and from either end, with at least ``prominence`` (in scaled score units)."""
    score = changepoint_score(trajectory, criterion, smooth_sigma, scales)
    length = score.shape[0]
    peaks, _ = find_peaks(score, distance=max(int(min_segment_length), 1), prominence=prominence)
    keep = (peaks >= min_segment_length) & (peaks <= length - 1 - min_segment_length)
    return peaks[keep].astype(np.int64)


class HierarchicalDMP(ReconstructionBaseline):
    """H-DMP: one DMP per segment between changepoints; ``boundaries`` are the changepoints.

    Args:
        dmp: the per-segment DMP (default: 15 basis functions, as for the flat DMP).
        criterion: changepoint score, "acceleration" (paper), "speed_minima" or "combined".
        min_segment_length: fewest steps between two changepoints (and from the ends); >= 2.
        prominence: minimum peak prominence of the score scaled as learned in fit().
        smooth_sigma: Gaussian smoothing (steps) of the states before scoring; 0 = none.
    """

    name = "hdmp"
    min_length = 3

    def __init__(
        self,
        dmp: DMP | None = None,
        criterion: Criterion = "acceleration",
        min_segment_length: int = 5,
        prominence: float = 0.1,
        smooth_sigma: float = 0.0,
    ) -> None:
        if min_segment_length < 2:
            raise ValueError(
                f"min_segment_length must be >= 2 (a DMP needs 3 states); got {min_segment_length}"
            )
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}; got {criterion!r}")
        self.dmp = dmp if dmp is not None else DMP()
        self.criterion: Criterion = criterion
        self.min_segment_length = int(min_segment_length)
        self.prominence = float(prominence)
        self.smooth_sigma = float(smooth_sigma)
        self.scales_: tuple[float, float] | None = None

    def fit(self, train_trajectories: Sequence[np.ndarray]) -> "HierarchicalDMP":
        """Learn the score scales: the medians over the training set of each component's max."""
        super().fit(train_trajectories)
        maxima = np.stack(
            [score_components(t, self.smooth_sigma).max(axis=1) for t in train_trajectories]
        )
        self.scales_ = tuple(float(m) for m in np.median(maxima, axis=0))
        return self

    def segment(self, trajectory: np.ndarray) -> np.ndarray:
        """The changepoints (interior segment starts) of one trajectory."""
        y = self._check_fitted(trajectory)
        return find_changepoints(
            y,
            self.criterion,
            self.min_segment_length,
            self.prominence,
            self.smooth_sigma,
            self.scales_,
        )

    def code_size(self, trajectory: np.ndarray) -> int:
        """Numbers encoded beyond the start state: per segment start, velocity, goal, weights
        and its boundary index (the first segment's start is the given start state)."""
        n_seg = len(self.segment(trajectory)) + 1
        dim = int(trajectory.shape[1])
        return n_seg * dim * (self.dmp.n_basis + 3) - dim + (n_seg - 1)

    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        return self.reconstruct_many([trajectory])[0]

    def reconstruct_many(self, trajectories: Sequence[np.ndarray]) -> list[Reconstruction]:
        """Segment every trajectory, then fit and roll out all segments as one batch."""
        trajs = [self._check_fitted(t, i) for i, t in enumerate(trajectories)]
        bounds = [self.segment(t) for t in trajs]
        pieces, spans = [], []  # spans: (trajectory, start, end) with the end state included
        for i, (traj, b) in enumerate(zip(trajs, bounds)):
            edges = np.concatenate([[0], b, [traj.shape[0] - 1]])
            for start, end in zip(edges[:-1], edges[1:]):
                pieces.append(traj[start : end + 1])
                spans.append((i, int(start), int(end)))
        params = self.dmp.fit(pieces)
        rollouts = self.dmp.rollout(params)
        # per-segment code: the forcing weights and the displacement, both in state units
        codes = np.concatenate(
            [params.weights.reshape(len(params), -1), params.goal - params.y0], axis=1
        )
        states = [np.empty_like(t) for t in trajs]
        seg_codes: list[list[np.ndarray]] = [[] for _ in trajs]
        for (i, start, end), roll, code in zip(spans, rollouts, codes):
            # a segment's last state is the next one's start; the final segment keeps it
            last = end + 1 if end == trajs[i].shape[0] - 1 else end
            states[i][start:last] = roll[: last - start]
            seg_codes[i].append(code)
        return [
            Reconstruction(states=s, boundaries=b, segment_codes=np.stack(c))
            for s, b, c in zip(states, bounds, seg_codes)
        ]
