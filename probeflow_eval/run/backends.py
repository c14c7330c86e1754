"""Where units run: in this process, in worker processes, or on Ray actors, behind one small interface.

A backend's ``run(config, units, done, emit, interrupt)`` calls ``emit`` in this (the main) process for
every finished record, as it arrives; it returns when every unit is done or, once ``interrupt`` is set, as
soon as the episodes in flight are cancelled (they are not recorded, so resuming runs them). Records do not
depend on the backend or the number of workers: episode seeds fix scenes and noise.

A unit whose worker dies is retried once in a fresh worker; after that its missing episodes are recorded as
errors (``probeflow_eval.core.errors``: no outcome, in no rate, rerun on resume). Nothing is recorded once the run
is stopping.
"""

from __future__ import annotations

import collections
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from probeflow_eval.core._process import WorkerSlot, reap
from probeflow_eval.core.registry import Registry
from probeflow_eval.results.records import RecordKey
from probeflow_eval.run.config import RunConfig
from probeflow_eval.run.interrupt import Interrupt
from probeflow_eval.run.worker import Emit, Unit, Worker, errored_records, serve

#: Seconds a stopping worker gets to cancel its episode and exit before it is killed.
STOP_GRACE_S = 5.0


class Backend(Protocol):
    def run(
        self, config: RunConfig, units: list[Unit], done: set[RecordKey], emit: Emit, interrupt: Interrupt
    ) -> None: ...


#: name -> factory(workers, run_dir) -> Backend (run_dir: where workers put videos and recorded chunks)
BACKENDS: Registry[Callable[[int, Path | None], Backend]] = Registry("backend")


def make_backend(name: str, workers: int, run_dir: Path | None = None) -> Backend:
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if name not in BACKENDS:
        raise ValueError(f"unknown --backend {name!r}; expected one of: {', '.join(BACKENDS.names())}")
    return BACKENDS.get(name)(workers, run_dir)


@BACKENDS.register("local")
def _local(workers: int, run_dir: Path | None) -> Backend:
    return SerialBackend(run_dir) if workers == 1 else ProcessBackend(workers, run_dir)


@BACKENDS.register("ray")
def _ray(workers: int, run_dir: Path | None) -> Backend:
    from probeflow_eval.envs import import_optional

    import_optional("ray", extra="ray")
    from probeflow_eval.run._ray import RayBackend

    return RayBackend(workers, run_dir)


class SerialBackend:
    """Every unit in this process, one after another (the episode in flight is cancelled at its next step)."""

    def __init__(self, run_dir: Path | None = None, worker: Worker | None = None) -> None:
        self.run_dir = run_dir
        self.worker = worker  #: a worker already built for this config (the run's preflight), used once

    def run(self, config: RunConfig, units: list[Unit], done: set[RecordKey], emit: Emit, interrupt: Interrupt) -> None:
        from probeflow_eval.run.episode import EpisodeCancelled

        worker, self.worker = self.worker, None
        if not units:
            if worker is not None:
                worker.close()
            return
        worker = worker or Worker(config, self.run_dir)
        try:
            for unit in units:
                if interrupt.is_set():
                    return
                worker.run(unit, frozenset(done), emit, interrupt.is_set)
        except EpisodeCancelled:
            return
        finally:
            worker.close()


class _Slot(WorkerSlot):
    """One worker process, its pipe, and the unit it is running (None: idle)."""

    def __init__(self, ctx: Any, config: RunConfig, run_dir: Path | None) -> None:
        super().__init__(ctx, serve, config, run_dir)
        self.unit: Unit | None = None
        self.error: str | None = None

    def give(self, unit: Unit, done: set[RecordKey], config: RunConfig) -> None:
        self.unit = unit  # kept if the send fails: the worker is gone, and its unit is retried as for any death
        self.tell("unit", unit, frozenset(k for k in unit.keys(config) if k in done))


class ProcessBackend:
    """Units in ``workers`` spawned processes (one torch thread each), fed over pipes."""

    def __init__(self, workers: int, run_dir: Path | None = None) -> None:
        self.workers, self.run_dir = workers, run_dir

    def run(self, config: RunConfig, units: list[Unit], done: set[RecordKey], emit: Emit, interrupt: Interrupt) -> None:
        import multiprocessing as mp

        if len(units) <= 1:  # one unit: a process would only add its start-up
            return SerialBackend(self.run_dir).run(config, units, done, emit, interrupt)
        ctx = mp.get_context("spawn")
        todo = collections.deque(units)
        slots: list[_Slot] = []
        interrupt.on_hard_stop(lambda: [s.process.kill() for s in slots])
        attempts: collections.Counter[Unit] = collections.Counter()
        try:
            while len(slots) < min(self.workers, len(units)):
                slots.append(_Slot(ctx, config, self.run_dir))
            while not interrupt.is_set() and (todo or any(s.unit for s in slots)):
                for slot in slots:
                    if slot.unit is None and todo:
                        slot.give(todo.popleft(), done, config)
                self._pump(slots, emit)
                if interrupt.is_set():  # stopping: a worker that died now is not retried, nor its unit recorded
                    break
                for slot in [s for s in slots if not s.process.is_alive()]:
                    slots.remove(slot)
                    if self._retry(config, slot, todo, attempts, done, emit) and len(slots) < self.workers:
                        slots.append(_Slot(ctx, config, self.run_dir))
        finally:
            self._stop(slots, emit, interrupt)

    @staticmethod
    def _pump(slots: list[_Slot], emit: Emit, timeout: float = 0.2) -> None:
        """Handle every message the workers have sent, waiting up to ``timeout`` for the first."""
        from multiprocessing.connection import wait

        by_conn = {s.conn: s for s in slots if not s.conn.closed}
        for conn in wait(list(by_conn), timeout=timeout):
            slot = by_conn[conn]
            while not conn.closed and conn.poll():
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError):
                    conn.close()
                    break
                if kind == "record":
                    emit(payload)
                elif kind == "unit_done":
                    slot.unit = None
                elif kind == "error":
                    slot.error = payload

    def _retry(
        self,
        config: RunConfig,
        dead: _Slot,
        todo: collections.deque,
        attempts: collections.Counter,
        done: set[RecordKey],
        emit: Emit,
    ) -> bool:
        """A worker died: queue its unit once more, or record what is missing as errors. True: work remains."""
        self._pump([dead], emit, timeout=0)  # records it sent before dying
        dead.process.join()
        dead.conn.close()
        unit, error = dead.unit, dead.error or f"worker exited with code {dead.process.exitcode}"
        if unit is not None:
            attempts[unit] += 1
            if attempts[unit] == 1:
                print(
                    f"warning: a worker died ({error}) running {unit.task} seed {unit.seed}; retrying its unit once "
                    "in a fresh worker",
                    file=sys.stderr,
                    flush=True,
                )
                todo.appendleft(unit)
            else:
                for rec in errored_records(config, unit, done, f"worker failed twice: {error}"):
                    emit(rec)
        return bool(todo)

    def _stop(self, slots: list[_Slot], emit: Emit, interrupt: Interrupt) -> None:
        """Tell every worker to stop (cancel) or exit (done), keep their last records, kill what lingers."""
        for slot in slots:
            slot.tell("stop") if interrupt.is_set() else slot.tell("exit")
        reap(slots, lambda some, timeout: self._pump(some, emit, timeout), STOP_GRACE_S)
