"""Wall-clock timing that waits for the accelerator, and the one-thread default."""

from __future__ import annotations

import time

import torch


def set_single_thread() -> None:
    """One torch thread per process: latency is measured per core, and parallel workers don't fight.

    Called by the CLI and the evaluation runner, never at import.
    """
    torch.set_num_threads(1)


def clock(device: torch.device) -> float:
    """``time.perf_counter()`` in ms, after the queued CUDA work on ``device`` has finished."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() * 1e3
