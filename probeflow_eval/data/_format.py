"""Reading and writing the demonstration format (see the package docstring)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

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


def write_task_demos(root: str | Path, demos: TaskDemos) -> Path:
    """Write one task atomically (a crash never leaves a half-written file under the final name)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / f"{demos.task}.npz"
    tmp = path.with_suffix(".npz.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(
            fh,
            state=demos.state.astype(np.float32),
            action=demos.action.astype(np.float32),
            episode_ends=demos.episode_ends.astype(np.int64),
            success=demos.success.astype(bool),
            mode=demos.mode.astype(np.int64),
            seed=demos.seed.astype(np.int64),
        )
    os.replace(tmp, path)
    return path


def write_meta(root: str | Path, meta: dict[str, Any]) -> Path:
    path = Path(root) / "meta.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"format": FORMAT, **meta}, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def load_dataset(root: str | Path) -> DemoDataset:
    root = Path(root)
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{root} is not a demonstration dataset: no meta.json (make one with `probeflow-eval collect`)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: expected format {FORMAT!r}, got {meta.get('format')!r}")
    tasks = {}
    for task in meta["tasks"]:
        path = root / f"{task}.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{root}: meta.json lists task {task!r} but {path.name} is missing")
        with np.load(path) as z:
            tasks[task] = TaskDemos(task=task, **{k: z[k] for k in ("state", "action", "episode_ends", "success", "mode", "seed")})
    return DemoDataset(root=root, meta=meta, tasks=tasks)
