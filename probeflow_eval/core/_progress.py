"""What every command shows through rich: its tables (:func:`console`) and the progress bar of long commands, a
description, the bar, done/total, a status, time left (:func:`progress_bar`). rich is imported on first use, so a
worker process that imports this module does not pay for it."""

from __future__ import annotations

import errno
import functools
import os
from typing import Any


@functools.cache
def _console_class() -> type:
    from rich.console import Console

    class PipeConsole(Console):
        """rich's console, but a reader that went away (``| head -1``) is a ``BrokenPipeError`` like any other
        write's, for the CLI's error boundary (rich's own ``on_broken_pipe`` leaves with exit 1, past it)."""

        def on_broken_pipe(self) -> None:
            raise BrokenPipeError(errno.EPIPE, os.strerror(errno.EPIPE))

    return PipeConsole


def console() -> Any:
    """A ``rich.console.Console`` on stdout whose broken pipe raises (see ``PipeConsole``)."""
    return _console_class()()


def progress_bar(enabled: bool = True) -> Any:
    """A ``rich.progress.Progress`` whose tasks carry a ``sr`` field (the running success rate, or a status)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[sr]}"),
        TimeRemainingColumn(),
        console=console(),
        disable=not enabled,
    )
