"""Episode videos (``run --videos N|all|failures``): which episodes get one, how a clip is encoded, and its name.

A :class:`Clip` takes an episode's frames as they are rendered and encodes them as they come (MP4: H.264 through
PyAV, the ``video`` extra; GIF: Pillow, which the simulators already bring), in memory: an MP4 holds the
compressed stream only, so ``--videos failures`` can keep every episode's clip until its outcome is known and drop
the successful ones without holding raw frames. The finished clip is handed to
:func:`probeflow_eval.core._io.write_bytes` (atomic, never through a link), so a full disk leaves neither half a
video nor a temporary file; an encoder that fails mid-episode is reported when the clip is written, as that
write's error. Nothing here decides what an error means for the run: the worker does.
"""

from __future__ import annotations

import dataclasses
import io
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from probeflow_eval.core._checks import is_int
from probeflow_eval.core._io import make_dir, plain_name, write_bytes
from probeflow_eval.core.registry import Registry

#: the folder of a run directory that ``run --videos`` writes into
VIDEOS = "videos"
#: ``--videos`` words besides a count: every episode, or only the failed ones
ALL, FAILURES = "all", "failures"
MAX_VIDEOS = 1000


def parse_videos(raw: Any, _context: Any = None) -> int | str:
    """``--videos`` as given (``"3"``, ``"all"``, ``"failures"``, or an int from a manifest) -> its value."""
    if isinstance(raw, str):
        text = raw.strip()
        if text in (ALL, FAILURES):
            return text
        if re.fullmatch(r"[+-]?\d+", text):
            return int(text)
    return raw  # checked by check_videos, which names what was expected


def check_videos(value: Any) -> None:
    if value in (ALL, FAILURES) or (is_int(value) and 0 <= value <= MAX_VIDEOS):
        return
    raise ValueError(
        f"--videos must be a count in 0..{MAX_VIDEOS} (the first N episodes of the first seed), "
        f"'{ALL}' or '{FAILURES}', got {value!r}"
    )


def wants_video(videos: int | str, seed: int, first_seed: int, episode: int) -> bool:
    """Whether an episode is filmed: a count films the first N episodes of the first seed, ``all`` and
    ``failures`` every episode (``failures`` keeps only the failed ones, see :func:`keeps`)."""
    if videos in (ALL, FAILURES):
        return True
    return bool(videos) and seed == first_seed and episode < int(videos)


def keeps(videos: int | str, success: bool) -> bool:
    return not (videos == FAILURES and success)


def video_name(task: str, seed: int, episode: int, solver: str, success: bool, suffix: str) -> str:
    """``TASK_seedS_epE_SOLVER_{success,failure}.SUFFIX``; the task and the solver's canonical spec in plain
    characters (``euler:n=10`` -> ``euler-n-10``)."""
    outcome = "success" if success else "failure"
    return f"{plain_name(task)}_seed{seed}_ep{episode}_{plain_name(solver)}_{outcome}.{suffix}"


# ------------------------------------------------------------------ encoders
class VideoError(OSError):
    """A clip that could not be encoded (a missing or failing encoder): the worker's file-write error path."""


@dataclasses.dataclass(frozen=True)
class VideoFormat:
    """One container: its file suffix, how to check its encoder is here, and how to start a clip."""

    suffix: str
    check: Callable[[], None]
    encoder: Callable[[int], Any]  #: fps -> an object with ``add(frame)`` and ``finish() -> bytes``


FORMATS: Registry[VideoFormat] = Registry("video format")


def _need_av() -> Any:
    from probeflow_eval.envs import import_optional

    return import_optional("av", extra="video")


