"""Option bookkeeping: the z-hold, option-length constraints and the exploration schedules.

An *option* starts at every step with ``b_t = 1`` and lasts until the next start. All helpers
take the start flags ``start`` with time as the **last** dimension (``[..., T]`` bool) and are
vectorised over time; the only loop is :func:`constrained_starts`'s walk over *options*
(at most ``ceil(T / min_length)`` iterations, each a batched gather).

Counter convention, shared by q (training) and η (rollouts): ``steps_t`` is the number of steps
the current option has lasted *before* step t; 0 at t = 0 means "no option yet", which forces a
start. With ``m_min``/``m_max`` the option-length bounds, step t is

* forced to start (b = 1) when ``steps_t == 0`` or ``steps_t >= m_max``,
* forced to continue (b = 0) when ``0 < steps_t < m_min``,
* free (b drawn from the Bernoulli head) otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

FREE = -1  # force code of a free step; 0 / 1 are forced values


def start_positions(start: Tensor) -> Tensor:
    """Index of the step where the option covering each step began (``[..., T]`` int64)."""
    t = torch.arange(start.shape[-1], device=start.device)
    return torch.where(start.bool(), t, torch.zeros_like(t)).cummax(-1).values


def option_index(start: Tensor) -> Tensor:
    """Ordinal of the option covering each step (``cumsum(b) - 1``; ``[..., T]`` int64)."""
    return start.long().cumsum(-1) - 1


def steps_in_option(start: Tensor) -> Tensor:
    """The counter ``steps_t`` (see module doc) for every step, from the start flags."""
    pos = start_positions(start)
    t = torch.arange(start.shape[-1], device=start.device)
    steps = t - pos.roll(1, -1)
    steps[..., 0] = 0
    return steps


def hold(values: Tensor, start: Tensor) -> Tensor:
    """Hold ``values`` (``[..., T, D]``) constant within options: step t gets the value at its
    option's first step. This is the z-hold, as one gather (no loop over time)."""
    idx = start_positions(start).unsqueeze(-1).expand_as(values)
    return values.gather(-2, idx)


def termination_force(steps: Tensor, min_length: int, max_length: int | None) -> Tensor:
    """Force code per step from the counter: ``FREE`` (-1), 0 (must continue) or 1 (must start)."""
    force = torch.full_like(steps, FREE)
    force = torch.where(steps < min_length, torch.zeros_like(steps), force)
    must_start = steps == 0
    if max_length is not None:
        must_start = must_start | (steps >= max_length)
    return torch.where(must_start, torch.ones_like(steps), force)


def constrained_starts(decision: Tensor, min_length: int = 1, max_length: int | None = None) -> Tensor:
    """Start flags obeying the length bounds, from per-step free decisions ``decision`` [..., T].

    At a free step the start flag equals ``decision``; forced steps ignore it. Construction: for
    every step s, ``next(s)`` = the first step in ``[s + m_min, s + m_max)`` whose decision is 1,
    else ``s + m_max`` (one ``unfold`` + ``argmax``); then the starts are the orbit of step 0
    under ``next``, walked once per option (not per step) on the whole batch.
    """
    _check_lengths(min_length, max_length)
    T = decision.shape[-1]
    width = T if max_length is None else max_length
    padded = torch.nn.functional.pad(decision.bool(), (0, width))
    windows = padded.unfold(-1, width, 1)[..., :T, :].clone()  # [..., T, width]: decision[s + d]
    windows[..., :min_length] = False
    forced = torch.ones_like(windows[..., :1])
    offset = torch.cat([windows, forced], -1).to(torch.uint8).argmax(-1)  # first True
    t = torch.arange(T, device=decision.device)
    nxt = (t + offset).clamp(max=T)
    nxt = torch.cat([nxt, torch.full_like(nxt[..., :1], T)], -1)  # sentinel T -> T
    starts = torch.zeros(nxt.shape, dtype=torch.bool, device=decision.device)
    pos = torch.zeros_like(nxt[..., :1])
    for _ in range(math.ceil(T / min_length)):
        starts.scatter_(-1, pos, True)
        pos = nxt.gather(-1, pos)
    return starts[..., :T]


def _check_lengths(min_length: int, max_length: int | None) -> None:
    if min_length < 1:
        raise ValueError(f"min_length must be >= 1, got {min_length}")
    if max_length is not None and max_length < min_length:
        raise ValueError(f"max_length ({max_length}) must be >= min_length ({min_length})")


@dataclass(frozen=True)
class OptionLengths:
    """Bounds on an option's length in steps: no switch before ``min`` steps, one forced at
    ``max`` (``None``: unbounded). q and η share one instance, so they run the same process."""

    min: int
    max: int | None

    def __post_init__(self) -> None:
        for name, value in (("min", self.min), ("max", self.max)):
            if not (isinstance(value, int) and not isinstance(value, bool)) and not (name == "max" and value is None):
                raise TypeError(f"OptionLengths.{name} must be an int{' or None' if name == 'max' else ''}, "
                                f"got {value!r}")
        _check_lengths(self.min, self.max)

    @property
    def upper(self) -> int:
        """``max``, or ``2 * min`` when unbounded: π's phase horizon and the longest random
        pretraining segment."""
        return self.max if self.max is not None else 2 * self.min


class LinearSchedule:
    """Linear interpolation from ``start`` to ``end`` over ``num_steps`` (epochs), then flat.

    ``EpsilonSchedule`` is the paper's ε (0.3 → 0.05 over 30 epochs); set it on q with
    ``q.epsilon = schedule(epoch)``.
    """

    def __init__(self, start: float, end: float, num_steps: int) -> None:
        if num_steps < 0:
            raise ValueError(f"num_steps must be >= 0, got {num_steps}")
        self.start, self.end, self.num_steps = float(start), float(end), int(num_steps)

    def __call__(self, step: int) -> float:
        if self.num_steps == 0 or step >= self.num_steps:
            return self.end
        frac = max(step, 0) / self.num_steps
        return self.start + (self.end - self.start) * frac


class EpsilonSchedule(LinearSchedule):
    """The ε exploration schedule (ε-greedy on b, ε-scaled z noise); paper: 0.3 → 0.05 / 30."""

    def __init__(self, start: float = 0.3, end: float = 0.05, num_epochs: int = 30) -> None:
        super().__init__(start, end, num_epochs)


class WarmupSchedule:
    """A step schedule: ``initial`` for the first ``warmup_steps`` epochs, then ``final``.

    Used for the option-likelihood weight (paper: 0.01 early, then 1).
    """

    def __init__(self, initial: float = 0.01, final: float = 1.0, warmup_steps: int = 10) -> None:
        self.initial, self.final, self.warmup_steps = float(initial), float(final), int(warmup_steps)

    def __call__(self, step: int) -> float:
        return self.initial if step < self.warmup_steps else self.final
