"""Recorded chunk inputs (``run --record-chunks``): what every action chunk's solve started from.

For each episode record, ``chunks/<task>/seed<S>_ep<E>__<solver digest>.safetensors`` holds, per chunk in
order, the tensors the policy's encoder received (``obs.<name>``, e.g. the normalised state and the task
index) and the initial noise ``x0``. Replaying ``encode(obs)`` and a solve from ``x0`` reproduces the chunk
the run executed under the solver it ran, and gives what any other solver would have produced from the same
closed-loop state and noise: offline fidelity without the simulator (``probeflow_eval.offline.fidelity``).

Files are read strictly (:func:`read_chunk_files`): a file that is not what ``run --record-chunks`` writes is
named with what was expected and what was found (a ValueError), never replayed as it is or left to crash
deep inside torch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch

from probeflow_eval.core._io import make_dir, write_bytes
from probeflow_eval.results.records import EpisodeRecord, RecordKey
from probeflow_eval.run.rundir import CHUNKS, warn

FORMAT = "probeflow-chunks/1"


def chunk_file(run_dir: Path, key: RecordKey) -> Path:
    _, task, seed, episode, solver = key
    digest = hashlib.sha1(solver.encode()).hexdigest()[:12]
    return Path(run_dir) / CHUNKS / task / f"seed{seed}_ep{episode}__{digest}.safetensors"


def write_chunks(run_dir: Path, key: RecordKey, inputs: list[dict[str, Any]]) -> None:
    """Store one episode's chunk inputs (``FlowPolicy.recorded_inputs``), atomically, through the safe writer."""
    from safetensors.torch import save

    if not inputs:
        return
    names = list(inputs[0]["obs"])
    is_tensor = {n: isinstance(inputs[0]["obs"][n], torch.Tensor) for n in names}
    tensors = {f"obs.{n}": torch.cat([c["obs"][n] for c in inputs]).contiguous() for n in names if is_tensor[n]}
    tensors["x0"] = torch.cat([c["x0"] for c in inputs]).contiguous()
    # other entries (a language-conditioned model's task text): per chunk, as JSON in the file's metadata
    text = {n: [c["obs"][n] for c in inputs] for n in names if not is_tensor[n]}
    path = chunk_file(run_dir, key)
    make_dir(path.parent, root=run_dir)  # chunks/<task>/ made and entered without following a link
    metadata = {"format": FORMAT, "key": json.dumps(list(key)), "obs_other": json.dumps(text)}
    write_bytes(path, save(tensors, metadata=metadata), root=run_dir)


@dataclasses.dataclass
class ChunkSet:
    """Chunks of many episodes, stacked: ``obs[name]`` and ``x0`` are ``[N, ...]`` (a list of N for text entries);
    ``source[i]`` is chunk i's record."""

    obs: dict[str, Any]
    x0: torch.Tensor
    source: list[EpisodeRecord]
    index: list[int]  #: chunk i's position in its episode

    def __len__(self) -> int:
        return self.x0.shape[0]

    def subset(self, keep: list[int]) -> ChunkSet:
        rows = torch.as_tensor(keep, dtype=torch.long)
        obs = {k: v[rows] if isinstance(v, torch.Tensor) else [v[i] for i in keep] for k, v in self.obs.items()}
        return ChunkSet(obs, self.x0[rows], [self.source[i] for i in keep], [self.index[i] for i in keep])


def with_chunks(run_dir: Path, records: Iterable[EpisodeRecord]) -> list[EpisodeRecord]:
    """The records that have a chunk file. Records of chunks that should have one and do not are warned about
    (a run recorded in part, files removed since); ValueError when no record has one."""

    present, missing = [], []
    for rec in records:
        if chunk_file(run_dir, rec.key()).exists():
            present.append(rec)
        elif rec.chunks > 0:  # an episode that predicted no chunk has nothing to record
            missing.append(rec)
    if not present:
        raise ValueError(f"{run_dir} has no recorded chunks; record them with `probeflow-eval run --record-chunks`")
    if missing:
        warn(
            f"{len(missing)} of {len(missing) + len(present)} episode records have no chunk file (e.g. "
            f"{chunk_file(run_dir, missing[0].key())}); their chunks are left out"
        )
    return present


