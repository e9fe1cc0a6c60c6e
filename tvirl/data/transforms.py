"""Preprocessing transforms applied to trajectories before storage.

Each transform maps a :class:`Trajectory` to a new one. Transforms that need statistics
(normalisation, gripper range) are fitted on the *training split only*. Every transform
reports its parameters (fitted statistics included) with :meth:`Preprocess.config`, and the
storage layer records that list in the dataset metadata, so a stored dataset says exactly
how it was made.

Configured by name, as in the recipes' ``data.preprocessing`` lists::

    [{"name": "downsample", "factor": 20}, {"name": "normalize"},
     {"name": "state_difference_actions"}]

(``command_events``, when listed, goes before ``state_difference_actions``: it reads the recorded
commands that step replaces.)

Each step also says what it did to the units, for code that must map live (env) states into the
stored ones: :meth:`Preprocess.affine` (its per-dim map of the state, or ``None`` when it is not
one, e.g. a change of time base) and :meth:`Preprocess.keeps_state_differences`;
:func:`observation_affine` and :func:`actions_are_state_differences` fold a fitted list.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from tvirl.data.contract import DataValidationError, Trajectory


@dataclass(frozen=True)
class Affine:
    """A per-dim map of states, ``x' = (x - loc) / scale`` (float64 arrays)."""

    loc: np.ndarray
    scale: np.ndarray

    @classmethod
    def identity(cls, dim: int) -> Affine:
        return cls(np.zeros(dim), np.ones(dim))

    def then(self, other: Affine) -> Affine:
        """This map followed by ``other``: ``x'' = (x - (loc + other.loc * scale)) / (scale * other.scale)``."""
        return Affine(self.loc + other.loc * self.scale, self.scale * other.scale)

    def apply(self, x: np.ndarray) -> np.ndarray:
        return (x - self.loc) / self.scale

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """Stored units back to raw ones."""
        return y * self.scale + self.loc


class Preprocess(abc.ABC):
    """A trajectory-to-trajectory transform, optionally fitted on the training split."""

    name: ClassVar[str]

    def fit(self, train: Sequence[Trajectory]) -> None:
        """Estimate statistics from the training trajectories (default: nothing to fit)."""

    def affine(self, dim: int) -> Affine | None:
        """The map this (fitted) step applies to ``dim``-dim states, step by step; ``None``
        (default) when it is not such a map (e.g. it changes the time base)."""
        return None

    def keeps_state_differences(self, before: bool) -> bool:
        """Whether a_t = s_{t+1} − s_t holds after this step, given whether it held before
        (default: no — the step changes states or actions on their own)."""
        return False

    @abc.abstractmethod
    def __call__(self, traj: Trajectory) -> Trajectory: ...

    @abc.abstractmethod
    def config(self) -> dict:
        """JSON-serialisable parameters, fitted statistics included."""


class Downsample(Preprocess):
    """Keep every ``factor``-th state (the paper downsamples demonstrations ×20).

    Recorded actions of the kept transitions are averaged over each window (``"mean"``,
    right for velocities) or summed (``"sum"``, right for per-step displacements);
    rewards are summed over each window.
    """

    name = "downsample"

    def __init__(self, factor: int, actions: str = "mean") -> None:
        if int(factor) < 1:
            raise ValueError(f"downsample: factor must be >= 1, got {factor}")
        if actions not in ("mean", "sum"):
            raise ValueError(f"downsample: actions must be 'mean' or 'sum', got {actions!r}")
        self.factor = int(factor)
        self.actions = actions

    def _reduce(self, values: np.ndarray, kept: int, how: str) -> np.ndarray:
        """Reduce per-transition rows over windows [k*f, (k+1)*f) for the kept transitions."""
        windows = np.add.reduceat(values, np.arange(0, values.shape[0], self.factor), axis=0)
        windows = windows[:kept]
        if how == "mean":
            counts = np.minimum(self.factor, values.shape[0] - np.arange(kept) * self.factor)
            windows = windows / counts.reshape(-1, *([1] * (values.ndim - 1)))
        return windows.astype(values.dtype)

    def __call__(self, traj: Trajectory) -> Trajectory:
        if self.factor == 1:
            return traj
        keep = np.arange(0, traj.num_states, self.factor)
        transitions = len(keep) - 1
        changes: dict = {"observation": traj.observation[keep]}
        for name in ("context", "skill_id"):
            value = getattr(traj, name)
            if value is not None:
                changes[name] = value[keep]
        if traj.action is not None:
            changes["action"] = self._reduce(traj.action, transitions, self.actions)
        if traj.reward is not None:
            changes["reward"] = self._reduce(traj.reward, transitions, "sum")
        if traj.expert_action is not None:
            changes["expert_action"] = self._reduce(traj.expert_action, transitions, "mean")
        if traj.command_event is not None:  # a switch anywhere in a window marks its kept transition
            changes["command_event"] = self._reduce(traj.command_event.astype(np.int64), transitions, "sum") > 0
        return traj.replace(**changes)

    def config(self) -> dict:
        return {"name": self.name, "factor": self.factor, "actions": self.actions}


