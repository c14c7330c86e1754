"""Run a policy on an env for one seeded episode and return its record. Nothing here writes files.

Episode ``e`` of evaluation seed ``s`` uses the scene seed ``episode_seed(s, e)`` for the env AND for the
policy's initial noise, so every solver evaluated on it sees the same scene and the same noise draws; any
difference between solvers comes from the solver alone.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np


class ChunkStatsLike(Protocol):
    encoder_ms: float
    solver_ms: float
    total_ms: float
    nfe: float
    steps: float
    similarity: float


class Policy(Protocol):
    chunk_stats: list[ChunkStatsLike]

    def reset(self, seed: int | None = None, task: str | None = None) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


def episode_seed(seed: int, episode: int) -> int:
    """Scene and noise seed of episode ``episode`` under evaluation seed ``seed`` (below the demo seeds)."""
    if not 0 <= episode < 1000 or not 0 <= seed < 100:
        raise ValueError(f"evaluation seeds are 0..99 and episodes 0..999, got seed={seed}, episode={episode}")
    return seed * 1000 + episode


@dataclasses.dataclass
class EpisodeRecord:
    suite: str
    task: str
    seed: int
    episode: int
    solver: str
    success: bool
    env_steps: int
    chunks: int
    nfe: float  # mean per chunk
    steps: float  # mean per chunk
    similarity: float  # mean per chunk (NaN without a probe)
    encoder_ms: float  # mean per chunk
    solver_ms: float
    total_ms: float
    env_ms: float  # mean per env step
    wall_s: float
    error: str | None = None
    chunk_nfe: list[int] = dataclasses.field(default_factory=list)
    chunk_steps: list[int] = dataclasses.field(default_factory=list)
    chunk_similarity: list[float] = dataclasses.field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in dataclasses.asdict(self).items()}


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def run_episode(env: Any, policy: Policy, *, suite: str, task: str, seed: int, episode: int, solver: str,
                on_frame: Callable[[np.ndarray], None] | None = None) -> EpisodeRecord:
    """One episode; an env or policy error is recorded in ``error`` (the episode counts as a failure).

    ``on_frame``, if given, receives ``env.render()`` after the reset and after every step (for videos).
    """
    scene = episode_seed(seed, episode)
    started = time.perf_counter()
    env_time, steps, success, error = 0.0, 0, False, None
    policy.reset(seed=scene, task=task)
    try:
        obs, info = env.reset(seed=scene)
        if on_frame is not None:
            on_frame(env.render())
        while True:
            action = policy.act(obs)
            t0 = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            env_time += time.perf_counter() - t0
            steps += 1
            if on_frame is not None:
                on_frame(env.render())
            success = success or bool(info.get("is_success", False))
            if not np.all(np.isfinite(obs["state"])):
                raise FloatingPointError(f"the simulator returned a non-finite state at step {steps}")
            if terminated or truncated:
                break
    except Exception as err:  # noqa: BLE001 - a failing episode is data, the run goes on
        error = f"{type(err).__name__}: {err}"
        success = False
    stats = list(policy.chunk_stats)
    return EpisodeRecord(
        suite=suite, task=task, seed=seed, episode=episode, solver=solver, success=success, env_steps=steps,
        chunks=len(stats),
        nfe=_mean([s.nfe for s in stats]), steps=_mean([s.steps for s in stats]),
        similarity=_mean([s.similarity for s in stats]),
        encoder_ms=_mean([s.encoder_ms for s in stats]), solver_ms=_mean([s.solver_ms for s in stats]),
        total_ms=_mean([s.total_ms for s in stats]), env_ms=1e3 * env_time / max(steps, 1),
        wall_s=time.perf_counter() - started, error=error,
        chunk_nfe=[int(s.nfe) for s in stats], chunk_steps=[int(s.steps) for s in stats],
        chunk_similarity=[float(s.similarity) for s in stats],
    )
