"""A worker process that never outlives its parent: the two halves every worker loop of the project uses.

Kept free of torch and the simulators, so a worker that needs neither (``collect``'s) starts in a blink.
"""

from __future__ import annotations

import os
import queue
import signal
import sys
import threading
from typing import Any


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