class RescaleGripper(Preprocess):
    """Map gripper dimensions of the observation linearly from [low, high] to [-1, 1].

    With ``low``/``high`` unset, the range is the training split's min/max of those dims.
    """

    name = "rescale_gripper"

    def __init__(
        self,
        dims: Sequence[int] = (-1,),
        low: float | Sequence[float] | None = None,
        high: float | Sequence[float] | None = None,
    ) -> None:
        self.dims = [int(d) for d in dims]
        self.low = None if low is None else np.broadcast_to(np.asarray(low, float), len(self.dims))
        self.high = (
            None if high is None else np.broadcast_to(np.asarray(high, float), len(self.dims))
        )

    def fit(self, train: Sequence[Trajectory]) -> None:
        if self.low is not None and self.high is not None:
            return
        values = np.concatenate([t.observation[:, self.dims] for t in train])
        self.low = values.min(0) if self.low is None else self.low
        self.high = values.max(0) if self.high is None else self.high

    def __call__(self, traj: Trajectory) -> Trajectory:
        if self.low is None or self.high is None:
            raise RuntimeError("rescale_gripper: fit() must run before the transform is applied")
        span = np.where(self.high - self.low > 1e-12, self.high - self.low, 1.0)
        obs = traj.observation.copy()
        obs[:, self.dims] = 2.0 * (obs[:, self.dims] - self.low) / span - 1.0
        return traj.replace(observation=obs.astype(traj.observation.dtype))

    def affine(self, dim: int) -> Affine:
        # x' = 2 (x - low) / span - 1  <=>  x' = (x - (low + span / 2)) / (span / 2)
        if self.low is None or self.high is None:
            raise RuntimeError("rescale_gripper: fit() must run before its affine map is known")
        map_ = Affine.identity(dim)
        for d, low, high in zip(self.dims, self.low, self.high):
            span = high - low if high - low > 1e-12 else 1.0
            map_.loc[d], map_.scale[d] = low + span / 2, span / 2
        return map_

    def config(self) -> dict:
        return {
            "name": self.name,
            "dims": self.dims,
            "low": None if self.low is None else [float(v) for v in self.low],
            "high": None if self.high is None else [float(v) for v in self.high],
        }


class Normalize(Preprocess):
    """Standardise fields to zero mean, unit variance with training-split statistics."""

    name = "normalize"

    def __init__(
        self, fields: Sequence[str] = ("observation",), eps: float = 1e-6,
        stats: dict[str, dict[str, list[float]]] | None = None,
    ) -> None:
        self.fields = list(fields)
        self.eps = float(eps)
        self.stats: dict[str, dict[str, list[float]]] = dict(stats or {})

    def fit(self, train: Sequence[Trajectory]) -> None:
        for name in self.fields:
            if name in self.stats:  # given (a fitted config read back): keep it
                continue
            values = [getattr(t, name) for t in train]
            if any(v is None for v in values):
                raise DataValidationError(
                    f"normalize: field '{name}' is missing in some training trajectories"
                )
            stacked = np.concatenate(values).astype(np.float64)
            std = np.maximum(stacked.std(0), self.eps)
            self.stats[name] = {"mean": stacked.mean(0).tolist(), "std": std.tolist()}

    def __call__(self, traj: Trajectory) -> Trajectory:
        changes = {}
        for name in self.fields:
            if name not in self.stats:
                raise RuntimeError("normalize: fit() must run before the transform is applied")
            value = getattr(traj, name)
            mean, std = (np.asarray(self.stats[name][k]) for k in ("mean", "std"))
            changes[name] = ((value - mean) / std).astype(value.dtype)
        return traj.replace(**changes)

    def affine(self, dim: int) -> Affine:
        if "observation" not in self.fields:
            return Affine.identity(dim)
        if "observation" not in self.stats:
            raise RuntimeError("normalize: fit() must run before its affine map is known")
        stats = self.stats["observation"]
        mean, std = np.asarray(stats["mean"], dtype=np.float64), np.asarray(stats["std"], dtype=np.float64)
        if mean.size != dim:
            raise ValueError(f"normalize stats have {mean.size} dims, the state has {dim}")
        return Affine(mean, std)

    def keeps_state_differences(self, before: bool) -> bool:
        return before and not {"observation", "action"} & set(self.fields)

    def config(self) -> dict:
        return {"name": self.name, "fields": self.fields, "eps": self.eps, "stats": self.stats}


