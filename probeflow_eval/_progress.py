"""The progress bar every long command shows (rich): a description, the bar, done/total, a status, time left."""

from __future__ import annotations

from typing import Any


def progress_bar(enabled: bool = True) -> Any:
    """A ``rich.progress.Progress`` whose tasks carry a ``sr`` field (the running success rate, or a status)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[sr]}"),
        TimeRemainingColumn(),
        disable=not enabled,
    )
