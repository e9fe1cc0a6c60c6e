"""The common interface of trajectory-reconstruction methods, and scoring on equal terms.

Every method compared in the reconstruction benchmark (flat DMP, H-DMP, flat VAE, TVI
itself through an adapter) is a :class:`ReconstructionBaseline`: it is fitted on the
training split and then reconstructs each held-out trajectory from its start state and
whatever the method encodes of that trajectory (DMP weights and goal, a VAE's z, TVI's
options). :func:`score_methods` scores all of them on the same trajectories, in the same
units and over the same dims (the authors' evaluation dropped the gripper dims for the
baselines only; here a shape mismatch is an error).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Reconstruction",
    "ReconstructionBaseline",
    "check_trajectories",
    "reconstruction_mse",
    "reconstruct_all",
    "score_methods",
]


@dataclass(frozen=True)
class Reconstruction:
    """A method's reconstruction of one trajectory.

    ``states`` [T, D] are the reconstructed states s_1..s_T. ``boundaries`` holds the sorted
    step indices where the method starts a new segment (the trajectory start, step 0, is
    implicit and never listed), or ``None`` for methods without segments.
    ``segment_codes`` [len(boundaries) + 1, C], optional, is what the method encodes of each
    segment (an option's z, a segment DMP's parameters): clustering it gives per-segment
    skill labels for NMI/ARI (:func:`tvirl.eval.segmentation.cluster_segments`).
    """

    states: np.ndarray
    boundaries: np.ndarray | None = None
    segment_codes: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.states.ndim != 2:
            raise ValueError(
                f"Reconstruction.states has shape {self.states.shape}; expected [T, D]"
            )
        if self.boundaries is not None:
            b = np.asarray(self.boundaries)
            length = self.states.shape[0]
            if b.size == 0:
                b = np.zeros(0, dtype=np.int64)
            if b.ndim != 1 or not np.issubdtype(b.dtype, np.integer):
                raise ValueError(
                    "Reconstruction.boundaries must be a 1-D integer array; "
                    f"got {b.dtype} {b.shape}"
                )
            if b.size and (np.any(np.diff(b) <= 0) or b[0] < 1 or b[-1] >= length):
                raise ValueError(
                    "Reconstruction.boundaries must be strictly increasing step indices in "
                    f"[1, {length - 1}]; got {b.tolist()}"
                )
            object.__setattr__(self, "boundaries", b.astype(np.int64))
        if self.segment_codes is not None:
            n_seg = None if self.boundaries is None else self.boundaries.size + 1
            codes = np.asarray(self.segment_codes)
            if codes.ndim != 2 or n_seg is None or codes.shape[0] != n_seg:
                raise ValueError(
                    f"Reconstruction.segment_codes has shape {codes.shape}; expected "
                    f"[{n_seg if n_seg is not None else 'n_segments'}, C] (one row per segment, "
                    "which needs boundaries)"
                )


def check_trajectories(
    trajectories: Sequence[np.ndarray],
    what: str,
    min_length: int = 2,
    dim: int | None = None,
    first_index: int = 0,
) -> list[np.ndarray]:
    """Validate a list of [T, D] state arrays (same D, finite, T >= ``min_length``).

    Returns them as float64 arrays. Errors name the item as ``what`` and its index
    (counted from ``first_index``), e.g. "train trajectory 3"; ``dim`` is the state
    dimension they must have, if known.
    """
    if len(trajectories) == 0:
        raise ValueError(f"no {what}s given; expected at least one [T, D] array")
    out = []
    for i, traj in enumerate(trajectories, start=first_index):
        arr = np.asarray(traj, dtype=np.float64)
        if arr.ndim != 2:
            raise ValueError(f"{what} {i}: has shape {arr.shape}; expected [T, D] states")
        if arr.shape[0] < min_length:
            raise ValueError(
                f"{what} {i}: has {arr.shape[0]} steps; expected at least {min_length}"
            )
        if dim is None:
            dim = arr.shape[1]
        elif arr.shape[1] != dim:
            raise ValueError(f"{what} {i}: has {arr.shape[1]} state dims; expected {dim}")
        if not np.all(np.isfinite(arr)):
            step, d = np.argwhere(~np.isfinite(arr))[0]
            raise ValueError(f"{what} {i}: non-finite value at step {step}, dim {d}")
        out.append(arr)
    return out


class ReconstructionBaseline(abc.ABC):
    """Fit on training trajectories, then reconstruct held-out ones.

    Subclasses implement :meth:`reconstruct`; they may override :meth:`fit` (call
    ``super().fit`` first: it validates the data and records ``state_dim_``) and
    :meth:`reconstruct_many` (a batched version, which must give the same results).
    """

    #: short name used in tables
    name: str = "baseline"
    #: shortest trajectory the method can encode
    min_length: int = 2
    state_dim_: int | None = None

    def fit(self, train_trajectories: Sequence[np.ndarray]) -> "ReconstructionBaseline":
        """Fit on the training split (each item [T, D] states in normalised units)."""
        trajs = check_trajectories(train_trajectories, "train trajectory", self.min_length)
        self.state_dim_ = trajs[0].shape[1]
        return self

    def _check_fitted(self, trajectory: np.ndarray, index: int = 0) -> np.ndarray:
        """Validate one trajectory to reconstruct (``index`` names it in errors)."""
        if self.state_dim_ is None:
            raise RuntimeError(f"{type(self).__name__}.reconstruct called before fit()")
        return check_trajectories(
            [trajectory], "trajectory", self.min_length, self.state_dim_, index
        )[0]

    @abc.abstractmethod
    def reconstruct(self, trajectory: np.ndarray) -> Reconstruction:
        """Reconstruct ``trajectory`` [T, D] from its start state and the method's encoding."""

    def reconstruct_many(self, trajectories: Sequence[np.ndarray]) -> list[Reconstruction]:
        """Reconstruct each trajectory (override with a batched version when there is one)."""
        return [self.reconstruct(t) for t in trajectories]


