"""Reading and writing the demonstration format (see the package docstring)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from probeflow_eval.core._io import make_dir, write_bytes, write_text

FORMAT = "probeflow-demos/1"


@dataclasses.dataclass(frozen=True)
class TaskDemos:
    task: str
    state: np.ndarray  # float32 [T, S]
    action: np.ndarray  # float32 [T, A]
    episode_ends: np.ndarray  # int64 [E]
    success: np.ndarray  # bool [E]
    mode: np.ndarray  # int64 [E]
    seed: np.ndarray  # int64 [E]
    #: ``(name, width)`` per slice of ``state`` when the env names them; kept in meta.json, not in the .npz
    state_layout: list[tuple[str, int]] | None = None

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def episodes(self, only_success: bool = True):
        """Yield ``(state [t, S], action [t, A], mode)`` per episode."""
        for start, end, ok, mode in zip(self.episode_starts, self.episode_ends, self.success, self.mode):
            if ok or not only_success:
                yield self.state[start:end], self.action[start:end], int(mode)


@dataclasses.dataclass(frozen=True)
class DemoDataset:
    root: Path
    meta: dict[str, Any]
    tasks: dict[str, TaskDemos]

    @property
    def state_dim(self) -> int:
        return int(self.meta["state_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.meta["action_dim"])


#: Every member of a task's .npz is stamped with this time, so one collection always gives the same bytes
#: (``np.savez_compressed`` stamps the wall clock): a resumed dataset is byte-identical to an uninterrupted one.
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def task_demos_bytes(demos: TaskDemos) -> bytes:
    """The ``.npz`` of one task, in memory: what ``np.savez_compressed`` writes, with fixed timestamps."""
    arrays = {
        "state": demos.state.astype(np.float32),
        "action": demos.action.astype(np.float32),
        "episode_ends": demos.episode_ends.astype(np.int64),
        "success": demos.success.astype(bool),
        "mode": demos.mode.astype(np.int64),
        "seed": demos.seed.astype(np.int64),
    }
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            zf.writestr(
                zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME),
                member.getvalue(),
                compress_type=zipfile.ZIP_DEFLATED,
            )
    return out.getvalue()


def write_task_demos(root: str | Path, demos: TaskDemos) -> Path:
    """Write one task atomically (a crash never leaves a half-written file under the final name)."""
    path = make_dir(root) / f"{demos.task}.npz"
    with _naming(path):
        return write_bytes(path, task_demos_bytes(demos))


def write_meta(root: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta.json``: a collection writes it last, so a directory holding it is a complete dataset."""
    path = Path(root) / "meta.json"
    with _naming(path):
        return write_text(path, json.dumps({"format": FORMAT, **meta}, indent=2, sort_keys=True) + "\n")


@contextlib.contextmanager
def _naming(path: Path) -> Iterator[None]:
    """A disk error that names no file (``os.write``'s ENOSPC) names ``path``, so its one line says where."""
    try:
        yield
    except OSError as err:
        if err.filename is None and err.errno is not None:
            raise OSError(err.errno, err.strerror or os.strerror(err.errno), str(path)) from None
        raise


def load_dataset(root: str | Path) -> DemoDataset:
    root = Path(root)
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"{root} is not a demonstration dataset: no meta.json (make one with `probeflow-eval collect`)"
        )
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: expected format {FORMAT!r}, got {meta.get('format')!r}")
    tasks = {}
    for task in meta["tasks"]:
        path = root / f"{task}.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{root}: meta.json lists task {task!r} but {path.name} is missing")
        with np.load(path) as z:
            tasks[task] = TaskDemos(
                task=task, **{k: z[k] for k in ("state", "action", "episode_ends", "success", "mode", "seed")}
            )
    return DemoDataset(root=root, meta=meta, tasks=tasks)
