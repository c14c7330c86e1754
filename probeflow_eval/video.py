"""Episode videos as animated GIFs (Pillow, which the simulators already bring; no ffmpeg needed)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20) -> Path:
    """Write ``frames`` (uint8 H x W x 3) to ``path``, atomically."""
    from PIL import Image

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    tmp = path.with_name(path.name + ".tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path