#: ``takes(obs, x0)``, of one chunk (a row of each tensor): None when the policy takes inputs of these per-chunk
#: shapes, else (what it expected, what it found): the policy, not the first file read, says which file is odd.
Takes = Callable[[dict[str, Any], torch.Tensor], tuple[str, str] | None]


def read_chunks(run_dir: Path, records: Iterable[EpisodeRecord], takes: Takes | None = None) -> ChunkSet:
    """Every recorded chunk of ``records`` (those without a chunk file are warned about and left out)."""
    return read_chunk_files(run_dir, with_chunks(run_dir, records), takes)


def read_chunk_files(run_dir: Path, records: Iterable[EpisodeRecord], takes: Takes | None = None) -> ChunkSet:
    """The chunks of ``records``, each of whose file must be there and hold what ``write_chunks`` writes, with
    the same tensor names and per-chunk shapes in every file; a bad file is a ValueError naming it.

    Every file is read (and checked alone) before any is compared with the others, so a file whose shapes differ
    is told from its neighbours by ``takes`` (the policy) or, without it, by what most files hold; never merely
    by being read after the first."""
    files = [(rec, _read_file(chunk_file(run_dir, rec.key()), rec)) for rec in records]
    if not files:
        raise ValueError(f"{run_dir}: no chunk files to read")
    _check_shapes([found for _, found in files], takes)
    obs: dict[str, list[Any]] = {}
    x0, source, index = [], [], []
    for rec, found in files:
        for name, value in {**found.tensors, **found.other}.items():
            obs.setdefault(name, []).append(value)
        x0.append(found.x0)
        source += [rec] * len(found.x0)
        index += list(range(len(found.x0)))
    stacked = {
        k: torch.cat(v) if isinstance(v[0], torch.Tensor) else [x for part in v for x in part] for k, v in obs.items()
    }
    return ChunkSet(stacked, torch.cat(x0), source, index)


@dataclasses.dataclass(eq=False)
class _ChunkFile:
    path: Path
    x0: torch.Tensor  #: [n_chunks, horizon, action_dim]
    tensors: dict[str, torch.Tensor]  #: encoder inputs by name, without "obs."
    other: dict[str, list[Any]]  #: non-tensor encoder inputs, one per chunk


def _bad(path: Path, expected: str, found: str) -> ValueError:
    return ValueError(f"chunk file {path}: expected {expected}, found {found}")


