"""Rotation matrices and forward kinematics over a joint tree, vectorised over frames."""

from __future__ import annotations

import numpy as np


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices about ``axis`` ('x', 'y' or 'z') by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    rows = {
        "x": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        "y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        "z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis.lower()]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def euler_matrix(axes: str, angles: np.ndarray, applied_first: bool = True) -> np.ndarray:
    """[..., 3, 3] rotation from per-axis angles [..., len(axes)] (radians).

    ``applied_first=True`` (ASF/AMC): the rotations are applied in the listed order about
    fixed axes, so ``"xyz"`` gives ``Rz @ Ry @ Rx``. ``applied_first=False`` (BVH channels):
    the matrices multiply in the listed order, ``"zxy"`` gives ``Rz @ Rx @ Ry``.
    """
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for i, axis in enumerate(axes):
        r = axis_rotation(axis, angles[..., i])
        out = r @ out if applied_first else out @ r
    return out


def forward_kinematics(
    parents: list[int],
    local_rot: np.ndarray,
    offsets: np.ndarray,
    root_pos: np.ndarray,
    offset_after_rotation: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """World positions [F, J, 3] and rotations [F, J, 3, 3] of every joint of a tree.

    ``parents[j] < j`` (or -1 for the root, which sits at ``root_pos`` [F, 3]);
    ``local_rot`` is [F, J, 3, 3] and ``offsets`` [J, 3] or [F, J, 3]. A joint is placed at
    ``p_parent + R @ offset`` where R is its own world rotation when ``offset_after_rotation``
    (ASF: a bone's direction turns with the bone) and its parent's otherwise (BVH: the
    offset is fixed in the parent's frame).
    """
    frames, joints = local_rot.shape[:2]
    offsets = np.broadcast_to(offsets, (frames, joints, 3))
    pos = np.zeros((frames, joints, 3))
    rot = np.zeros((frames, joints, 3, 3))
    for j, parent in enumerate(parents):
        if parent < 0:
            rot[:, j] = local_rot[:, j]
            pos[:, j] = root_pos
            continue
        if parent >= j:
            raise ValueError(f"joint {j} has parent {parent}; expected parents before children")
        rot[:, j] = rot[:, parent] @ local_rot[:, j]
        frame = rot[:, j] if offset_after_rotation else rot[:, parent]
        pos[:, j] = pos[:, parent] + np.einsum("fab,fb->fa", frame, offsets[:, j])
    return pos, rot
