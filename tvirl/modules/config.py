"""TVIModelConfig: the one description of a TVI model (dims, sizes, option lengths, variants).

Every model default lives here. The recipes build it once from Hydra
(:func:`model_config_from_hydra`), :func:`tvirl.modules.make_tvi_modules` builds (q, π, η)
from it and every checkpoint stores :meth:`TVIModelConfig.to_dict` (plain containers, so
``torch.load(weights_only=True)`` reads it back). To add a setting, add a field with its
default and, if it constrains others, a check in ``__post_init__``; :meth:`from_dict` picks it
up and rejects keys it does not know.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from tvirl.modules.options import OptionLengths

ESTIMATORS = ("reinforce",)  # how q's terminations get gradients (TVILoss: score function)


@dataclass(frozen=True)
class TVIModelConfig:
    """What (q, π, η) are: the data's dims, the network sizes, the option-length bounds, the
    π variant and the estimator of q's termination gradients.

    Attributes:
        state_dim, action_dim: s_t and a_t dims. context_dim: η's task-context dims (0: none).
        num_tasks: η's task-id embedding table size (0: no task input); task_embedding_dim its width.
        hidden_size, num_layers: every LSTM's width and depth (paper: 128, 8). z_dim: option dims (64).
        min_scale: floor of the softplus scales of π, q and η.
        option_lengths: bounds shared by q, η and π's phase (default [10, 26], what the recipes run).
        low_level_prev_action / low_level_memoryless / low_level_phase / low_level_scale: the π
            variant (see :class:`~tvirl.modules.LowLevelPolicy`: a_{t-1} input, no history, option
            phase input, a fixed action scale instead of a learned one).
        estimator: gradient estimator for q's discrete terminations, one of :data:`ESTIMATORS`.
    """

    state_dim: int
    action_dim: int
    context_dim: int = 0
    num_tasks: int = 0
    task_embedding_dim: int = 16
    hidden_size: int = 128
    num_layers: int = 8
    z_dim: int = 64
    min_scale: float = 1e-3
    option_lengths: OptionLengths = field(default_factory=lambda: OptionLengths(10, 26))
    low_level_prev_action: bool = True
    low_level_memoryless: bool = False
    low_level_phase: bool = False
    low_level_scale: float | None = None
    estimator: str = "reinforce"

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "hidden_size", "num_layers", "z_dim", "task_embedding_dim"):
            _check_int(name, getattr(self, name), minimum=1)
        for name in ("context_dim", "num_tasks"):
            _check_int(name, getattr(self, name), minimum=0)
        if not isinstance(self.option_lengths, OptionLengths):
            raise TypeError(f"TVIModelConfig.option_lengths must be an OptionLengths, got {self.option_lengths!r}")
        for name in ("low_level_prev_action", "low_level_memoryless", "low_level_phase"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TVIModelConfig.{name} must be a bool, got {getattr(self, name)!r}")
        _check_positive("min_scale", self.min_scale)
        if self.low_level_scale is not None:
            _check_positive("low_level_scale", self.low_level_scale)
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"TVIModelConfig.estimator must be one of {list(ESTIMATORS)}, got {self.estimator!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain containers (option_lengths as ``{"min", "max"}``): checkpoint- and JSON-safe."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TVIModelConfig:
        """The inverse of :meth:`to_dict`; ``option_lengths`` may also be ``[min, max]``.
        Unknown keys are an error that names them (nothing is dropped silently)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"TVIModelConfig got unknown keys {unknown}; known keys: {sorted(names)}")
        missing = sorted(f.name for f in dataclasses.fields(cls) if f.name not in values
                         and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        if missing:
            raise ValueError(f"TVIModelConfig is missing required keys {missing}")
        values = dict(values)
        if "option_lengths" in values:
            values["option_lengths"] = option_lengths(values["option_lengths"])
        return cls(**values)


def option_lengths(value: OptionLengths | Mapping | list | tuple) -> OptionLengths:
    """An :class:`OptionLengths` from itself, ``{"min", "max"}`` or ``[min, max]``."""
    if isinstance(value, OptionLengths):
        return value
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - {"min", "max"})
        if unknown or "min" not in value:
            raise ValueError(f"option_lengths needs keys 'min' and 'max', got {sorted(value)}")
        return OptionLengths(value["min"], value.get("max"))
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return OptionLengths(*value)
    raise ValueError(f"option_lengths must be [min, max] or {{'min': ..., 'max': ...}}, got {value!r}")


def model_config_from_hydra(cfg: Mapping[str, Any], dataset_metadata: Mapping[str, Any]) -> TVIModelConfig:
    """The model config of a recipe's Hydra config: dims from the dataset metadata
    (``observation_dim``, ``action_dim``, ``context_dim``, ``num_tasks`` — a single task gives
    no task input), the rest from ``cfg.model``, where ``null`` means the default above.

    ``cfg.model.option_length`` ([min, max]) is overridden by ``cfg.data.option_length`` when a
    data config sets one (its skills' time scale).
    """
    values = {key: value for key, value in dict(cfg["model"]).items() if value is not None}
    lengths = values.pop("option_length", None)
    data_lengths = (cfg.get("data") or {}).get("option_length")
    if data_lengths is not None:
        lengths = data_lengths
    if lengths is not None:
        values["option_lengths"] = option_lengths(list(lengths))
    num_tasks = int(dataset_metadata.get("num_tasks", 0))
    dims = {
        "state_dim": int(dataset_metadata["observation_dim"]),
        "action_dim": int(dataset_metadata["action_dim"]),
        "context_dim": int(dataset_metadata.get("context_dim", 0)),
        "num_tasks": num_tasks if num_tasks > 1 else 0,
    }
    return TVIModelConfig.from_dict({**dims, **values})


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"TVIModelConfig.{name} must be an int >= {minimum}, got {value!r}")


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"TVIModelConfig.{name} must be a number > 0, got {value!r}")
