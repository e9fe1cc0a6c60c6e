"""Reader of the MIME dataset (Sharma et al. 2018; Baxter demonstrations), source ``mime``.

Layout: ``<root>/<task>/<demo>/joint_angles.txt`` with one Python dict literal per line
(Baxter joint name -> angle in radians, e.g. ``{'left_s0': 0.1, ..., 'head_pan': 0.0}``),
and ``left_gripper.txt`` / ``right_gripper.txt`` with one number per line. Lines are parsed
with :func:`ast.literal_eval` (never ``eval``) and must be a dict of str -> number.

State (16-dim, as in the paper): 7 left-arm joints, 7 right-arm joints (each in Baxter's
order s0, s1, e0, e1, w0, w1, w2), left gripper, right gripper (raw values; the
``rescale_gripper`` transform maps them to [-1, 1]). The task id is the task folder's leading
number when every task folder has one (``1_Pouring`` -> 1, so ids stay stable when only some
tasks are read), else its index in natural order; ``info["task_names"]`` maps them.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np

from tvirl.data.contract import DataValidationError, SourceData, Trajectory
from tvirl.data.readers.common import natural_key, read_items, sorted_names
from tvirl.data.sources import register_source

BAXTER_ARM = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
MIME_JOINTS = tuple(f"{side}_{j}" for side in ("left", "right") for j in BAXTER_ARM)
MIME_NAMES = list(MIME_JOINTS) + ["left_gripper", "right_gripper"]


def parse_joint_angles(file: Path) -> np.ndarray:
    """[T, 14] arm joint angles from a MIME ``joint_angles.txt`` (one dict literal per line)."""
    rows = []
    for lineno, line in enumerate(file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{file}: line {lineno}"
        try:
            value = ast.literal_eval(line.strip())
        except (ValueError, SyntaxError, MemoryError, RecursionError) as err:
            raise DataValidationError(f"{where}: not a Python dict literal ({err})") from err
        if not isinstance(value, dict):
            raise DataValidationError(
                f"{where}: got a {type(value).__name__}; expected a dict of joint name -> angle"
            )
        for key, angle in value.items():
            if not isinstance(key, str):
                raise DataValidationError(f"{where}: key {key!r} is not a joint name string")
            if isinstance(angle, bool) or not isinstance(angle, (int, float)):
                raise DataValidationError(
                    f"{where}: field '{key}' is {angle!r}; expected a number (angle in radians)"
                )
        missing = [j for j in MIME_JOINTS if j not in value]
        if missing:
            raise DataValidationError(f"{where}: missing joint field(s) {missing}")
        rows.append([float(value[j]) for j in MIME_JOINTS])
    if not rows:
        raise DataValidationError(f"{file}: no joint angle lines")
    return np.asarray(rows)


def parse_gripper(file: Path) -> np.ndarray:
    """[T] gripper values from a MIME ``*_gripper.txt`` (one number per line)."""
    if not file.is_file():
        raise DataValidationError(f"{file}: missing gripper file")
    values = []
    for lineno, line in enumerate(file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values.append(float(line.strip()))
        except ValueError:
            raise DataValidationError(
                f"{file}: line {lineno}: '{line.strip()}' is not a number (gripper value)"
            ) from None
    return np.asarray(values)


def _task_ids(task_dirs: list[str]) -> dict[str, int]:
    leading = [re.match(r"^(\d+)", name) for name in task_dirs]
    if task_dirs and all(leading):
        return {name: int(m.group(1)) for name, m in zip(task_dirs, leading)}
    return {name: i for i, name in enumerate(sorted(task_dirs, key=natural_key))}


@register_source("mime")
def read_mime(path: str, strict: bool = True, truncate_to_shortest: bool = False) -> SourceData:
    """Read MIME demos under ``path`` (the dataset root, one task folder or one demo folder)."""
    root = Path(path)
    if not root.is_dir():
        raise DataValidationError(f"{root}: not a folder; expected the MIME <task>/<demo>/ layout")
    demo_dirs = [p.parent for p in root.rglob("joint_angles.txt")]
    if not demo_dirs:
        raise DataValidationError(f"{root}: no <task>/<demo>/joint_angles.txt files")
    demo_dirs = [root / rel for rel in sorted_names(str(d.relative_to(root)) for d in demo_dirs)]
    tasks = _task_ids(sorted({d.parent.name for d in demo_dirs}))

    def read_one(demo: Path) -> Trajectory:
        joints = parse_joint_angles(demo / "joint_angles.txt")
        grips = [parse_gripper(demo / f"{side}_gripper.txt") for side in ("left", "right")]
        lengths = [len(joints)] + [len(g) for g in grips]
        if len(set(lengths)) > 1:
            if not truncate_to_shortest:
                raise DataValidationError(
                    f"{demo}: joint_angles.txt, left_gripper.txt, right_gripper.txt have "
                    f"{lengths} lines; expected equal lengths (or truncate_to_shortest=true)"
                )
            n = min(lengths)
            joints, grips = joints[:n], [g[:n] for g in grips]
        state = np.concatenate([joints, grips[0][:, None], grips[1][:, None]], axis=1)
        return Trajectory(
            observation=state.astype(np.float32), task=tasks[demo.parent.name], source=str(demo)
        )

    skipped: list[str] = []
    trajs = read_items(demo_dirs, read_one, strict, skipped, desc="MIME demos")
    if not trajs:
        raise DataValidationError(f"{root}: no readable demonstrations (skipped: {skipped})")
    info = {
        "source": "mime",
        "path": str(root),
        "observation_names": MIME_NAMES,
        "task_names": {str(v): k for k, v in tasks.items()},
        "actions": "none recorded (use state differences)",
        "context": "unavailable: MIME records no object state",
        "frame_rate_hz": None,
    }
    return SourceData(trajectories=trajs, info=info, skipped=skipped)