def _read_file(path: Path, rec: EpisodeRecord) -> _ChunkFile:
    """One chunk file, checked against the record it belongs to."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata() or {}
            tensors = {name: fh.get_tensor(name) for name in fh.keys()}
    except SafetensorError as err:
        raise _bad(
            path, f"a {FORMAT} safetensors file as `run --record-chunks` writes", f"an unreadable file ({err})"
        ) from None
    if meta.get("format") != FORMAT:
        raise _bad(path, f"format {FORMAT!r} in its metadata", f"{meta.get('format')!r}")
    key = json.loads(json.dumps(list(rec.key())))
    if _json(meta.get("key")) != key:
        raise _bad(path, f"the key of its record {key}", f"{meta.get('key')}")
    if "x0" not in tensors:
        raise _bad(path, "a tensor 'x0' (the initial noise)", f"tensors {sorted(tensors)}")
    x0 = tensors.pop("x0")
    _check_tensor(path, "x0", x0)
    # a solve that raised leaves its inputs recorded but no stats: the record of an episode that stopped on an
    # exception counts one chunk fewer than its file (``failure``: a policy failure, in records that have it)
    stopped = rec.error is not None or getattr(rec, "failure", None) is not None
    n = rec.chunks + 1 if stopped and len(x0) == rec.chunks + 1 else rec.chunks
    if x0.ndim != 3 or len(x0) != n:
        raise _bad(
            path,
            f"x0 of shape [{rec.chunks} chunks (the record's count), horizon, action_dim]",
            f"shape {list(x0.shape)}",
        )
    obs = {}
    for name, value in tensors.items():
        if not name.startswith("obs."):
            raise _bad(path, "only 'x0' and 'obs.<name>' tensors", f"{name!r}")
        _check_tensor(path, name, value, floating=False)
        if value.ndim == 0 or len(value) != n:
            raise _bad(path, f"{name} with one row per chunk ({n})", f"shape {list(value.shape)}")
        obs[name[4:]] = value
    other = _json(meta.get("obs_other", "{}"))
    if not isinstance(other, dict) or any(not isinstance(v, list) or len(v) != n for v in other.values()):
        raise _bad(path, f"'obs_other' metadata mapping names to lists of {n} entries", f"{meta.get('obs_other')!r}")
    keep = slice(0, rec.chunks)
    return _ChunkFile(path, x0[keep], {k: v[keep] for k, v in obs.items()}, {k: v[keep] for k, v in other.items()})


def _json(text: Any) -> Any:
    try:
        return json.loads(text) if isinstance(text, str) else None
    except json.JSONDecodeError:
        return None


def _check_tensor(path: Path, name: str, value: torch.Tensor, floating: bool = True) -> None:
    """x0 must be floating point; every floating tensor must be finite (integer inputs are task indices)."""
    if floating and not value.is_floating_point():
        raise _bad(path, f"{name} of a floating dtype", f"{value.dtype}")
    if value.is_floating_point() and not torch.isfinite(value).all():
        bad = int((~torch.isfinite(value)).sum())
        raise _bad(path, f"finite values in {name}", f"{bad} NaN or infinite value(s)")


def _shapes(f: _ChunkFile) -> dict[str, Any]:
    return {
        "x0": list(f.x0.shape[1:]),
        **{f"obs.{k}": list(v.shape[1:]) for k, v in f.tensors.items()},
        **{f"obs_other.{k}": "list" for k in f.other},
    }


def _check_shapes(files: list[_ChunkFile], takes: Takes | None) -> None:
    """Every file of one run has the same inputs, each of one per-chunk shape (the stacking needs it). Files are
    grouped by their shapes; a group the policy refuses is named by a file of it; if the policy takes several
    (or none is given), the largest group is the run's and the first file outside it is named; two groups of one
    size cannot be told apart, so the first file of each is named."""
    groups: dict[str, list[_ChunkFile]] = {}
    for f in files:
        groups.setdefault(json.dumps(_shapes(f), sort_keys=True), []).append(f)
    if takes is not None:
        for members in groups.values():
            sample = next((m for m in members if len(m.x0)), None)  # a stopped episode's file may keep no chunk
            refused = takes(_row(sample), sample.x0[:1]) if sample is not None else None
            if refused is not None:
                raise _bad(sample.path, *refused)
    if len(groups) == 1:
        return
    ranked = sorted(groups.values(), key=len, reverse=True)
    run, odd = ranked[0], ranked[1]
    if len(run) == len(odd):
        raise ValueError(
            f"chunk files {run[0].path} and {odd[0].path} hold inputs of different per-chunk shapes "
            f"({_shapes(run[0])} and {_shapes(odd[0])}): one of them is damaged or from another run"
        )
    odd_one = next(f for f in files if all(f is not m for m in run))
    others = f"the per-chunk shapes of the other {len(run)} files (e.g. {run[0].path.name}): {_shapes(run[0])}"
    raise _bad(odd_one.path, others, f"{_shapes(odd_one)}")


def _row(f: _ChunkFile) -> dict[str, Any]:
    """The encoder inputs of a file's first chunk, as a batch of one."""
    return {**{k: v[:1] for k, v in f.tensors.items()}, **{k: v[:1] for k, v in f.other.items()}}
