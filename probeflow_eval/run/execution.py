"""Execution strategies (``run --execution``): what the robot does while the policy thinks.

The real-time loop (``probeflow_eval.run.realtime``) asks a strategy three things: at which index of the
current chunk the next inference starts (:meth:`Execution.start_index`), which action the robot sends during
each of the ``d`` control steps the inference takes (:meth:`Execution.filler`), and at which index the new
chunk starts once it has arrived (:meth:`Execution.first_index`). ``k`` is the policy's ``n_action_steps``
(the actions a chunk was planned to execute), ``H`` its horizon.

- ``sync``: the world waits (the loop gives it no delay): today's loop exactly.
- ``hold``: inference starts when the chunk's k actions are spent; during the d steps the robot repeats its last
  action (``mode=repeat``, the default) or sends the zero action (``mode=still``: for the delta controllers of
  MetaWorld and LIBERO, holding its pose); then the new chunk starts at its first action. ``repeat`` is the
  default because it is what a controller that receives no new command does (a zero-order hold on the last
  setpoint), so it is the deployment a real robot gets without an explicit stop; ``still`` is RTC's
  "synchronous" baseline, where the robot pauses between chunks.
- ``async``: inference for the next chunk starts d steps before the current chunk's k actions run out (RTC's
  "naive async"); the robot keeps executing the current chunk meanwhile, and the new chunk's first d actions,
  planned for steps already taken, are skipped. The d of a chunk is known only once it is solved (ProbeFlow's
  and RK45's call counts vary), so the start uses the last chunk's delay as the estimate (RTC's Algorithm 1 does
  the same with its delay buffer); a chunk that takes longer than estimated keeps the robot on the current
  chunk's later actions (its last one repeated past the horizon) until it arrives. One inference runs at a time:
  it starts no earlier than the current chunk's arrival.
- ``rtc``: ``async`` plus RTC's training-free guided inpainting (``probeflow_eval.run.realtime.rtc_velocity``);
  ``beta`` is the guidance clip (the paper's 5; 0 gives ``async``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from probeflow_eval.core.registry import Registry
from probeflow_eval.run.latency import parse_options, split_spec

#: RTC's guidance-weight clip beta (Black et al. 2025, arXiv 2506.07339, section 4: beta = 5 in every experiment)
RTC_BETA = 5.0


@dataclasses.dataclass(frozen=True)
class Execution:
    """The synchronous strategy, and the base of the others."""

    spec: str = "sync"
    waits: bool = True  #: the world waits for every chunk (no delay is paid)
    overlaps: bool = False  #: the next inference starts before the current chunk is spent (async, rtc)
    guides: bool = False  #: RTC's guided inpainting of the new chunk toward the executing one
    beta: float = 0.0  #: RTC's guidance clip (0: the guided velocity equals the plain one)

    def start_index(self, index: int, k: int, d_est: int) -> int:
        """Index of the current chunk at which the next inference starts (``index``: the next action's)."""
        return max(index, k - d_est) if self.overlaps else max(index, k)

    def filler(self, chunk: np.ndarray, index: int, last: np.ndarray) -> np.ndarray:
        """The action sent at ``index`` of the current chunk while the next one is being computed."""
        return chunk[index] if index < len(chunk) else last

    def first_index(self, delay: int) -> int:
        """Where the new chunk starts once it has arrived ``delay`` steps after its observation."""
        return delay if self.overlaps else 0


@dataclasses.dataclass(frozen=True)
class Hold(Execution):
    still: bool = False  #: send the zero action instead of repeating the last one

    def filler(self, chunk: np.ndarray, index: int, last: np.ndarray) -> np.ndarray:
        return np.zeros_like(last) if self.still else last


_STRATEGIES: Registry[Any] = Registry("execution strategy")


def _mode(raw: str, what: str) -> bool:
    if raw not in ("repeat", "still"):
        raise ValueError(f"{what} must be repeat or still, got {raw!r}")
    return raw == "still"


def _beta(raw: str, what: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not 0 <= value < float("inf"):
        raise ValueError(f"{what} must be a finite number >= 0 (RTC's guidance clip; the paper's is 5), got {raw!r}")
    return value


@_STRATEGIES.register("sync")
def _sync(rest: str) -> Execution:
    parse_options(rest, "--execution sync", {})
    return Execution()


@_STRATEGIES.register("hold")
def _hold(rest: str) -> Execution:
    still = parse_options(rest, "--execution hold", {"mode": _mode}).get("mode", False)
    return Hold("hold:mode=still" if still else "hold", waits=False, still=still)


@_STRATEGIES.register("async")
def _async(rest: str) -> Execution:
    parse_options(rest, "--execution async", {})
    return Execution("async", waits=False, overlaps=True)


@_STRATEGIES.register("rtc")
def _rtc(rest: str) -> Execution:
    beta = parse_options(rest, "--execution rtc", {"beta": _beta}).get("beta", RTC_BETA)
    return Execution(
        "rtc" if beta == RTC_BETA else f"rtc:beta={beta:g}", waits=False, overlaps=True, guides=True, beta=beta
    )


def make_execution(spec: Any) -> Execution:
    """An execution strategy from its spec: ``sync``, ``hold[:mode=repeat|still]``, ``async``, ``rtc[:beta=B]``."""
    if isinstance(spec, Execution):
        return spec
    name, rest = split_spec(spec, "--execution")
    return _STRATEGIES.get(name)(rest)


def strategies() -> list[str]:
    return _STRATEGIES.names()
