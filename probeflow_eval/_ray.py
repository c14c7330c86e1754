"""The ``ray`` backend: the runner's units on Ray actors, one policy copy and its envs per actor.

Episodes are submitted one at a time (every solver on it), so records come back, and are flushed, per episode.
Ray restarts a dead actor and retries its task once (``max_restarts`` / ``max_task_retries``); an episode
that fails after that is recorded as failed, with the error, and the run goes on.
"""

from __future__ import annotations

import os
from typing import Any

from probeflow_eval.evaluate import RunConfig, Unit, Worker, failed_record


class _Actor:
    def __init__(self, config: RunConfig, video_dir) -> None:
        self.worker = Worker(config, video_dir)

    def run(self, unit: Unit, done: frozenset) -> list[dict[str, Any]]:
        records: list[dict[str, Any]] = []
        self.worker.run(unit, done, records.append)
        return records


def run_on_ray(config: RunConfig, units: list[Unit], done: set[tuple], workers: int, write, video_dir=None) -> None:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(address=os.environ["RAY_ADDRESS"], log_to_driver=False)
        else:  # a local instance, reachable on loopback only
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        actor_cls = ray.remote(num_cpus=1, max_restarts=1, max_task_retries=1)(_Actor)
        actors = [actor_cls.remote(config, video_dir) for _ in range(min(workers, len(units)) or 1)]
        episodes = [Unit(u.task, u.seed, (e,)) for u in units for e in u.episodes]
        idle, pending = list(actors), {}
        frozen = frozenset(done)
        while episodes or pending:
            while idle and episodes:
                actor, unit = idle.pop(), episodes.pop(0)
                pending[actor.run.remote(unit, frozen)] = (actor, unit)
            ready, _ = ray.wait(list(pending), num_returns=1)
            actor, unit = pending.pop(ready[0])
            idle.append(actor)
            try:
                for rec in ray.get(ready[0]):
                    write(rec)
            except ray.exceptions.RayError as err:
                for spec in config.solvers:
                    if (unit.task, unit.seed, unit.episodes[0], spec) not in done:
                        write(failed_record(config, unit, unit.episodes[0], spec, f"ray worker failed: {type(err).__name__}"))
    finally:
        if started_here:
            ray.shutdown()
