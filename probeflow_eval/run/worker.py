"""Units of work and the worker that runs them: one policy copy and one env per task, built once, reused.

:func:`serve` is the body of a worker *process* (the process-pool backend): it takes units over a pipe,
sends records back as episodes end, cancels the episode in flight when told to stop, and exits by itself
when its parent dies (the pipe's end-of-file, and on Linux ``PR_SET_PDEATHSIG`` too), so no worker ever
outlives its run.
"""

from __future__ import annotations

import dataclasses
import functools
import queue
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from probeflow_eval.core._process import die_with_parent, listen, worker_signals
from probeflow_eval.results.records import EpisodeRecord, RecordKey
from probeflow_eval.run.config import RunConfig
from probeflow_eval.run.video import VIDEOS, Clip, keeps, video_name, wants_video, write_clip

Emit = Callable[[EpisodeRecord], None]


@dataclasses.dataclass(frozen=True)
class Unit:
    """A block of work: some episodes of one task under one seed, every solver on each of them."""

    task: str
    seed: int
    episodes: tuple[int, ...]

    def keys(self, config: RunConfig) -> list[RecordKey]:
        return [(config.suite, self.task, self.seed, e, spec) for e in self.episodes for spec in config.specs]


def make_units(config: RunConfig, done: set[RecordKey]) -> list[Unit]:
    """One unit per (task, seed), holding the episodes with a solver still to run."""
    units = []
    for task in config.tasks:
        for seed in config.seeds:
            todo = tuple(
                e
                for e in range(config.episodes)
                if any((config.suite, task, seed, e, spec) not in done for spec in config.specs)
            )
            if todo:
                units.append(Unit(task, seed, todo))
    return units


def errored_records(config: RunConfig, unit: Unit, done: Iterable[RecordKey], error: str) -> list[EpisodeRecord]:
    """Records for every episode of ``unit`` not in ``done``: errors (no outcome, rerun on resume), with the reason."""
    done = set(done)
    return [
        EpisodeRecord.errored(suite=s, task=t, seed=seed, episode=e, solver=spec, error=error)
        for s, t, seed, e, spec in unit.keys(config)
        if (s, t, seed, e, spec) not in done
    ]


