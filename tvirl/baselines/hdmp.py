"""Hierarchical DMP: segment a trajectory at changepoints, fit one DMP per segment, chain them.

Segmentation (the TVI paper's H-DMP baseline segments at peaks of the acceleration norm
||Δ²s||): a per-step changepoint score is computed and its peaks are picked with
``scipy.signal.find_peaks`` under a minimum segment length (``distance``) and a minimum
prominence. Two scores are offered:

- ``"acceleration"`` (the paper's): ||s_{t+1} - 2 s_t + s_{t-1}||. It peaks where the velocity
  changes abruptly, i.e. at the switch between primitives that do not stop in between.
- ``"speed_minima"``: the negated speed -||s_{t+1} - s_{t-1}|| / 2, which peaks where the motion
  comes to rest. Rest-to-rest primitives such as minimum-jerk reaches have *zero*
  acceleration at their ends and acceleration peaks at about 21% and 79% of each segment,
  so on such data the paper's criterion lands inside segments and this one on their ends.

The prominence threshold is ``prominence`` times a scale learned in :meth:`fit`: the median,
over the training trajectories, of the score's range, so that one threshold (in the data's
units) serves every held-out trajectory and a trajectory without clear changepoints is not
forced to have some.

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

__all__ = ["HierarchicalDMP", "changepoint_score", "find_changepoints"]

Criterion = Literal["acceleration", "speed_minima"]


def changepoint_score(
    trajectory: np.ndarray, criterion: Criterion = "acceleration", smooth_sigma: float = 0.0
) -> np.ndarray:
    """Per-step score [T] whose peaks are candidate segment starts (see the module docstring).

    ``smooth_sigma`` > 0 first smooths the states in time with a Gaussian of that many
    steps, for noisy data (finite differences amplify noise).
    """
    y = np.asarray(trajectory, dtype=np.float64)
    if smooth_sigma > 0:
        y = gaussian_filter1d(y, smooth_sigma, axis=0, mode="nearest")
    score = np.zeros(y.shape[0])
    if criterion == "acceleration":
        score[1:-1] = np.linalg.norm(y[2:] - 2.0 * y[1:-1] + y[:-2], axis=1)
    elif criterion == "speed_minima":
        speed = np.linalg.norm(y[2:] - y[:-2], axis=1) / 2.0
        score[1:-1] = -speed
        score[0], score[-1] = score[1], score[-2]
    else:
        raise ValueError(f"criterion must be 'acceleration' or 'speed_minima'; got {criterion!r}")
    return score


def find_changepoints(
    trajectory: np.ndarray,
    criterion: Criterion = "acceleration",
    min_segment_length: int = 5,
    prominence: float | None = None,
    smooth_sigma: float = 0.0,
) -> np.ndarray:
    """Sorted interior segment starts: peaks of the score at least ``min_segment_length``
    steps apart and from either end, with at least ``prominence`` (absolute, in score units)."""
    score = changepoint_score(trajectory, criterion, smooth_sigma)
    length = score.shape[0]
    peaks, _ = find_peaks(score, distance=max(int(min_segment_length), 1), prominence=prominence)
    keep = (peaks >= min_segment_length) & (peaks <= length - 1 - min_segment_length)
    return peaks[keep].astype(np.int64)


class HierarchicalDMP(ReconstructionBaseline):
    """H-DMP: one DMP per segment between changepoints; ``boundaries`` are the changepoints.

    Args:
        dmp: the per-segment DMP (default: 15 basis functions, as for the flat DMP).
        criterion: changepoint score, "acceleration" (paper) or "speed_minima".
        min_segment_length: fewest steps between two changepoints (and from the ends); >= 2.
        prominence: minimum peak prominence, relative to the score range learned in fit().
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
        if criterion not in ("acceleration", "speed_minima"):
            raise ValueError(
                f"criterion must be 'acceleration' or 'speed_minima'; got {criterion!r}"
            )
        self.dmp = dmp if dmp is not None else DMP()
        self.criterion: Criterion = criterion
        self.min_segment_length = int(min_segment_length)
        self.prominence = float(prominence)
        self.smooth_sigma = float(smooth_sigma)
        self.score_scale_: float | None = None

    def fit(self, train_trajectories: Sequence[np.ndarray]) -> "HierarchicalDMP":
        """Learn the scale of the changepoint score (median of its range over the training set)."""
        super().fit(train_trajectories)
        trajs = [np.asarray(t, dtype=np.float64) for t in train_trajectories]
        ranges = [np.ptp(changepoint_score(t, self.criterion, self.smooth_sigma)) for t in trajs]
        self.score_scale_ = float(np.median(ranges))
        return self

    def segment(self, trajectory: np.ndarray) -> np.ndarray:
        """The changepoints (interior segment starts) of one trajectory."""
        y = self._check_fitted(trajectory)
        return find_changepoints(
            y,
            self.criterion,
            self.min_segment_length,
            self.prominence * self.score_scale_,
            self.smooth_sigma,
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
