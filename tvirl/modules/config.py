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
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from tvirl.modules.options import OptionLengths

# How q's terminations get gradients: "exact" marginalises them by a semi-Markov DP
# (SegmentalTVILoss, the default); "reinforce" samples them and uses the score function (TVILoss,
# the paper's).
ESTIMATORS = ("exact", "reinforce")
# The exact estimator's option model: "primitives" (π a mixture of linear-Gaussian movement
# primitives, every option's evidence exact; the default) or "amortised" (π a basis decoder of a
# code sampled from a span encoder q(z | option), each option scored by its ELBO; ``preset=amortised``).
SEGMENT_MODELS = ("primitives", "amortised")
# How the exact estimator's option models weigh the action dims: "shared" (one noise scale for every
# dim, in the data's units) or "per_dim" (each dim in units of its own training std, so a dim that
# moves 5x more, e.g. a gripper, does not drown the others).
ACTION_UNITS = ("shared", "per_dim")
# per_dim: a dim is never weighted more than 1 / this fraction of the RMS std (near-constant dims
# stay noise, not signal)
MIN_UNIT_FRACTION = 0.1
# What a primitives option's code (η's target) holds: "type" (its one-hot type, parameters and
# length) or "path" (its path's basis weights and length; PrimitiveMixture).
OPTION_CODES = ("type", "path")


