"""The ``ray`` backend: units on Ray actors, one policy copy and its envs per actor.

Episodes are submitted one at a time (every solver on it), so records come back, and are flushed, per episode.
Ray restarts a dead actor and retries its task once (``max_restarts`` / ``max_task_retries``); an episode
that fails after that is recorded as errors (no outcome, rerun on resume), and the run goes on. On a stop,
tasks in flight are ended by killing their actors, and a Ray instance this run started is shut down, its
processes with it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from probeflow_eval.results.records import EpisodeRecord, RecordKey
from probeflow_eval.run.config import RunConfig
from probeflow_eval.run.interrupt import Interrupt
from probeflow_eval.run.worker import Emit, Unit, Worker, errored_records


class _Actor:
    def __init__(self, config: RunConfig, run_dir: Path | None) -> None:
        self.worker = Worker(config, run_dir)

    def run(self, unit: Unit, done: frozenset[RecordKey]) -> list[EpisodeRecord]:
        records: list[EpisodeRecord] = []
        self.worker.run(unit, done, records.append)
        return records


class RayBackend:
    def __init__(self, workers: int, run_dir: Path | None = None) -> None:
        self.workers, self.run_dir = workers, run_dir

    def run(self, config: RunConfig, units: list[Unit], done: set[RecordKey], emit: Emit, interrupt: Interrupt) -> None:
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            if os.environ.get("RAY_ADDRESS"):
                ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
            else:  # a local instance, reachable on loopback only
                ray.init(
                    num_cpus=self.workers, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1"
                )
            interrupt.install()  # ray.init puts its own SIGTERM handler (exit 1, no summary) in place of ours
        actors: list[Any] = []
        try:
            self._loop(ray, config, units, done, emit, interrupt, actors)
        finally:
            for actor in actors:  # ends the episodes in flight (actor tasks cannot be force-cancelled)
                ray.kill(actor, no_restart=True)
            if started_here:
                ray.shutdown()

    def _loop(
        self,
        ray: Any,
        config: RunConfig,
        units: list[Unit],
        done: set[RecordKey],
        emit: Emit,
        interrupt: Interrupt,
        actors: list[Any],
    ) -> None:
        actor_cls = ray.remote(num_cpus=1, max_restarts=1, max_task_retries=1)(_Actor)
        actors += [actor_cls.remote(config, self.run_dir) for _ in range(min(self.workers, len(units)) or 1)]
        idle, pending = list(actors), {}
        episodes = [Unit(u.task, u.seed, (e,)) for u in units for e in u.episodes]
        while (episodes or pending) and not interrupt.is_set():
            while idle and episodes:
                actor, unit = idle.pop(), episodes.pop(0)
                pending[actor.run.remote(unit, frozenset(k for k in unit.keys(config) if k in done))] = (actor, unit)
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.2)
            for ref in ready:
                actor, unit = pending.pop(ref)
                idle.append(actor)
                try:
                    records = ray.get(ref)
                except ray.exceptions.RayError as err:
                    if interrupt.is_set():
                        return
                    records = errored_records(config, unit, done, f"ray worker failed: {type(err).__name__}")
                for rec in records:
                    emit(rec)
