"""BVH motion files: a ``HIERARCHY`` of joints and a ``MOTION`` block of frames.

Each ``ROOT``/``JOINT`` has an ``OFFSET`` (from its parent, in the parent's frame) and
``CHANNELS`` (positions and rotations, in degrees, listed in the order the frame values come);
``End Site`` blocks give end-effector offsets. ``MOTION`` holds ``Frames: N``,
``Frame Time: dt`` and N lines of values. A joint's local rotation is the product of its
rotation channels in the listed order (``Zrotation Xrotation Yrotation`` -> Rz @ Rx @ Ry);
position channels add to the offset. World pose: R = R_parent @ R_local,
p = p_parent + R_parent @ (offset + translation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.kinematics import euler_matrix, forward_kinematics

_CHANNELS = ("xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation")


@dataclass
class BvhMotion:
    """Joint names (End Sites as ``<parent>_end``), parents, offsets, channels and frames."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray  # [J, 3]
    channels: list[tuple[str, ...]]
    frame_time: float
    values: np.ndarray  # [F, total channels]

    def positions(self) -> np.ndarray:
        """World positions [F, J, 3] (file units) of every joint and End Site."""
        frames = self.values.shape[0]
        local = np.broadcast_to(np.eye(3), (frames, len(self.names), 3, 3)).copy()
        offsets = np.broadcast_to(self.offsets, (frames,) + self.offsets.shape).copy()
        col = 0
        for j, chans in enumerate(self.channels):
            v = self.values[:, col : col + len(chans)]
            col += len(chans)
            rot = [i for i, c in enumerate(chans) if c.endswith("rotation")]
            if rot:
                axes = "".join(chans[i][0] for i in rot)
                local[:, j] = euler_matrix(axes, np.deg2rad(v[:, rot]), applied_first=False)
            for i, c in enumerate(chans):
                if c.endswith("position"):
                    offsets[:, j, "xyz".index(c[0])] += v[:, i]
        root_pos = offsets[:, 0]
        pos, _ = forward_kinematics(self.parents, local, offsets, root_pos, offset_after_rotation=False)
        return pos


def parse_bvh(path: str | Path) -> BvhMotion:
    """Parse a BVH file; malformed hierarchy or frame lines raise an error naming the line."""
    file = Path(path)
    if not file.is_file():
        raise DataValidationError(f"{file}: no such BVH file")
    lines = [(i, ln.strip()) for i, ln in enumerate(file.read_text().splitlines(), start=1) if ln.strip()]
    if not lines or lines[0][1].upper() != "HIERARCHY":
        raise DataValidationError(f"{file}: line 1: expected 'HIERARCHY'")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    stack: list[int] = []
    pending: int | None = None
    k = 1
    while k < len(lines):
        lineno, line = lines[k]
        tokens = line.split()
        head = tokens[0].upper()
        where = f"{file}: line {lineno}"
        if head == "MOTION":
            break
        if head in ("ROOT", "JOINT") or (head == "END" and len(tokens) > 1 and tokens[1].upper() == "SITE"):
            if head == "ROOT" and names:
                raise DataValidationError(f"{where}: a second ROOT; expected one skeleton")
            if head != "ROOT" and not stack:
                raise DataValidationError(f"{where}: {head} outside a ROOT block")
            name = f"{names[stack[-1]]}_end" if head == "END" else " ".join(tokens[1:])
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            pending = len(names) - 1
        elif head == "{":
            if pending is None:
                raise DataValidationError(f"{where}: '{{' without a joint")
            stack.append(pending)
            pending = None
        elif head == "}":
            if not stack:
                raise DataValidationError(f"{where}: unbalanced '}}'")
            stack.pop()
        elif head == "OFFSET":
            try:
                offsets[stack[-1]] = [float(t) for t in tokens[1:4]]
            except (ValueError, IndexError):
                raise DataValidationError(f"{where}: OFFSET '{line}'; expected three numbers") from None
        elif head == "CHANNELS":
            chans = tuple(t.lower() for t in tokens[2:])
            if (
                not tokens[1].isdigit()
                or int(tokens[1]) != len(chans)
                or any(c not in _CHANNELS for c in chans)
            ):
                raise DataValidationError(
                    f"{where}: CHANNELS '{line}'; expected a count then names among {_CHANNELS}"
                )
            channels[stack[-1]] = chans
        else:
            raise DataValidationError(f"{where}: unexpected '{tokens[0]}' in HIERARCHY")
        k += 1
    if stack or not names:
        raise DataValidationError(f"{file}: HIERARCHY is empty or has unclosed braces")
    if k >= len(lines):
        raise DataValidationError(f"{file}: no MOTION section")
    try:
        n_frames = int(lines[k + 1][1].split(":", 1)[1])
        frame_time = float(lines[k + 2][1].split(":", 1)[1])
    except (IndexError, ValueError):
        raise DataValidationError(f"{file}: after MOTION expected 'Frames: N' and 'Frame Time: dt'") from None
    width = sum(len(c) for c in channels)
    rows = []
    for lineno, line in lines[k + 3 :]:
        try:
            row = [float(t) for t in line.split()]
        except ValueError:
            raise DataValidationError(
                f"{file}: line {lineno} (frame {len(rows)}): non-numeric value"
            ) from None
        if len(row) != width:
            raise DataValidationError(
                f"{file}: line {lineno} (frame {len(rows)}): {len(row)} values; expected {width} (one per channel)"
            )
        rows.append(row)
    if len(rows) != n_frames:
        raise DataValidationError(f"{file}: 'Frames: {n_frames}' but {len(rows)} frame lines")
    return BvhMotion(
        names, parents, np.array(offsets), channels, frame_time, np.array(rows).reshape(len(rows), width)
    )
