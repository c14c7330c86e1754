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

from probeflow_eval.core.errors import Cancelled, PolicyFailure, SimulationDiverged
from probeflow_eval.results.records import EpisodeRecord


class ChunkStatsLike(Protocol):
    encoder_ms: float
    solver_ms: float
    total_ms: float
    nfe: float
    steps: float
    calls: int
    similarity: float


class Policy(Protocol):
    chunk_stats: list[ChunkStatsLike]

    def reset(self, seed: int | None = None, task: str | None = None) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


class EpisodeCancelled(Cancelled):
    """The run is stopping (Ctrl-C, SIGTERM): the episode in flight is dropped, not recorded."""


def episode_seed(seed: int, episode: int) -> int:
    """Scene and noise seed of episode ``episode`` under evaluation seed ``seed`` (below the demo seeds)."""
    if not 0 <= episode < 1000 or not 0 <= seed < 100:
        raise ValueError(f"evaluation seeds are 0..99 and episodes 0..999, got seed={seed}, episode={episode}")
    return seed * 1000 + episode


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def run_episode(
    env: Any,
    policy: Policy,
    *,
    suite: str,
    task: str,
    seed: int,
    episode: int,
    solver: str,
    on_frame: Callable[[np.ndarray], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    realtime: Any = None,
) -> EpisodeRecord:
    """One episode. What its exceptions mean is ``probeflow_eval.core.errors``' rule: a :class:`PolicyFailure` is a
    counted failure (``failure`` says why), any other exception a machine error (``error``, in no rate).

    ``on_frame``, if given, receives ``env.render()`` after the reset and after every step (for videos).
    ``should_stop`` is polled before every step and by the policy between velocity calls; when it says yes
    the episode raises :class:`EpisodeCancelled`. ``realtime`` (a :class:`~probeflow_eval.run.realtime.RealTime`)
    runs the real-time loop instead, and the record gets ``chunk_delay``.
    """
    scene, name = episode_seed(seed, episode), f"{task} seed {seed} episode {episode} under {solver}"
    started, tally, error, failure = time.perf_counter(), Tally(), None, None
    delays: list[int] = []
    if should_stop is not None and hasattr(policy, "should_stop"):
        policy.should_stop = should_stop  # a long solve (RK45 on a VLA, many steps) is cancelled mid-chunk too
    try:
        policy.reset(seed=scene, task=task)
        if realtime is None:
            _roll(env, policy, tally, scene, name, on_frame, should_stop)
        else:
            _roll_realtime(env, policy, tally, scene, name, on_frame, should_stop, realtime, delays)
    except Cancelled as err:
        raise EpisodeCancelled(name) from err
    except PolicyFailure as err:  # the policy's doing: a counted failure, with the reason
        failure = f"{type(err).__name__}: {err}"
    except Exception as err:  # noqa: BLE001 - a machine fault is recorded as an error, not an outcome
        error = f"{type(err).__name__}: {err}"
    return record_of(
        policy.chunk_stats,
        suite=suite,
        task=task,
        seed=seed,
        episode=episode,
        solver=solver,
        **tally.outcome(failed=error is not None or failure is not None),
        wall_s=time.perf_counter() - started,
        error=error,
        failure=failure,
        chunk_delay=tuple(delays),
    )


@dataclasses.dataclass
class Tally:
    """What an episode got to before it ended or raised."""

    steps: int = 0
    success: bool = False  #: complete at some step so far (``success_once``)
    success_now: bool = False  #: complete at the last step taken (``success_at_end`` once the episode ends)
    env_time: float = 0.0
    sum_reward: float = 0.0
    max_reward: float = math.nan

    def observe(self, reward: Any, info: dict[str, Any]) -> None:
        """Count one env step's reward and success (every loop's step, batched or not, goes through here)."""
        self.steps += 1
        self.success_now = bool(info.get("is_success", False))
        self.success = self.success or self.success_now
        reward = float(reward)
        self.sum_reward += reward
        self.max_reward = reward if math.isnan(self.max_reward) else max(self.max_reward, reward)

    def outcome(self, *, failed: bool) -> dict[str, Any]:
        """The record's outcome fields; a policy failure or a machine error is no success, whatever came before."""
        return {
            "success": self.success and not failed,
            "success_once": self.success and not failed,
            "success_at_end": self.success_now and not failed,
            "env_steps": self.steps,
            "env_ms": 1e3 * self.env_time / max(self.steps, 1),
            "sum_reward": self.sum_reward if self.steps else math.nan,
            "max_reward": self.max_reward,
        }


def _roll(
    env: Any,
    policy: Policy,
    tally: Tally,
    scene: int,
    name: str,
    on_frame: Callable[[np.ndarray], None] | None,
    should_stop: Callable[[], bool] | None,
) -> None:
    """Reset and step until the episode ends, counting into ``tally``; raises what the env or policy raise."""
    obs, info = env.reset(seed=scene)
    instruction = info.get("instruction")  # what the env states (the protocol's); a VLA reads it with the obs
    if on_frame is not None:
        on_frame(env.render())
    while True:
        if should_stop is not None and should_stop():
            raise EpisodeCancelled(name)
        obs, done = env_step(
            env, policy.act(obs if instruction is None else {**obs, "instruction": instruction}), tally, on_frame
        )
        if done:
            return


def env_step(
    env: Any, action: np.ndarray, tally: Tally, on_frame: Callable[[np.ndarray], None] | None
) -> tuple[dict[str, Any], bool]:
    """One env step counted into ``tally``: (the observation, whether the episode ended)."""
    t0 = time.perf_counter()
    obs, reward, terminated, truncated, info = env.step(action)
    tally.env_time += time.perf_counter() - t0
    tally.observe(reward, info)
    if on_frame is not None:
        on_frame(env.render())
    if not np.all(np.isfinite(obs["state"])):
        raise SimulationDiverged(f"the simulator returned a non-finite state at step {tally.steps}")
    return obs, bool(terminated or truncated)


def _roll_realtime(
    env: Any,
    policy: Policy,
    tally: Tally,
    scene: int,
    name: str,
    on_frame: Callable[[np.ndarray], None] | None,
    should_stop: Callable[[], bool] | None,
    realtime: Any,
    delays: list[int],
) -> None:
    """As :func:`_roll`, under the real-time loop of ``probeflow_eval.run.realtime``; fills ``delays``."""
    from probeflow_eval.run.realtime import Loop, roll_realtime

    obs, info = env.reset(seed=scene)
    instruction = info.get("instruction")  # what the env states; a VLA reads it with the obs
    if on_frame is not None:
        on_frame(env.render())

    def step(action: np.ndarray) -> tuple[dict[str, Any], bool]:
        if should_stop is not None and should_stop():
            raise EpisodeCancelled(name)
        return env_step(env, action, tally, on_frame)

    loop = Loop(realtime, policy, lambda o: o if instruction is None else {**o, "instruction": instruction}, step, obs)
    loop.delays = delays
    roll_realtime(loop)


def record_of(stats: list[ChunkStatsLike], *, chunk_delay: tuple[int, ...] = (), **fields: Any) -> EpisodeRecord:
    """The record of an episode from its chunks' stats (``run_episode`` and ``run --batch`` both)."""
    batches = tuple(int(getattr(s, "batch", 1)) for s in stats)
    return EpisodeRecord(
        chunk_batch=batches if any(b != 1 for b in batches) else (),
        chunks=len(stats),
        nfe=_mean([s.nfe for s in stats]),
        steps=_mean([s.steps for s in stats]),
        calls=_mean([s.calls for s in stats]),
        similarity=_mean([s.similarity for s in stats]),
        encoder_ms=_mean([s.encoder_ms for s in stats]),
        solver_ms=_mean([s.solver_ms for s in stats]),
        total_ms=_mean([s.total_ms for s in stats]),
        chunk_nfe=tuple(int(s.nfe) for s in stats),
        chunk_steps=tuple(int(s.steps) for s in stats),
        chunk_calls=tuple(int(s.calls) for s in stats),
        chunk_similarity=tuple(float(s.similarity) for s in stats),
        chunk_delay=tuple(chunk_delay),
        **fields,
    )
