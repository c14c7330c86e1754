"""Episode videos as animated GIFs (Pillow, which the simulators already bring; no ffmpeg needed)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from probeflow_eval.core._io import make_dir, write_bytes

#: the folder of a run directory that ``run --videos`` writes its GIFs into
VIDEOS = "videos"


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20, *, root: Path | None = None) -> Path:
    """Write ``frames`` (uint8 H x W x 3) to ``path``, atomically and never through a link.

    ``root``: the output ``path`` lies in (a run directory; default: ``path``'s folder): no folder below it may be
    a link. The GIF is encoded in memory and handed to :func:`probeflow_eval.core._io.write_bytes`, so a full disk
    leaves neither a half GIF nor a temporary file behind.
    """
    from PIL import Image

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    make_dir(Path(path).parent, root=root)
    return write_bytes(path, buffer.getvalue(), root=root)
