"""Worker processes that start quietly and never outlive their parent: what every process pool of the project
(``run``'s, ``collect``'s) does the same way.

A terminal's Ctrl-C goes to the whole process group, workers included, and the parent decides what it means.
A worker that is still importing (seconds: torch, a simulator) cannot decide anything yet, so it is started with
SIGINT and SIGTERM blocked (:func:`start_shielded`; the mask survives fork and exec) and lets them through only
once its handlers are set (:func:`worker_signals`): a Ctrl-C during its start-up is then ignored there, never a
``KeyboardInterrupt`` traceback from the middle of an import.

Kept free of torch and the simulators, so a worker that needs neither (``collect``'s) starts in a blink.
"""

from __future__ import annotations

import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

#: What a worker is shielded from while it starts: a terminal's Ctrl-C and a SIGTERM to the process group.
SHIELDED = (signal.SIGINT, signal.SIGTERM)


def start_shielded(process: Any) -> None:
    """``process.start()`` with SIGINT and SIGTERM blocked in this thread, so the new process inherits them
    blocked: a signal that lands while it imports waits until :func:`worker_signals` has set its handlers.

    The first spawned process of a program also starts multiprocessing's resource tracker, which *unblocks*
    SIGINT and SIGTERM once it has started itself, so it is started first, outside the block (else the first
    workers of every pool started unshielded)."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, SHIELDED)
    try:
        process.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)  # one that arrived meanwhile is handled here now


def worker_signals(stop: threading.Event) -> None:
    """A worker's first step: Ctrl-C is ignored (the parent decides), SIGTERM sets ``stop`` (the work in flight
    is cancelled at its next step, never cut mid-write); then the signals its start was shielded from are let
    through, so one that arrived while it was importing is handled by these handlers."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SHIELDED)


def listen(conn: Any, inbox: queue.Queue, stop: threading.Event, on_stop: tuple = ("stop",)) -> None:
    """Read the parent's messages into ``inbox`` (a thread's body); ``("stop",)`` sets ``stop`` and queues
    ``on_stop`` for the worker loop. The parent's end-of-file means it is gone, so this process goes too."""
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                stop.set()
                inbox.put(on_stop)
                return
            inbox.put(msg)
    except (EOFError, OSError):
        os._exit(1)


def die_with_parent(parent: int) -> None:
    """Linux: the kernel SIGKILLs this process when its parent dies, even mid-computation (best effort)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)


class WorkerSlot:
    """One worker process, started shielded, and its end of their pipe: ``target(conn, *args, parent_pid)``."""

    def __init__(self, ctx: Any, target: Callable[..., None], *args: Any) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=target, args=(child, *args, os.getpid()), daemon=True)
        start_shielded(self.process)
        child.close()  # only the worker holds that end now, so its death is our end-of-file and ours is its

    def tell(self, *msg: Any) -> None:
        try:
            self.conn.send(msg)
        except OSError:
            pass  # already gone: the pool sees it exit


def reap(slots: Sequence[WorkerSlot], pump: Callable[[Sequence[WorkerSlot], float], None], grace: float) -> None:
    """Give the workers (told to stop or exit) ``grace`` seconds to go, handling what they send meanwhile
    (``pump(slots, timeout)``) and what each sent last; then kill what lingers, so none outlives its pool."""
    deadline = time.monotonic() + grace
    while any(s.process.is_alive() for s in slots) and time.monotonic() < deadline:
        pump(slots, 0.05)
    for slot in slots:
        pump([slot], 0)
        if slot.process.is_alive():
            slot.process.kill()
        slot.process.join()
        slot.conn.close()
