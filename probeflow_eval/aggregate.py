"""Aggregates over per-episode records: success mean +- std over seeds, a confidence interval, steps, NFE, latency."""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class SolverSummary:
    solver: str
    episodes: int
    errors: int
    success_mean: float  # mean over seeds of the per-seed success rate (0..1)
    success_std: float  # std over seeds (ddof=1; 0 with one seed)
    success_ci95: tuple[float, float]  # Wilson interval on all episodes pooled
    seeds: int
    steps: float  # mean integration steps N per chunk
    nfe: float  # mean NFE per chunk
    encoder_ms: float
    solver_ms: float
    total_ms: float
    solver_ms_p50: float
    solver_ms_p95: float
    total_ms_p50: float
    total_ms_p95: float
    per_task: dict[str, float]  # task -> success rate over all its episodes


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _weighted(records: list[Mapping[str, Any]], key: str) -> float:
    """Per-chunk mean over all chunks of all episodes (episodes weigh by their chunk count)."""
    num = sum(r[key] * r["chunks"] for r in records if r.get(key) is not None and r["chunks"])
    den = sum(r["chunks"] for r in records if r.get(key) is not None and r["chunks"])
    return num / den if den else math.nan


def summarize(records: Iterable[Mapping[str, Any]]) -> list[SolverSummary]:
    by_solver: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for r in records:
        by_solver[r["solver"]].append(r)
    out = []
    for solver, recs in by_solver.items():
        by_seed: dict[int, list[bool]] = defaultdict(list)
        by_task: dict[str, list[bool]] = defaultdict(list)
        for r in recs:
            by_seed[r["seed"]].append(bool(r["success"]))
            by_task[r["task"]].append(bool(r["success"]))
        rates = [float(np.mean(v)) for _, v in sorted(by_seed.items())]
        wins = sum(bool(r["success"]) for r in recs)
        solver_ms = [r["solver_ms"] for r in recs if r.get("solver_ms") is not None]
        total_ms = [r["total_ms"] for r in recs if r.get("total_ms") is not None]
        out.append(SolverSummary(
            solver=solver, episodes=len(recs), errors=sum(r.get("error") is not None for r in recs),
            success_mean=float(np.mean(rates)), success_std=float(np.std(rates, ddof=1)) if len(rates) > 1 else 0.0,
            success_ci95=wilson(wins, len(recs)), seeds=len(rates),
            steps=_weighted(recs, "steps"), nfe=_weighted(recs, "nfe"),
            encoder_ms=_weighted(recs, "encoder_ms"), solver_ms=_weighted(recs, "solver_ms"),
            total_ms=_weighted(recs, "total_ms"),
            solver_ms_p50=_pct(solver_ms, 50), solver_ms_p95=_pct(solver_ms, 95),
            total_ms_p50=_pct(total_ms, 50), total_ms_p95=_pct(total_ms, 95),
            per_task={t: float(np.mean(v)) for t, v in sorted(by_task.items())},
        ))
    return out


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def markdown_table(summaries: list[SolverSummary]) -> str:
    """The paper's Table I layout plus NFE and the pooled 95% interval."""
    lines = [
        "| Method | Avg steps | NFE | Encoder ms | Solver ms | Total ms | Success % (mean ± std over seeds) | 95% CI |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in summaries:
        lo, hi = s.success_ci95
        lines.append(
            f"| `{s.solver}` | {s.steps:.1f} | {s.nfe:.1f} | {s.encoder_ms:.2f} | {s.solver_ms:.2f} | {s.total_ms:.2f} "
            f"| {100 * s.success_mean:.1f} ± {_std(s)} | {100 * lo:.0f}–{100 * hi:.0f} |"
        )
    return "\n".join(lines)


def per_task_table(summaries: list[SolverSummary]) -> str:
    tasks = sorted({t for s in summaries for t in s.per_task})
    lines = ["| Method | " + " | ".join(tasks) + " |", "|---|" + "---:|" * len(tasks)]
    for s in summaries:
        lines.append(f"| `{s.solver}` | " + " | ".join(f"{100 * s.per_task.get(t, math.nan):.0f}" for t in tasks) + " |")
    return "\n".join(lines)


def _std(s: SolverSummary) -> str:
    """The std over seeds, or "n/a" with one seed (a 0 there would read as a measured spread)."""
    return f"{100 * s.success_std:.1f}" if s.seeds > 1 else "n/a (1 seed)"
