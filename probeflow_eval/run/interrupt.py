"""Ctrl-C and SIGTERM for a long run: the first asks it to stop cleanly, the second stops it at once.

While an :class:`Interrupt` is active (a context manager, main thread only), SIGINT and SIGTERM do not raise:
the first sets the flag that backends poll (they stop handing out work and cancel the episodes in flight),
and the run then flushes, writes its summary and exits ``128 + signal`` (130 for SIGINT, 143 for SIGTERM).
A second signal runs the registered ``on_hard_stop`` callbacks (which kill worker processes) and leaves
with ``os._exit`` straight away.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(Exception):
    """Raised by ``evaluate`` after a clean stop: what finished is written; rerunning resumes."""

    def __init__(self, signum: int, recorded: int, total: int) -> None:
        self.signum, self.recorded, self.total = signum, recorded, total
        super().__init__(f"interrupted by {signal.Signals(signum).name}: {recorded} of {total} episode records written")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class Interrupt:
    def __init__(self) -> None:
        self._event = threading.Event()
        self.signum: int | None = None
        self._hard_stops: list[Callable[[], None]] = []
        self._previous: dict[int, object] = {}

    def is_set(self) -> bool:
        return self._event.is_set()

    def on_hard_stop(self, callback: Callable[[], None]) -> None:
        self._hard_stops.append(callback)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is None:
            self.signum = signum
            self._event.set()
            print(
                f"\n{signal.Signals(signum).name}: stopping after the episodes in flight are cancelled "
                "(again to stop at once)",
                file=sys.stderr,
                flush=True,
            )
            return
        for callback in self._hard_stops:
            try:
                callback()
            except Exception:  # noqa: BLE001 - leaving anyway; one failing kill must not keep the others alive
                pass
        os._exit(128 + self.signum)

    def install(self) -> None:
        """(Re)install the handlers; a library that sets its own on start (Ray's driver does) is overridden."""
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                previous = signal.signal(sig, self._handle)
                self._previous.setdefault(sig, previous)

    def __enter__(self) -> Interrupt:
        self.install()
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()
