"""Offscreen frames of a RobosuiteEnv rollout, saved as an animated GIF (Pillow, no ffmpeg needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: int = 20) -> Path:
    """Write RGB uint8 frames [H, W, 3] (e.g. from ``RobosuiteEnv.render_frame``) as a GIF."""
    from PIL import Image

    if not frames:
        raise ValueError(f"{path}: no frames to write")
    shapes = {np.asarray(f).shape for f in frames}
    if len(shapes) != 1 or next(iter(shapes))[-1:] != (3,):
        raise ValueError(f"{path}: frames must all be [H, W, 3]; got shapes {sorted(shapes)}")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    path = Path(path)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