class _Mp4:
    """H.264 (yuv420p) in an MP4 container, encoded into memory frame by frame."""

    def __init__(self, fps: int) -> None:
        self.av, self.fps = _need_av(), fps
        self.buffer, self.container, self.stream = io.BytesIO(), None, None

    def add(self, frame: np.ndarray) -> None:
        frame = _even(frame)
        if self.container is None:
            self.container = self.av.open(self.buffer, mode="w", format="mp4")
            self.stream = self.container.add_stream("libx264", rate=self.fps)
            self.stream.height, self.stream.width = frame.shape[:2]
            self.stream.pix_fmt = "yuv420p"
        video_frame = self.av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self.stream.encode(video_frame):
            self.container.mux(packet)

    def finish(self) -> bytes:
        container, self.container = self.container, None
        try:
            for packet in self.stream.encode():  # flush the encoder's delayed frames
                container.mux(packet)
        finally:
            container.close()
        return self.buffer.getvalue()

    def close(self) -> None:
        """Release an unfinished encoder now: PyAV can crash when the garbage collector closes an output container
        that writes into a Python file (seen with av 15.1 under torch), so no clip is ever left to it."""
        if self.container is not None:
            container, self.container = self.container, None
            try:
                container.close()
            except Exception:  # noqa: BLE001 - a clip being dropped: nothing of it is wanted
                pass


def _even(frame: np.ndarray) -> np.ndarray:
    """yuv420p needs an even height and width: an odd one gets its last row / column repeated."""
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


class _Gif:
    """An animated GIF (Pillow): the frames are kept, then written in one go."""

    def __init__(self, fps: int) -> None:
        self.fps, self.frames = fps, []

    def add(self, frame: np.ndarray) -> None:
        self.frames.append(frame)

    def finish(self) -> bytes:
        return gif_bytes(self.frames, self.fps)

    def close(self) -> None:
        self.frames = []


def gif_bytes(frames: list[np.ndarray], fps: int) -> bytes:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return buffer.getvalue()


def _check_mp4() -> None:
    """The encoder works here: a two-frame clip is encoded (the wheel's libx264, not just the module)."""
    encoder = _Mp4(20)
    try:
        for value in (0, 255):
            encoder.add(np.full((16, 16, 3), value, np.uint8))
        encoder.finish()
    finally:
        encoder.close()


FORMATS.register("mp4")(VideoFormat("mp4", _check_mp4, _Mp4))
FORMATS.register("gif")(VideoFormat("gif", lambda: None, _Gif))


class Clip:
    """An episode's video while it runs: ``append(frame)`` per rendered frame (what ``on_frame`` and the batched
    slots call), ``data()`` once the episode ended. An encoder error is kept and raised by ``data()``. Whoever
    makes a clip calls ``close()`` when done with it, written or dropped."""

    def __init__(self, format: str, fps: int) -> None:
        self.format = FORMATS.get(format)
        self.frames, self.error = 0, None
        self.encoder = self.format.encoder(int(fps))

    def append(self, frame: np.ndarray) -> None:
        if self.error is not None:
            return
        try:
            self.encoder.add(np.asarray(frame, dtype=np.uint8))
            self.frames += 1
        except Exception as err:  # noqa: BLE001 - the episode goes on; the clip's write reports it
            self.error = err

    def data(self) -> bytes:
        if self.error is None and not self.frames:
            self.error = ValueError("no frames were rendered")
        if self.error is None:
            try:
                return self.encoder.finish()
            except Exception as err:  # noqa: BLE001 - reported below, as the write's error
                self.error = err
        raise VideoError(f"encoding the {self.format.suffix} video: {type(self.error).__name__}: {self.error}")

    def close(self) -> None:
        self.encoder.close()


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20, *, root: Path | None = None) -> Path:
    """Write ``frames`` (uint8 H x W x 3) to ``path`` in the format its suffix names, atomically and never through a
    link. ``root``: the output ``path`` lies in (a run directory; default: ``path``'s folder): no folder below it
    may be a link."""
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    clip = Clip(Path(path).suffix.lstrip(".").lower(), fps)
    try:
        for frame in frames:
            clip.append(frame)
        return write_clip(path, clip, root=root)
    finally:
        clip.close()


def write_clip(path: Path, clip: Clip, *, root: Path | None = None) -> Path:
    data = clip.data()
    make_dir(Path(path).parent, root=root)
    return write_bytes(path, data, root=root)