@dataclass(frozen=True)
class TVIModelConfig:
    """What (q, π, η) are: the data's dims, the network sizes, the option-length bounds, the
    π variant and the estimator of q's termination gradients.

    Attributes:
        state_dim, action_dim: s_t and a_t dims. context_dim: η's task-context dims (0: none).
        num_tasks: η's task-id embedding table size (0: no task input); task_embedding_dim its width.
        hidden_size, num_layers: every LSTM's width and depth (paper: 128, 8). z_dim: option dims
            (paper: 64). The defaults are the exact estimator's (64, 1, 16); ``preset=paper`` sets the paper's.
        min_scale: floor of the softplus scales of π, q and η.
        option_lengths: bounds shared by q, η and π's phase (default [10, 26]; ``model.option_length=auto``
            derives them from the data, :func:`option_lengths_from_data`).
        low_level_prev_action / low_level_memoryless / low_level_phase / low_level_scale: the π
            variant (see :class:`~tvirl.modules.LowLevelPolicy`: a_{t-1} input, no history, option
            phase input, a fixed action scale instead of a learned one).
        estimator: gradient estimator for q's discrete terminations, one of :data:`ESTIMATORS`.

        The exact estimator's model (:func:`~tvirl.modules.make_segmental_modules`) also reads:
        segment_model: one of :data:`SEGMENT_MODELS`.
        num_primitives, primitive_dim: with ``primitives``, the number of primitive types K and
            each type's parameter dims (None: action_dim).
        action_rms: the training actions' RMS std over dims (the data's units; required, set
            from the dataset's statistics): π's initial action scale and its floor.
        action_std: the training actions' std per dim (set with ``action_rms``).
        action_units: one of :data:`ACTION_UNITS`; ``per_dim`` scores each dim in units of its std
            (:meth:`action_unit`).
        basis_degree: π's Legendre polynomials in the option's phase per action dim (None:
            :attr:`degree`, 6 for both option models: 8 draws the synthetic oscillations too,
            ``benchmarks/basis_fit.py``, but with 8 or 10 an option spans two of the scripted Lift
            phases, docs/method.md).
        basis_harmonics: with ``primitives``, periodic paths per action dim besides the Legendre
            ones (m = 1 … basis_harmonics cycles per option, :func:`~tvirl.modules.primitives.harmonic_values`):
            rhythmic motions that degree 6 cannot draw (0: none).
        option_code: with ``primitives``, what each MAP option's code (η's target) holds, one of
            :data:`OPTION_CODES`: ``type`` (one-hot type, parameters, length) or
            ``path`` (the path's basis weights and length: one target per motion, whichever type drew it).
        amplitude_scale: with ``primitives``, the prior std τ at which each type's amplitude
            α ~ N(1, τ²) on its mean motion c(s) starts (learned per type; 0, the default: α = 1).
            It lets a type draw a held arm from a state where it usually moves, at 1.5× the
            evidence's cost; it did not move PickPlaceCan's boundaries (docs/method.md).
        fit_features: q also reads each candidate's least-squares fit in that basis (orthonormal
            coordinates: the sufficient statistics of its actions), besides the bi-LSTM's features
            (off by default: it raised the likelihood on the synthetic data but moved the Lift
            boundaries, F1 ±2 1.00 → 0.67 on one seed).
        kl_weight, option_cost: β on KL(q(z | option) ‖ N(0, I)) and the extra nats per option,
            both part of every option's score and so of the posterior over boundaries.
        learn_durations: learn the duration prior log p(L) (else uniform over the allowed lengths).
        command_events: where the data records command events (the gripper's open/close switches,
            preprocessing ``command_events``), every one starts an option (default True; data
            without them is unaffected).
        high_level_hidden_size, high_level_num_layers: η's LSTM (None: hidden_size, num_layers).
    """

    state_dim: int
    action_dim: int
    context_dim: int = 0
    num_tasks: int = 0
    task_embedding_dim: int = 16
    hidden_size: int = 64
    num_layers: int = 1
    z_dim: int = 16
    min_scale: float = 1e-3
    option_lengths: OptionLengths = field(default_factory=lambda: OptionLengths(10, 26))
    low_level_prev_action: bool = True
    low_level_memoryless: bool = False
    low_level_phase: bool = False
    low_level_scale: float | None = None
    estimator: str = "exact"
    segment_model: str = "primitives"
    num_primitives: int = 8
    primitive_dim: int | None = None
    action_rms: float | None = None
    action_std: tuple[float, ...] | None = None
    action_units: str = "shared"
    basis_degree: int | None = None
    basis_harmonics: int = 0
    option_code: str = "type"
    amplitude_scale: float = 0.0
    fit_features: bool = False
    kl_weight: float = 1.0
    option_cost: float = 0.0
    learn_durations: bool = False
    command_events: bool = True
    high_level_hidden_size: int | None = None
    high_level_num_layers: int | None = None

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "hidden_size", "num_layers", "z_dim", "task_embedding_dim"):
            _check_int(name, getattr(self, name), minimum=1)
        for name in ("context_dim", "num_tasks"):
            _check_int(name, getattr(self, name), minimum=0)
        if not isinstance(self.option_lengths, OptionLengths):
            raise TypeError(f"TVIModelConfig.option_lengths must be an OptionLengths, got {self.option_lengths!r}")
        for name in ("low_level_prev_action", "low_level_memoryless", "low_level_phase", "fit_features",
                     "learn_durations", "command_events"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TVIModelConfig.{name} must be a bool, got {getattr(self, name)!r}")
        _check_positive("min_scale", self.min_scale)
        if self.low_level_scale is not None:
            _check_positive("low_level_scale", self.low_level_scale)
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"TVIModelConfig.estimator must be one of {list(ESTIMATORS)}, got {self.estimator!r}")
        if self.action_units not in ACTION_UNITS:
            raise ValueError(f"TVIModelConfig.action_units must be one of {list(ACTION_UNITS)}, got {self.action_units!r}")
        if self.action_std is not None:
            object.__setattr__(self, "action_std", tuple(float(v) for v in self.action_std))
            if len(self.action_std) != self.action_dim:
                raise ValueError(f"TVIModelConfig.action_std has {len(self.action_std)} entries, action_dim is "
                                 f"{self.action_dim}")
        if self.action_units == "per_dim" and self.action_std is None:
            raise ValueError("TVIModelConfig.action_units=per_dim needs action_std (the training actions' std "
                             "per dim: model_config_from_hydra reads it from the dataset statistics)")
        if self.basis_degree is not None:
            _check_int("basis_degree", self.basis_degree, minimum=1)
        if self.segment_model not in SEGMENT_MODELS:
            raise ValueError(f"TVIModelConfig.segment_model must be one of {list(SEGMENT_MODELS)}, "
                             f"got {self.segment_model!r}")
        _check_int("basis_harmonics", self.basis_harmonics, minimum=0)
        if self.basis_harmonics and self.segment_model != "primitives":
            raise ValueError(f"TVIModelConfig.basis_harmonics={self.basis_harmonics} needs segment_model=primitives "
                             f"(the {self.segment_model} decoder has Legendre paths only)")
        if self.option_code not in OPTION_CODES:
            raise ValueError(f"TVIModelConfig.option_code must be one of {list(OPTION_CODES)}, got {self.option_code!r}")
        if self.option_code != "type" and self.segment_model != "primitives":
            raise ValueError(f"TVIModelConfig.option_code={self.option_code} needs segment_model=primitives "
                             f"(the {self.segment_model} model's code is q's z)")
        _check_int("num_primitives", self.num_primitives, minimum=1)
        if not (isinstance(self.amplitude_scale, (int, float)) and self.amplitude_scale >= 0):
            raise ValueError(f"TVIModelConfig.amplitude_scale must be a number >= 0 (0: off), got {self.amplitude_scale!r}")
        if self.primitive_dim is not None:
            _check_int("primitive_dim", self.primitive_dim, minimum=1)
        for name in ("high_level_hidden_size", "high_level_num_layers"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), minimum=1)
        if self.kl_weight < 0 or self.option_cost < 0:
            raise ValueError(f"TVIModelConfig.kl_weight and option_cost must be >= 0, got {self.kl_weight}, "
                             f"{self.option_cost}")
        if self.estimator == "exact":
            if self.action_rms is None:
                raise ValueError("TVIModelConfig.action_rms is required by the exact estimator (the training "
                                 "actions' RMS std: model_config_from_hydra reads it from the dataset statistics)")
            _check_positive("action_rms", self.action_rms)
            if self.option_lengths.max is None:
                raise ValueError("the exact estimator needs a maximum option length (option_lengths.max)")

    def action_unit(self) -> tuple[float, ...]:
        """Each action dim's unit relative to the RMS std (all 1 with ``shared``; with ``per_dim``
        its std / the RMS, at least :data:`MIN_UNIT_FRACTION`)."""
        if self.action_units == "shared":
            return (1.0,) * self.action_dim
        rms = math.sqrt(sum(v * v for v in self.action_std) / self.action_dim)
        return tuple(max(v / rms, MIN_UNIT_FRACTION) for v in self.action_std)

    @property
    def degree(self) -> int:
        """π's basis degree: ``basis_degree``, or 6."""
        return self.basis_degree if self.basis_degree is not None else 6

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