class StateDifferenceActions(Preprocess):
    """Actions as state differences a_t = s_{t+1} - s_t (the paper's joint-space actions).

    Replaces recorded actions if there are any: after this transform the open-loop rollout
    s_{t+1} = s_t + a_t reproduces the stored states exactly.
    """

    name = "state_difference_actions"

    def __call__(self, traj: Trajectory) -> Trajectory:
        return traj.replace(action=np.diff(traj.observation, axis=0))

    def affine(self, dim: int) -> Affine:
        return Affine.identity(dim)  # states unchanged

    def keeps_state_differences(self, before: bool) -> bool:
        return True

    def config(self) -> dict:
        return {"name": self.name}


class CommandEvents(Preprocess):
    """Mark the transitions at which a recorded discrete command switches (``command_event``).

    A manipulator's gripper command is binary in effect (open or close: its sign), and a switch is
    an event of the demonstration that the state shows only gradually (fingers creep open for
    several steps before they move). The segmental posterior reads the marks as option starts
    (``model.command_events``). Runs on the *recorded* actions, so it must come before
    ``state_difference_actions``; ``dims`` are the command's action dims (default: the last).
    A trajectory without recorded actions is an error, or, with ``required=False`` (sources whose
    files may lack them), left without events; the dataset keeps events only if all have them.
    """

    name = "command_events"

    def __init__(self, dims: Sequence[int] = (-1,), required: bool = True) -> None:
        self.dims = [int(d) for d in dims]
        if not self.dims:
            raise ValueError("command_events: dims must name at least one action dim")
        self.required = bool(required)

    def __call__(self, traj: Trajectory) -> Trajectory:
        if traj.action is None and not self.required:
            return traj
        if traj.action is None:
            raise DataValidationError(
                f"{traj.source}: command_events needs the recorded actions (field 'action'); read them "
                "(e.g. use_actions: true) and list command_events before state_difference_actions"
            )
        width = traj.action.shape[1]
        if any(not -width <= d < width for d in self.dims):
            raise DataValidationError(
                f"{traj.source}: command_events dims {self.dims} do not fit the {width}-dim field 'action'"
            )
        sign = np.sign(traj.action[:, self.dims])
        event = np.zeros(sign.shape[0], dtype=bool)
        event[1:] = (sign[1:] != sign[:-1]).any(-1)
        return traj.replace(command_event=event)

    def affine(self, dim: int) -> Affine:
        return Affine.identity(dim)  # states unchanged

    def keeps_state_differences(self, before: bool) -> bool:
        return before  # actions unchanged

    def config(self) -> dict:
        return {"name": self.name, "dims": self.dims, "required": self.required}


TRANSFORMS: dict[str, type[Preprocess]] = {
    cls.name: cls for cls in (Downsample, RescaleGripper, Normalize, StateDifferenceActions, CommandEvents)
}

def make_transform(spec: dict) -> Preprocess:
    """Build a transform from ``{"name": ..., **params}``."""
    spec = dict(spec)
    name = spec.pop("name", None)
    if name not in TRANSFORMS:
        raise ValueError(f"unknown preprocessing transform {name!r}; expected one of {sorted(TRANSFORMS)}")
    try:
        return TRANSFORMS[name](**spec)
    except TypeError as err:
        raise ValueError(f"preprocessing transform {name!r}: bad parameters {spec}: {err}") from err


def observation_affine(fitted: Sequence[dict], dim: int) -> Affine:
    """The composed map of a dataset's fitted preprocessing (its metadata ``preprocessing``):
    stored state = ``observation_affine(...).apply(raw state)``. A step that is no per-step
    map of the state (e.g. ``downsample``) is refused: raw states cannot be mapped one by one."""
    composed = Affine.identity(dim)
    for spec in fitted:
        step = make_transform(spec)
        affine = step.affine(dim)
        if affine is None:
            raise ValueError(
                f"preprocessing step {step.name!r} changes the dataset's time base or units: no per-step map "
                f"of the state (steps with one: {sorted(n for n, c in TRANSFORMS.items() if c.affine is not Preprocess.affine)})"
            )
        composed = composed.then(affine)
    return composed


def actions_are_state_differences(fitted: Sequence[dict]) -> bool:
    """Whether s_{t+1} = s_t + a_t holds in data made by this fitted preprocessing."""
    holds = False
    for spec in fitted:
        holds = make_transform(spec).keeps_state_differences(holds)
    return holds


def apply_preprocessing(
    specs: Sequence[dict], trajectories: Sequence[Trajectory], train_indices: Sequence[int]
) -> tuple[list[Trajectory], list[dict]]:
    """Apply transforms in order, each fitted on the (already transformed) training split.

    Returns the transformed trajectories and the fitted configs for the metadata.
    """
    current = list(trajectories)
    fitted = []
    for spec in specs:
        transform = make_transform(spec)
        transform.fit([current[i] for i in train_indices])
        current = [transform(t) for t in current]
        fitted.append(transform.config())
    return current, fitted