def reconstruction_mse(pred: np.ndarray, target: np.ndarray) -> float:
    """The paper's reconstruction metric: squared error averaged over time and all dims."""
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if pred.shape != target.shape:
        raise ValueError(
            f"prediction has shape {pred.shape}, target {target.shape}; they must match"
        )
    return float(np.mean((pred - target) ** 2))


def _check_matching(name: str, recs: Sequence[Reconstruction], trajs: Sequence[np.ndarray]) -> None:
    if len(recs) != len(trajs):
        raise AssertionError(
            f"method {name!r} has {len(recs)} reconstructions for {len(trajs)} trajectories"
        )
    for i, (rec, traj) in enumerate(zip(recs, trajs)):
        if rec.states.shape != traj.shape:
            raise AssertionError(
                f"method {name!r}, test trajectory {i}: reconstruction has shape "
                f"{rec.states.shape}, trajectory {traj.shape}; every method must be scored "
                "on the same steps and dims"
            )


def reconstruct_all(
    methods: Mapping[str, ReconstructionBaseline], trajectories: Sequence[np.ndarray]
) -> dict[str, list[Reconstruction]]:
    """Every method's reconstructions of the same trajectories, checked to match their shapes."""
    trajs = check_trajectories(trajectories, "test trajectory")
    out: dict[str, list[Reconstruction]] = {}
    for name, method in methods.items():
        recs = list(method.reconstruct_many(trajs))
        _check_matching(name, recs, trajs)
        out[name] = recs
    return out


def score_methods(
    methods: Mapping[str, ReconstructionBaseline],
    test_trajectories: Sequence[np.ndarray],
    reconstructions: Mapping[str, Sequence[Reconstruction]] | None = None,
) -> dict[str, np.ndarray]:
    """Per-method arrays of per-trajectory reconstruction MSE, all on the same trajectories.

    Pass ``reconstructions`` (from :func:`reconstruct_all`) to score without reconstructing
    again, e.g. when the boundaries are scored too.
    """
    trajs = check_trajectories(test_trajectories, "test trajectory")
    if reconstructions is None:
        reconstructions = reconstruct_all(methods, trajs)
    scores = {}
    for name in methods:
        recs = reconstructions[name]
        _check_matching(name, recs, trajs)
        scores[name] = np.array([reconstruction_mse(r.states, t) for r, t in zip(recs, trajs)])
    return scores
