"""Latency models and execution strategies of a real-time closed loop (``run --latency``, ``--execution``).

A latency model says how long a chunk's inference takes, in ms, from the chunk's own stats (never the wall clock,
except the labelled ``measured`` model), so a real-time run is reproducible; :func:`delay_steps` turns that into
control steps of the env. An execution strategy says what the robot does while the policy thinks (see
``probeflow_eval.run.realtime`` for the loop, and ``docs/realtime.md``).

Both are parsed from a spec string like a solver's, ``NAME:key=value,...`` (``profile:NAME`` names a bundled
device profile), once, at the config's edge; a bad spec is a ValueError with one line saying what was expected.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from probeflow_eval.core.registry import Registry, unknown_message

#: ``d = ceil(latency / period - DELAY_EPSILON)``: a latency of exactly k control periods is k steps although
#: ``latency / period`` lands a few ulps above k in floating point; anything more than a millionth of a period
#: above k is k + 1 (at MetaWorld's 12.5 ms period: 12.5 ns).
DELAY_EPSILON = 1e-6


@dataclasses.dataclass(frozen=True)
class Profile:
    """A bundled device profile: a linear latency model and where its numbers come from."""

    base_ms: float  #: what a chunk costs before its first velocity call (encoder, VLM prefix, KV cache)
    per_call_ms: float  #: each sequential velocity call (one action-expert forward)
    source: str


def _two_points(ms_a: float, calls_a: int, ms_b: float, calls_b: int) -> tuple[float, float]:
    """(base, per call) of the line through two measured (calls, ms) points."""
    per_call = (ms_a - ms_b) / (calls_a - calls_b)
    return ms_b - per_call * calls_b, per_call


_PI0 = _two_points(69.4, 10, 48.3, 2)  # -> 43.0 ms prefix + 2.64 ms per call
_PI05 = _two_points(41.9, 10, 39.2, 8)  # -> 28.4 ms + 1.35 ms per call
#: SmolVLA has one published figure (about 370 ms at 10 steps), so no line: we assume pi0's measured split
#: (43.0 of 69.4 ms, 62 %, is the prefix), the same VLM-prefix + action-expert architecture; eager PyTorch makes
#: each small expert forward launch-bound, so the per-call share is not smaller than pi0's.
_SMOLVLA_BASE = 370.0 * _PI0[0] / (_PI0[0] + 10 * _PI0[1])

PROFILES: dict[str, Profile] = {
    "pi0_a800_openpi": Profile(
        *_PI0,
        "pi0 through openpi (JAX) on an NVIDIA A800: 69.4 ms at 10 steps, 48.3 ms at 2 steps (figures quoted in "
        "probeflow-eval issue 27); the line through both points",
    ),
    "pi05_flashrt": Profile(
        *_PI05,
        "pi0.5 on FlashRT: 41.9 ms at Euler-10, 39.2 ms at Euler-8 (figures quoted in probeflow-eval issue 27); "
        "the line through both points",
    ),
    "smolvla_rtx4090_eager": Profile(
        _SMOLVLA_BASE,
        (370.0 - _SMOLVLA_BASE) / 10,
        "SmolVLA through LeRobot on an RTX 4090, eager: about 370 ms at 10 steps (figure quoted in probeflow-eval "
        "issue 27); one point only, split as pi0's measured 62 % prefix / 38 % for 10 calls (an assumption)",
    ),
}


@dataclasses.dataclass(frozen=True)
class LatencyModel:
    """How long a chunk's inference takes: ``base_ms + per_call_ms * calls``, or (``measured``) its own total ms."""

    spec: str  #: canonical spelling (what the manifest and the header show)
    base_ms: float = 0.0
    per_call_ms: float = 0.0
    measured: bool = False
    source: str = ""

    @property
    def on(self) -> bool:
        """False for ``none``: the synchronous loop of old, with records that gain no keys."""
        return self.spec != "none"

    @property
    def reproducible(self) -> bool:
        return not self.measured

    def ms(self, stats: Any) -> float:
        """The chunk's latency from its stats (``calls``: sequential velocity calls; ``total_ms``: measured)."""
        return float(stats.total_ms) if self.measured else self.base_ms + self.per_call_ms * int(stats.calls)

    def least_ms(self) -> float:
        """The least latency any chunk can have (one velocity call); None-like 0 for ``measured``."""
        return 0.0 if self.measured else self.base_ms + self.per_call_ms

    def describe(self) -> str:
        if not self.on:
            return "latency none (synchronous)"
        if self.measured:
            return "latency measured (this machine's wall clock per chunk: NOT reproducible)"
        return f"latency {self.spec} ({self.base_ms:g} ms + {self.per_call_ms:g} ms per velocity call)"


