"""The per-episode record: one JSON line of ``episodes.jsonl``, typed in and out, with one key.

A record says how one seeded episode of one task went under one solver: success (both ways benchmarks count
it, ``success_once`` and ``success_at_end``), the rewards, steps, the cost of every action chunk (NFE,
integration steps, sequential velocity calls, probe similarity) and the per-chunk means of the latency
breakdown. ``solver`` is the solver's canonical spec (``Solver.spec``), so two spellings of
one solver can never make two rows. Float fields that were not measured are NaN in Python and ``null`` on
disk (strict JSON).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from probeflow_eval.core._json import nan_if_none

#: Key of a record: which episode of which task under which solver. One owner; everything else calls ``key()``.
RecordKey = tuple[str, str, int, int, str]


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    suite: str
    task: str
    seed: int  #: evaluation seed
    episode: int  #: episode index under that seed (scene and noise: ``episode_seed(seed, episode)``)
    solver: str  #: canonical solver spec
    #: the outcome every rate counts: the task was complete at some step (``info["is_success"]``) and the policy did
    #: not fail; always ``success_once``. Under ``terminate_on_success`` (the default) the episode ends there
    success: bool
    env_steps: int
    chunks: int
    nfe: float  #: mean per chunk
    steps: float  #: mean integration steps per chunk
    calls: float  #: mean sequential velocity calls per chunk (the latency-critical path)
    similarity: float  #: mean probe similarity per chunk (NaN without a probe)
    encoder_ms: float  #: mean per chunk
    solver_ms: float
    total_ms: float
    env_ms: float  #: mean per env step
    wall_s: float
    #: a machine fault that stopped the episode (``probeflow_eval.core.errors``): not an outcome, in no rate, retried
    error: str | None = None
    failure: str | None = None  #: why the policy failed, when it raised a PolicyFailure (counted as a failure)
    chunk_nfe: tuple[int, ...] = ()
    chunk_steps: tuple[int, ...] = ()
    chunk_calls: tuple[int, ...] = ()
    chunk_similarity: tuple[float, ...] = ()
    #: rows of the batched call each chunk was solved in (``run --batch``); empty: every chunk at batch 1. The
    #: chunk's encoder / solver / total ms are that call's, not a deployment latency
    chunk_batch: tuple[int, ...] = ()
    #: control steps each chunk's inference took under the run's latency model (``run --latency``); empty: no
    #: latency model (the synchronous loop), and then left out of the JSON
    chunk_delay: tuple[int, ...] = ()
    #: complete at some step of the episode (ManiSkill's ``success_once``; lerobot-eval's, OpenVLA's and openpi's
    #: success); None: derived from ``success``
    success_once: bool | None = None
    #: complete at the last step the episode ran (ManiSkill's ``success_at_end``); differs from ``success_once``
    #: only when the episode went on after a success (``run --no-terminate-on-success``); None: ``success``
    success_at_end: bool | None = None
    #: the episode's video, relative to the run directory (``run --videos``); None: none, and left out of the JSON
    video: str | None = None
    sum_reward: float = math.nan  #: the env's rewards summed over the episode's steps (lerobot-eval's sum_reward)
    max_reward: float = math.nan  #: the largest of them (lerobot-eval's max_reward); NaN: no step, or not recorded

    def __post_init__(self) -> None:
        # Records written before the two semantics existed ran with termination at the first success (it was
        # no run setting then), so both equal ``success`` there: the one place old records are upgraded.
        for name in ("success_once", "success_at_end"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, self.success)

    def key(self) -> RecordKey:
        return (self.suite, self.task, self.seed, self.episode, self.solver)

    def to_json(self) -> dict[str, Any]:
        """A plain dict; NaN stays NaN here and becomes null in ``_json.dumps``. ``chunk_batch`` is left out at
        batch 1, ``chunk_delay`` without a latency model and ``video`` without one, so records of such runs read as
        they always did."""
        out = {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in dataclasses.fields(self)
        }
        for name in ("chunk_batch", "chunk_delay", "video"):
            if not out[name]:
                del out[name]
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeRecord:
        """Parse one stored record; ValueError naming the field when it is not a record.

        Records written before ``calls`` existed load with NaN calls and empty per-chunk call lists; before
        ``success_once`` / ``success_at_end``, with both equal to ``success`` (those runs ended every episode at its
        first success); before ``sum_reward`` / ``max_reward``, with NaN rewards.
        """
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object, got {type(data).__name__}")
        missing = [name for name in _REQUIRED if name not in data]
        if missing:
            raise ValueError(f"missing field {missing[0]!r}")
        try:
            rec = cls(
                **{name: _str(data, name) for name in ("suite", "task", "solver")},
                **{name: _str(data, name, optional=True) for name in ("error", "failure", "video")},
                **{name: _int(data[name], name) for name in ("seed", "episode", "env_steps", "chunks")},
                success=_bool(data["success"]),
                **{name: _bool(data[name], name) for name in ("success_once", "success_at_end") if name in data},
                **{name: _float(data.get(name), name) for name in _FLOATS},
                **{name: tuple(_int(v, name) for v in _list(data, name)) for name in _INT_LISTS},
                chunk_similarity=tuple(_float(v, "chunk_similarity") for v in _list(data, "chunk_similarity")),
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"a field has the wrong type: {err}") from None
        _check_consistent(rec)
        return rec

    @property
    def is_error(self) -> bool:
        """A machine fault, not an outcome: left out of every rate and rerun on resume."""
        return self.error is not None

    @classmethod
    def errored(
        cls, *, suite: str, task: str, seed: int, episode: int, solver: str, error: str, wall_s: float = 0.0
    ) -> EpisodeRecord:
        """An episode a machine fault stopped (a worker died twice, a write failed): no outcome, nothing measured."""
        return cls(
            suite=suite,
            task=task,
            seed=seed,
            episode=episode,
            solver=solver,
            success=False,
            env_steps=0,
            chunks=0,
            wall_s=wall_s,
            error=error,
            **{name: math.nan for name in _FLOATS if name != "wall_s"},
        )


_FLOATS = (
    "nfe",
    "steps",
    "calls",
    "similarity",
    "encoder_ms",
    "solver_ms",
    "total_ms",
    "env_ms",
    "wall_s",
    "sum_reward",
    "max_reward",
)
_INT_LISTS = ("chunk_nfe", "chunk_steps", "chunk_calls", "chunk_batch", "chunk_delay")
_REQUIRED = ("suite", "task", "seed", "episode", "solver", "success", "env_steps", "chunks")


def _int(value: Any, name: str = "value") -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value != int(value)
    ):
        raise ValueError(f"{name} must be an int, got {value!r}")
    return int(value)


def _bool(value: Any, name: str = "success") -> bool:
    if not isinstance(value, bool):  # bool("false") is True: a string here is a damaged line, not a success
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return value


def _float(value: Any, name: str) -> float:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ValueError(f"{name} must be a number or null, got {value!r}")
    return nan_if_none(value)


def _str(data: dict[str, Any], name: str, optional: bool = False) -> str | None:
    value = data.get(name)
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value:
        raise ValueError(f"{name} must be a non-empty string, got {value!r}")
    return value


def _list(data: dict[str, Any], name: str) -> list[Any]:
    value = data.get(name)
    if value is None:
        return []
    if not isinstance(value, list):
        raise ValueError(f"{name} must be a list, got {value!r}")
    return value


def _check_consistent(rec: EpisodeRecord) -> None:
    """Fields that must agree: counts are not negative, per-chunk lists have one entry per chunk."""
    if rec.env_steps < 0 or rec.chunks < 0:
        raise ValueError(f"env_steps and chunks must be >= 0, got {rec.env_steps} and {rec.chunks}")
    for name in (*_INT_LISTS, "chunk_similarity"):
        values = getattr(rec, name)
        if values and len(values) != rec.chunks:
            raise ValueError(f"{name} has {len(values)} entries for {rec.chunks} chunks")
    if rec.is_error and (rec.success or rec.success_at_end):
        raise ValueError("a record with an error cannot be a success")
    if rec.success_once != rec.success:
        raise ValueError(f"success_once must equal success (complete at some step), got {rec.success_once}")
    if rec.success_at_end and not rec.success_once:
        raise ValueError("success_at_end without success_once: complete at the last step is complete at some step")


#: ``report markdown --success``: which of a record's semantics the report counts as success
SUCCESS_SEMANTICS = {"once": "success_once", "end": "success_at_end"}


def check_semantics(name: str | None) -> str | None:
    """``name`` when it is one of :data:`SUCCESS_SEMANTICS` (None: the record's ``success``); else ValueError."""
    if name is not None and name not in SUCCESS_SEMANTICS:
        raise ValueError(f"--success must be one of {', '.join(SUCCESS_SEMANTICS)}, got {name!r}")
    return name


def counted_as(records: list[EpisodeRecord], semantics: str | None) -> list[EpisodeRecord]:
    """``records`` with ``success`` replaced by the field ``semantics`` names (a view for a report, never stored)."""
    field = SUCCESS_SEMANTICS[check_semantics(semantics)] if semantics is not None else None
    if field is None:
        return records
    return [dataclasses.replace(r, success=getattr(r, field)) for r in records]
