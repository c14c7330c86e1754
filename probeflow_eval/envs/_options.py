"""Env options: each declared once, as a typed dataclass field with a default and one line of help.

``make_env(suite, task, **options)`` turns its keywords into the suite's ``Options`` (``Suite.Options``), which
checks every value in ``__post_init__``; the simulator adapters and the wrappers read the checked object.
No simulator is imported here, so options are checked before any is.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from probeflow_eval.core._checks import is_int

RENDER_MODES = (None, "rgb_array")


def option(default: Any, doc: str) -> Any:
    """A typed env option: a dataclass field with a default and one line of help."""
    return dataclasses.field(default=default, metadata={"doc": doc})


def check_seed(seed: Any) -> None:
    if seed is not None and not (is_int(seed) and seed >= 0):
        raise ValueError(f"seed must be None or an int >= 0, got {seed!r}")


def _image_size(value: Any) -> tuple[int, int]:
    size = (value, value) if is_int(value) else tuple(value) if isinstance(value, (tuple, list)) else ()
    if len(size) != 2 or not all(is_int(s) and s > 0 for s in size):
        raise ValueError(f"image_size must be a positive int or (height, width), got {value!r}")
    return int(size[0]), int(size[1])


def check_bool(options: Any, *names: str) -> None:
    for name in names:
        if not isinstance(getattr(options, name), bool):
            raise ValueError(f"{name} must be True or False, got {getattr(options, name)!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvOptions:
    """What every suite takes. ``image_size`` is stored as ``(height, width)``."""

    pixels: bool = option(False, "add a camera image under obs['pixels'] (off by default: it costs a render per step)")
    image_size: int | tuple[int, int] = option(128, "image height and width: an int or (height, width)")
    max_episode_steps: int | None = option(None, "truncate after this many steps; None: the suite's own limit")
    terminate_on_success: bool = option(True, "end the episode at the first success")
    render_mode: str | None = option(None, "None or 'rgb_array' (render() returns the camera image, e.g. for videos)")
    instruction: str | None = option(None, "the instruction the env states (info['instruction']); None: the suite's")

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", _image_size(self.image_size))
        steps = self.max_episode_steps
        if steps is not None and not (is_int(steps) and steps >= 1):
            raise ValueError(f"max_episode_steps must be an int >= 1 (or None: the suite's own limit), got {steps!r}")
        check_bool(self, "pixels", "terminate_on_success")
        if self.instruction is not None and not (isinstance(self.instruction, str) and self.instruction.strip()):
            raise ValueError(f"instruction must be None or a non-empty string, got {self.instruction!r}")
        if self.render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {self.render_mode!r}")

    @classmethod
    def docs(cls) -> dict[str, str]:
        """Option name -> its one line of help, in declaration order."""
        return {f.name: f.metadata["doc"] for f in dataclasses.fields(cls)}