def delay_steps(latency_ms: float, period_s: float) -> int:
    """Control steps a chunk's inference spans: ``ceil(latency / period)``, with :data:`DELAY_EPSILON`."""
    return max(0, math.ceil(latency_ms / (1e3 * period_s) - DELAY_EPSILON))


# ---------------------------------------------------------------- parsing
def split_spec(spec: Any, what: str) -> tuple[str, str]:
    """``NAME:rest`` -> (NAME, rest); a ValueError for what is not a non-empty string."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"{what} must be a spec string like 'fixed:ms=50', got {spec!r}")
    name, _, rest = spec.strip().partition(":")
    return name.strip(), rest.strip()


def parse_options(rest: str, what: str, allowed: dict[str, Callable[[str, str], Any]]) -> dict[str, Any]:
    """``k=v,k=v`` -> {k: allowed[k](v, k)}; unknown or repeated keys and malformed items are ValueErrors."""
    out: dict[str, Any] = {}
    for item in [i.strip() for i in rest.split(",")] if rest else []:
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"{what}: expected key=value items, got {item!r}")
        if key not in allowed:
            raise ValueError(unknown_message(f"{what} option", key, allowed))
        if key in out:
            raise ValueError(f"{what}: {key} given twice")
        out[key] = allowed[key](value.strip(), f"{what} {key}")
    return out


def ms_value(raw: str, what: str) -> float:
    """A latency in ms: a finite number >= 0."""
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{what} must be a finite number of ms >= 0, got {raw!r}")
    return value


_MODELS: Registry[Callable[[str], LatencyModel]] = Registry("latency model")


@_MODELS.register("none")
def _none(rest: str) -> LatencyModel:
    parse_options(rest, "--latency none", {})
    return LatencyModel("none")


@_MODELS.register("fixed")
def _fixed(rest: str) -> LatencyModel:
    ms = parse_options(rest, "--latency fixed", {"ms": ms_value}).get("ms")
    if ms is None:
        raise ValueError(f"--latency fixed needs ms=M (a chunk's latency in ms), got 'fixed:{rest}'")
    return LatencyModel(f"fixed:ms={ms:g}", base_ms=ms)


@_MODELS.register("linear")
def _linear(rest: str) -> LatencyModel:
    given = parse_options(rest, "--latency linear", {"base_ms": ms_value, "per_call_ms": ms_value})
    if len(given) != 2:
        raise ValueError(f"--latency linear needs base_ms=B,per_call_ms=C (ms), got 'linear:{rest}'")
    b, c = given["base_ms"], given["per_call_ms"]
    return LatencyModel(f"linear:base_ms={b:g},per_call_ms={c:g}", base_ms=b, per_call_ms=c)


@_MODELS.register("profile")
def _profile(rest: str) -> LatencyModel:
    if rest not in PROFILES:
        raise ValueError(unknown_message("latency profile", rest, PROFILES) + " (`probeflow-eval latency-profiles`)")
    p = PROFILES[rest]
    return LatencyModel(f"profile:{rest}", base_ms=p.base_ms, per_call_ms=p.per_call_ms, source=p.source)


@_MODELS.register("measured")
def _measured(rest: str) -> LatencyModel:
    parse_options(rest, "--latency measured", {})
    return LatencyModel("measured", measured=True)


def make_latency(spec: Any) -> LatencyModel:
    """A latency model from its spec (``none``, ``fixed:ms=M``, ``linear:...``, ``profile:NAME``, ``measured``)."""
    if isinstance(spec, LatencyModel):
        return spec
    name, rest = split_spec(spec, "--latency")
    return _MODELS.get(name)(rest)


def latency_models() -> list[str]:
    return _MODELS.names()