OPTION_LENGTH_RANGE = 8  # the data-derived bounds' longest option over their shortest


def option_lengths_from_data(dataset_metadata: Mapping[str, Any], window: int | None = None) -> OptionLengths:
    """Option-length bounds from the data alone, for data no one tuned them for.

    An option lasts at most half a typical demonstration (the mean steps per trajectory, or the
    training window when that is shorter), so that every demonstration holds two or more
    options, and at least 1/:data:`OPTION_LENGTH_RANGE` of that (two steps at least). The
    exact estimator's cost grows with the number of lengths, so the range is bounded.
    """
    try:
        steps = float(dataset_metadata["num_transitions"]) / max(int(dataset_metadata["num_trajectories"]), 1)
    except KeyError as missing:
        raise ValueError(f"the dataset metadata has no {missing} (needed to derive the option lengths): "
                         "set model.option_length=[min,max]") from None
    if window:
        steps = min(steps, float(window))
    longest = max(4, math.ceil(steps / 2))
    return OptionLengths(max(2, math.ceil(longest / OPTION_LENGTH_RANGE)), longest)


def model_config_from_hydra(cfg: Mapping[str, Any], dataset_metadata: Mapping[str, Any]) -> TVIModelConfig:
    """The model config of a recipe's Hydra config: dims from the dataset metadata
    (``observation_dim``, ``action_dim``, ``context_dim``, ``num_tasks`` — a single task gives
    no task input), the rest from ``cfg.model``, where ``null`` means the default above.

    ``cfg.model.option_length`` ([min, max]; ``auto``: from the data, :func:`option_lengths_from_data`
    with the data's ``max_length`` window; null: the config's default) is overridden by
    ``cfg.data.option_length`` when a data config sets one (its skills' time scale). The exact estimator's ``action_rms`` comes
    from the dataset's training statistics, and its option score's β and cost from ``cfg.loss``
    (``kl_weight``, ``option_cost``), the same knobs the REINFORCE loss reads.
    """
    values = {key: value for key, value in dict(cfg["model"]).items() if value is not None}
    lengths = values.pop("option_length", None)
    data_lengths = (cfg.get("data") or {}).get("option_length")
    if data_lengths is not None:
        lengths = data_lengths
    if lengths == "auto":
        values["option_lengths"] = option_lengths_from_data(dataset_metadata, (cfg.get("data") or {}).get("max_length"))
    elif lengths is not None:
        values["option_lengths"] = option_lengths(list(lengths))
    num_tasks = int(dataset_metadata.get("num_tasks", 0))
    dims = {
        "state_dim": int(dataset_metadata["observation_dim"]),
        "action_dim": int(dataset_metadata["action_dim"]),
        "context_dim": int(dataset_metadata.get("context_dim", 0)),
        "num_tasks": num_tasks if num_tasks > 1 else 0,
    }
    exact = values.get("estimator", TVIModelConfig.estimator) == "exact"
    statistics = (dataset_metadata.get("train_statistics") or {}).get("action")
    if exact and statistics is None:
        raise KeyError("model_config_from_hydra: the dataset metadata has no train_statistics.action, from which "
                       "the exact estimator takes its action scale")
    if statistics is not None:  # every estimator: model.action_units may be per_dim
        std = [float(v) for v in statistics["std"]]
        dims["action_std"] = tuple(std)
        if exact:
            dims["action_rms"] = (sum(v * v for v in std) / len(std)) ** 0.5
    if exact:  # the option score's β and cost are the loss's knobs
        loss = cfg.get("loss") or {}
        values.update({k: float(loss[k]) for k in ("kl_weight", "option_cost") if loss.get(k) is not None})
    return TVIModelConfig.from_dict({**dims, **values})


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"TVIModelConfig.{name} must be an int >= {minimum}, got {value!r}")


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"TVIModelConfig.{name} must be a number > 0, got {value!r}")