class Worker:
    """Owns one policy copy and one env per task (built once, reused across episodes); runs units."""

    def __init__(self, config: RunConfig, run_dir: Path | None = None) -> None:
        """``run_dir``: where videos (``--videos``) and recorded chunks (``--record-chunks``) go."""
        from probeflow_eval.envs.protocols import get_protocol
        from probeflow_eval.policies import describe_policy, load_policy, set_single_thread

        set_single_thread()
        self.config = config
        self.protocol = get_protocol(config.protocol)
        self.info = describe_policy(config.policy)
        self.env_options = self.info.env_options_for(config.suite)  # cameras it must see
        self.policy = load_policy(
            config.policy,
            solver=config.solvers[0].solver,
            device=config.device,
            n_action_steps=config.n_action_steps,
            suite=config.suite,
            rename_map={} if self.protocol.rename_map == "empty" else None,
        )
        self.policy.warmup()
        self.envs: dict[tuple[str, bool, int], Any] = {}
        self.video_dir = run_dir / VIDEOS if run_dir is not None and config.videos else None
        self.chunk_dir = run_dir if config.record_chunks else None
        if self.chunk_dir is not None:
            self.policy.recorded_inputs = []

    def _env(self, task: str, video: bool) -> Any:
        return self.slot_env(task, video, 0)

    def slot_env(self, task: str, video: bool, slot: int) -> Any:
        """The env of ``task`` for batch slot ``slot`` (built once; slot 0 is the unbatched episodes' env)."""
        from probeflow_eval.envs import make_env

        if (task, video, slot) not in self.envs:
            extra = {"render_mode": "rgb_array"} if video else {}
            options = self.protocol.env_options(
                self.config.suite, task, self.env_options, any_image_size=self.info.any_image_size
            )
            size = self.protocol.render_size(self.config.suite)
            if video and size is not None and "image_size" not in options:  # no camera: film at the protocol's size
                options["image_size"] = size
            options["max_episode_steps"] = self.config.max_steps  # the protocol's budget unless --max-steps
            options["terminate_on_success"] = self.config.terminate_on_success
            self.envs[task, video, slot] = make_env(self.config.suite, task, **options, **extra)
        return self.envs[task, video, slot]

    def run(
        self, unit: Unit, done: frozenset[RecordKey], emit: Emit, should_stop: Callable[[], bool] = lambda: False
    ) -> None:
        """Every (episode, solver) of ``unit`` not in ``done``; raises EpisodeCancelled when told to stop."""
        c = self.config
        if c.batch > 1:
            return self._run_batched(unit, done, emit, should_stop)
        for episode in unit.episodes:
            for choice in c.solvers:
                if (c.suite, unit.task, unit.seed, episode, choice.spec) not in done:
                    emit(self._episode(unit, episode, choice, should_stop))

    def _run_batched(self, unit: Unit, done: frozenset[RecordKey], emit: Emit, should_stop: Callable[[], bool]) -> None:
        """``--batch B``: each solver's episodes of the unit, B in flight at a time (``run.batched``)."""
        from probeflow_eval.run.batched import BatchedUnit

        c = self.config
        for choice in c.solvers:
            todo = [e for e in unit.episodes if (c.suite, unit.task, unit.seed, e, choice.spec) not in done]
            if not todo:
                continue
            self.policy.solver = choice.solver
            if self.chunk_dir is not None:
                self.policy.recorded_inputs = None  # each slot keeps its own rows
            batched = BatchedUnit(self, unit.task, unit.seed, choice.spec, c.batch, should_stop)

            def finish(slot: Any, rec: EpisodeRecord, choice: Any = choice) -> None:
                emit(self._files(unit, slot.episode, choice, rec, slot.frames, slot.inputs))

            batched.run(todo, lambda e: self._wants_video(unit, e), finish)

    def _wants_video(self, unit: Unit, episode: int) -> bool:
        c = self.config
        return self.video_dir is not None and wants_video(c.videos, unit.seed, c.seeds[0], episode)

    def clip(self, env: Any) -> Clip:
        """A new episode video at the env's own frame rate (its ``render_fps``: the simulator's control rate)."""
        return Clip(self.config.video_format, int(env.metadata.get("render_fps", 20)))

    def _episode(self, unit: Unit, episode: int, choice: Any, should_stop: Callable[[], bool]) -> EpisodeRecord:
        """One episode and the files that go with its record; a failed write makes the record an error."""
        from probeflow_eval.run.episode import run_episode

        c = self.config
        video = self._wants_video(unit, episode)
        self.policy.solver = choice.solver
        errored = functools.partial(
            EpisodeRecord.errored, suite=c.suite, task=unit.task, seed=unit.seed, episode=episode, solver=choice.spec
        )
        try:
            env = self._env(unit.task, video)
        except Exception as err:  # noqa: BLE001 - an env that cannot be built is a machine error, not an outcome
            return errored(error=f"building the env: {type(err).__name__}: {err}")
        clip = self.clip(env) if video else None
        try:
            rec = run_episode(
                env,
                self.policy,
                suite=c.suite,
                task=unit.task,
                seed=unit.seed,
                episode=episode,
                solver=choice.spec,
                on_frame=clip.append if clip is not None else None,
                should_stop=should_stop,
                realtime=c.realtime,
            )
        except BaseException:  # a cancelled episode: its clip is dropped, and released now
            if clip is not None:
                clip.close()
            raise
        return self._files(unit, episode, choice, rec, clip, self.policy.recorded_inputs)

    def _files(
        self, unit: Unit, episode: int, choice: Any, rec: EpisodeRecord, clip: Clip | None, inputs: list | None
    ) -> EpisodeRecord:
        """Write the episode's video and recorded chunks, then return its record (an error if a write failed).

        An episode stopped by a machine error gets no video (it has no outcome, and reruns on resume); under
        ``--videos failures`` a successful one's clip is dropped here, once its outcome is known."""
        try:
            if clip is not None and not rec.is_error and keeps(self.config.videos, rec.success):
                name = video_name(rec.task, rec.seed, rec.episode, rec.solver, rec.success, clip.format.suffix)
                write_clip(self.video_dir / name, clip, root=self.video_dir.parent)
                rec = dataclasses.replace(rec, video=f"{VIDEOS}/{name}")
            if self.chunk_dir is not None:  # before the record: a record on disk always has its chunks
                from probeflow_eval.run.chunks import write_chunks

                write_chunks(self.chunk_dir, rec.key(), inputs)
        except OSError as err:  # a full disk, a failing encoder: the episode's files are missing, so no usable record
            return dataclasses.replace(
                EpisodeRecord.errored(
                    suite=rec.suite,
                    task=rec.task,
                    seed=rec.seed,
                    episode=rec.episode,
                    solver=rec.solver,
                    error=f"writing its files: {type(err).__name__}: {err}",
                ),
                wall_s=rec.wall_s,
            )
        finally:
            if clip is not None:
                clip.close()
        return rec

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


# ------------------------------------------------------------ worker process
def serve(conn: Any, config: RunConfig, run_dir: Path | None, parent: int) -> None:
    """A worker process's main loop. Messages in: ("unit", Unit, done) | ("stop",) | ("exit",).

    Messages out: ("record", EpisodeRecord) | ("unit_done", Unit) | ("error", text).
    """
    from probeflow_eval.core.errors import Cancelled

    stop = threading.Event()
    worker_signals(stop)  # Ctrl-C: the parent decides; SIGTERM to the group: cancel, never stop mid-write
    die_with_parent(parent)
    inbox: queue.Queue = queue.Queue()
    threading.Thread(target=listen, args=(conn, inbox, stop, ("exit",)), daemon=True, name="parent-watch").start()
    try:
        worker = Worker(config, run_dir)
        while (msg := inbox.get())[0] == "unit":
            _, unit, done = msg
            worker.run(unit, done, lambda rec: conn.send(("record", rec)), stop.is_set)
            conn.send(("unit_done", unit))
        worker.close()
    except Cancelled:
        pass
    except Exception as err:  # noqa: BLE001 - reported to the parent, which retries the unit once
        conn.send(("error", f"{type(err).__name__}: {err}"))
        sys.exit(1)
