"""Helpers shared by the readers: numeric demo ordering and the strict / skip policy."""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Iterable
from typing import TypeVar

from tqdm import tqdm

from tvirl.data.contract import DataValidationError, Trajectory, validate_trajectory

T = TypeVar("T")


def natural_key(name: str) -> tuple:
    """Sort key that orders ``demo_2`` before ``demo_10`` (numbers compared as numbers)."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if p.isdigit() else p for p in parts)


def sorted_names(names: Iterable[str]) -> list[str]:
    """Names in natural (numeric-aware) order."""
    return sorted(names, key=natural_key)


def read_items(
    items: Iterable[T],
    read_one: Callable[[T], Trajectory],
    strict: bool,
    skipped: list[str],
    describe: Callable[[T], str] = str,
    require_action: bool = False,
    desc: str = "reading",
) -> list[Trajectory]:
    """Read every item; a bad one raises (``strict``) or is skipped with a warning.

    Each trajectory is checked with :func:`validate_trajectory` (actions may be absent:
    a later ``state_difference_actions`` transform derives them). Under ``strict=False``
    the reason is appended to ``skipped`` as ``"<item>: <reason>"``. A progress bar is shown
    on interactive terminals (the ``tvirl-data build`` converter).
    """
    out: list[Trajectory] = []
    for item in tqdm(list(items), desc=desc, unit="demo", leave=False, disable=None):
        try:
            traj = read_one(item)
            validate_trajectory(traj, require_action=require_action)
        except DataValidationError as err:
            if strict:
                raise
            reason = f"{describe(item)}: {err}"
            warnings.warn(f"skipping bad demonstration: {reason}", stacklevel=3)
            skipped.append(reason)
            continue
        out.append(traj)
    return out
