"""Every statistic a report shows, computed from typed episode records; reports only format these.

Success is the mean +- std over seeds of each seed's success rate (pooling its tasks and episodes), with a
Wilson 95% interval on all episodes pooled. Records of machine errors (``probeflow_eval.errors``) are no
outcomes: every statistic leaves them out, and a summary only counts them. Steps, NFE, calls and latencies are per-chunk means over every
chunk of every episode (episodes weigh by their chunk count); latency percentiles are over episodes' means.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # records are duck-typed here, so aggregation never imports the run layer
    from probeflow_eval.run.records import EpisodeRecord


@dataclasses.dataclass(frozen=True)
class SolverSummary:
    solver: str  #: canonical spec
    label: str  #: the spelling the run's user gave (what tables show)
    episodes: int  #: episodes with an outcome (success or failure)
    errors: int  #: episodes a machine error stopped: in no rate, rerun on resume
    success_mean: float  #: mean over seeds of the per-seed success rate (0..1)
    success_std: float  #: std over seeds (ddof=1; 0 with one seed)
    success_ci95: tuple[float, float]  #: Wilson interval on all episodes pooled
    seeds: int
    chunks: int
    steps: float  #: mean integration steps N per chunk
    nfe: float  #: mean NFE per chunk
    calls: float  #: mean sequential velocity calls per chunk (NaN for records from before it was recorded)
    encoder_ms: float
    solver_ms: float
    total_ms: float
    solver_ms_p50: float
    solver_ms_p95: float
    total_ms_p50: float
    total_ms_p95: float
    similarity_p5: float  #: probe similarity S quantiles over chunks (NaN without a probe)
    similarity_p50: float
    similarity_p95: float
    probed_chunks: int  #: chunks with a probe similarity
    step_share: dict[int, float]  #: N -> share of chunks solved with N steps
    per_task: dict[str, float]  #: task -> success rate over all its episodes


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def is_outcome(record: EpisodeRecord) -> bool:
    """A success or a failure of the policy; False for a machine error (no outcome)."""
    return getattr(record, "error", None) is None


def summarize(records: Iterable[EpisodeRecord], labels: Mapping[str, str] | None = None,
              order: Sequence[str] = ()) -> list[SolverSummary]:
    """One summary per solver, in ``order`` (canonical specs) first, then in order of first appearance."""
    by_solver: dict[str, list[EpisodeRecord]] = defaultdict(list)
    errors: Counter[str] = Counter()
    for r in records:
        by_solver.setdefault(r.solver, [])  # a solver whose every episode errored still gets its row
        if is_outcome(r):
            by_solver[r.solver].append(r)
        else:
            errors[r.solver] += 1
    rank = {s: i for i, s in enumerate(order)}
    solvers = sorted(by_solver, key=lambda s: rank.get(s, len(rank)))
    return [_summary(s, (labels or {}).get(s, s), by_solver[s], errors[s]) for s in solvers]


def _summary(solver: str, label: str, recs: list[EpisodeRecord], errors: int = 0) -> SolverSummary:
    by_seed: dict[int, list[bool]] = defaultdict(list)
    by_task: dict[str, list[bool]] = defaultdict(list)
    for r in recs:
        by_seed[r.seed].append(r.success)
        by_task[r.task].append(r.success)
    rates = [float(np.mean(v)) for _, v in sorted(by_seed.items())] or [math.nan]
    solver_ms = _finite(r.solver_ms for r in recs)
    total_ms = _finite(r.total_ms for r in recs)
    sims = sorted(_finite(x for r in recs for x in r.chunk_similarity))
    steps = [n for r in recs for n in r.chunk_steps]
    return SolverSummary(
        solver=solver, label=label, episodes=len(recs), errors=errors,
        success_mean=float(np.mean(rates)), success_std=float(np.std(rates, ddof=1)) if len(rates) > 1 else 0.0,
        success_ci95=wilson(sum(r.success for r in recs), len(recs)), seeds=len(by_seed),
        chunks=sum(r.chunks for r in recs),
        steps=_weighted(recs, "steps"), nfe=_weighted(recs, "nfe"), calls=_weighted(recs, "calls"),
        encoder_ms=_weighted(recs, "encoder_ms"), solver_ms=_weighted(recs, "solver_ms"),
        total_ms=_weighted(recs, "total_ms"),
        solver_ms_p50=_pct(solver_ms, 50), solver_ms_p95=_pct(solver_ms, 95),
        total_ms_p50=_pct(total_ms, 50), total_ms_p95=_pct(total_ms, 95),
        similarity_p5=_quantile(sims, 0.05), similarity_p50=_quantile(sims, 0.5), similarity_p95=_quantile(sims, 0.95),
        probed_chunks=len(sims),
        step_share={n: c / len(steps) for n, c in sorted(Counter(steps).items())} if steps else {},
        per_task={t: float(np.mean(v)) for t, v in sorted(by_task.items())},
    )


def _finite(values: Iterable[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def _weighted(records: list[EpisodeRecord], key: str) -> float:
    """Per-chunk mean over all chunks of all episodes (episodes weigh by their chunk count)."""
    pairs = [(getattr(r, key), r.chunks) for r in records if r.chunks and math.isfinite(getattr(r, key))]
    den = sum(c for _, c in pairs)
    return sum(v * c for v, c in pairs) / den if den else math.nan


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _quantile(ordered: list[float], p: float) -> float:
    """The order statistic at ``floor(p * n)`` (what the committed reports print)."""
    return ordered[min(len(ordered) - 1, int(p * len(ordered)))] if ordered else math.nan


# ------------------------------------------------------------------ tables
def markdown_table(summaries: list[SolverSummary]) -> str:
    """The paper's Table I layout plus NFE, sequential calls (where recorded) and the pooled 95% interval."""
    calls = any(math.isfinite(s.calls) for s in summaries)
    errors = any(s.errors for s in summaries)  # the column appears only when a machine error was recorded
    lines = [
        "| Method | Avg steps | NFE |" + (" Calls |" if calls else "") + " Encoder ms | Solver ms | Total ms "
        "| Success % (mean ± std over seeds) | 95% CI |" + (" Errors (not counted) |" if errors else ""),
        "|---|---:|---:|" + ("---:|" if calls else "") + "---:|---:|---:|---:|---:|" + ("---:|" if errors else ""),
    ]
    for s in summaries:
        lo, hi = s.success_ci95
        lines.append(
            f"| `{s.label}` | {s.steps:.1f} | {s.nfe:.1f} |" + (f" {_or_dash(s.calls)} |" if calls else "")
            + f" {s.encoder_ms:.2f} | {s.solver_ms:.2f} | {s.total_ms:.2f} "
            f"| {100 * s.success_mean:.1f} ± {_std(s)} | {100 * lo:.0f}–{100 * hi:.0f} |"
            + (f" {s.errors} |" if errors else "")
        )
    return "\n".join(lines)


def _or_dash(value: float) -> str:
    """A per-chunk mean, or "-" where it was not recorded (runs from before the field existed)."""
    return f"{value:.1f}" if math.isfinite(value) else "-"


#: more tasks than this and the per-task table turns: one row per task, one column per method
_TASK_COLUMNS = 10


def per_task_table(summaries: list[SolverSummary], partition: Mapping[str, Sequence[str]] | None = None) -> str:
    """Success % per task and method, all seeds pooled; with many tasks, one row per task (grouped by
    ``partition``'s groups where given, a Group column naming each)."""
    tasks = sorted({t for s in summaries for t in s.per_task})
    if len(tasks) <= _TASK_COLUMNS:
        lines = ["| Method | " + " | ".join(tasks) + " |", "|---|" + "---:|" * len(tasks)]
        for s in summaries:
            lines.append(f"| `{s.label}` | " + " | ".join(f"{100 * s.per_task.get(t, math.nan):.0f}" for t in tasks) + " |")
        return "\n".join(lines)
    group_of = {t: g for g, members in (partition or {}).items() for t in members}
    rank = {g: i for i, g in enumerate(partition or {})}
    tasks.sort(key=lambda t: (rank.get(group_of.get(t, ""), len(rank)), t))
    grouped = bool(group_of)
    lines = ["| Task |" + (" Group |" if grouped else "") + "".join(f" `{s.label}` |" for s in summaries),
             "|---|" + ("---|" if grouped else "") + "---:|" * len(summaries)]
    for t in tasks:
        cells = "".join(f" {100 * s.per_task[t]:.0f} |" if t in s.per_task else " - |" for s in summaries)
        lines.append(f"| {t} |" + (f" {group_of.get(t, '-')} |" if grouped else "") + cells)
    return "\n".join(lines)


# ------------------------------------------------------------------ task groups
@dataclasses.dataclass(frozen=True)
class GroupSummary:
    """One method's success by task group (e.g. MetaWorld's difficulty levels), and the two averages papers
    report: over all episodes (every task weighs by its episodes) and over groups (Evo-1's "Average": every
    group weighs the same, however many tasks it has). Rates 0..1; averages as (mean, std) over seeds."""

    label: str
    groups: dict[str, float]  #: group -> success over all its episodes, seeds pooled
    episode_weighted: tuple[float, float]
    group_mean: tuple[float, float]


def group_summaries(records: Iterable[EpisodeRecord], summaries: list[SolverSummary],
                    partition: Mapping[str, Sequence[str]]) -> list[GroupSummary]:
    """Per method (in ``summaries``' order), success by the groups of ``partition`` that hold a task of the
    records; tasks outside every group are left out of the group columns and the group mean."""
    group_of = {t: g for g, members in partition.items() for t in members}
    cells: dict[str, dict[tuple[int, str], list[bool]]] = defaultdict(lambda: defaultdict(list))
    for r in filter(is_outcome, records):
        cells[r.solver][(r.seed, group_of.get(r.task, ""))].append(r.success)
    out = []
    for s in summaries:
        by_cell = cells[s.solver]
        names = [g for g in partition if any(g == key[1] for key in by_cell)]
        seeds = sorted({seed for seed, _ in by_cell})
        weighted = [float(np.mean([x for (sd, _), v in by_cell.items() if sd == seed for x in v])) for seed in seeds]
        means = [float(np.mean([np.mean(by_cell[(seed, g)]) for g in names if by_cell.get((seed, g))])) for seed in seeds]
        pooled = {g: float(np.mean([x for (_, gg), v in by_cell.items() if gg == g for x in v])) for g in names}
        out.append(GroupSummary(s.label, pooled, _mean_std(weighted), _mean_std(means)))
    return out


def _mean_std(values: list[float]) -> tuple[float, float]:
    return (float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else math.nan)


def group_table(rows: list[GroupSummary], partition: Mapping[str, Sequence[str]], tasks: Iterable[str]) -> str:
    """The group table; '' unless the records' tasks span two groups and some group pools two of them."""
    present = set(tasks)
    names = [g for g in partition if any(t in present for t in partition[g])]
    if len(names) < 2 or len(present) <= len(names):
        return ""
    counts = {g: sum(t in present for t in partition[g]) for g in names}

    def avg(pair: tuple[float, float]) -> str:
        mean, std = pair
        return f"{100 * mean:.1f} ± {100 * std:.1f}" if math.isfinite(std) else f"{100 * mean:.1f}"

    head = "".join(f" {g.replace('_', ' ')} ({counts[g]}) |" for g in names)
    lines = ["| Method |" + head + " Average, episode-weighted | Average, mean of groups |",
             "|---|" + "---:|" * (len(names) + 2)]
    for r in rows:
        cells = "".join(f" {100 * r.groups[g]:.1f} |" if g in r.groups else " - |" for g in names)
        lines.append(f"| `{r.label}` |{cells} {avg(r.episode_weighted)} | {avg(r.group_mean)} |")
    return "\n".join(lines)


def similarity_table(summaries: list[SolverSummary]) -> str:
    """ProbeFlow's probe S quantiles and step allocation, for the solvers that probe; '' when none does."""
    rows = [
        f"| `{s.label}` | {s.probed_chunks} | {s.similarity_p5:.4f} | {s.similarity_p50:.4f} | {s.similarity_p95:.4f} | "
        + ", ".join(f"N={n}: {100 * share:.0f}%" for n, share in s.step_share.items()) + " |"
        for s in summaries if s.probed_chunks
    ]
    if not rows:
        return ""
    return "\n".join(["| Method | chunks | S p5 | S p50 | S p95 | N share |", "|---|---:|---:|---:|---:|---|", *rows])


def _std(s: SolverSummary) -> str:
    """The std over seeds, or "n/a" with one seed (a 0 there would read as a measured spread)."""
    return f"{100 * s.success_std:.1f}" if s.seeds > 1 else "n/a (1 seed)"


# ------------------------------------------------------------------ against the best fixed step count
@dataclasses.dataclass(frozen=True)
class Paired:
    """Two solvers on the episodes both ran (same scenes, same noise): success difference and McNemar's test."""

    episodes: int
    a_only: int  #: episodes only the first solver succeeded on
    b_only: int
    difference: float  #: success rate a - b over the shared episodes (0..1 scale)
    p_value: float  #: exact two-sided McNemar (binomial on the discordant pairs)


def paired(records: Iterable[EpisodeRecord], a: str, b: str) -> Paired:
    """Compare solvers ``a`` and ``b`` (canonical specs) episode by episode."""
    outcome: dict[str, dict[tuple, bool]] = {a: {}, b: {}}
    for r in filter(is_outcome, records):
        if r.solver in outcome:
            outcome[r.solver][(r.suite, r.task, r.seed, r.episode)] = r.success
    shared = outcome[a].keys() & outcome[b].keys()
    a_only = sum(outcome[a][k] and not outcome[b][k] for k in shared)
    b_only = sum(outcome[b][k] and not outcome[a][k] for k in shared)
    diff = (a_only - b_only) / len(shared) if shared else math.nan
    return Paired(len(shared), a_only, b_only, diff, mcnemar_exact(a_only, b_only))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: 2 * P(X <= min(b, c)) for X ~ Binomial(b + c, 1/2), capped at 1."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def family(spec: str) -> str:
    """The registry name a spec belongs to (``euler``, ``probeflow``, ...): solvers of one family form a curve."""
    return spec.split(":", 1)[0]


def euler_steps(spec: str) -> int | None:
    """N of a fixed Euler spec, None for any other solver."""
    name, _, options = spec.partition(":")
    if name != "euler":
        return None
    n = dict(o.split("=", 1) for o in options.split(",") if o).get("n", "10")
    return int(n)


@dataclasses.dataclass(frozen=True)
class Baseline:
    """One solver against the fixed Euler step counts of the same run."""

    summary: SolverSummary
    cheapest_euler: SolverSummary | None  #: fewest-step Euler whose success reaches this solver's interval (>= its low end)
    euler_at_nfe: SolverSummary | None  #: the most-step Euler with NFE <= this solver's NFE
    versus: Paired | None  #: this solver against ``euler_at_nfe``, episode by episode
    dominated: bool  #: another solver has no more NFE and no less success, one of them strictly


def baselines(summaries: list[SolverSummary], records: list[EpisodeRecord]) -> list[Baseline]:
    eulers = sorted((s for s in summaries if euler_steps(s.solver) is not None), key=lambda s: euler_steps(s.solver))
    out = []
    for s in summaries:
        reaching = [e for e in eulers if e.success_mean >= s.success_ci95[0]]
        cheaper = [e for e in eulers if e.nfe <= s.nfe + 1e-9 and e.solver != s.solver]
        at_nfe = cheaper[-1] if cheaper else None
        dominated = any(o.nfe <= s.nfe and o.success_mean >= s.success_mean
                        and (o.nfe < s.nfe or o.success_mean > s.success_mean) for o in summaries if o is not s)
        out.append(Baseline(s, reaching[0] if reaching else None, at_nfe,
                            paired(records, s.solver, at_nfe.solver) if at_nfe else None, dominated))
    return out


def reference_solver(summaries: list[SolverSummary]) -> SolverSummary | None:
    """The most-step fixed Euler in the run (Euler-50 in the paper's set): the success to reach."""
    eulers = [s for s in summaries if euler_steps(s.solver) is not None]
    return max(eulers, key=lambda s: euler_steps(s.solver)) if eulers else None


def verdict(summaries: list[SolverSummary], records: list[EpisodeRecord]) -> str:
    """One sentence: the cheapest schedule that reaches the reference's success, against the cheapest fixed Euler."""
    ref = reference_solver(summaries)
    if ref is None:
        return "No fixed Euler in these runs, so no schedule can be compared with a fixed step count."
    lo = ref.success_ci95[0]
    reaching = sorted((s for s in summaries if s.success_mean >= lo), key=lambda s: (s.nfe, -s.success_mean))
    fixed = [s for s in reaching if euler_steps(s.solver) is not None]
    adaptive = [s for s in reaching if euler_steps(s.solver) is None]
    head = (f"Reaching `{ref.label}`'s success ({100 * ref.success_mean:.1f}%, within its 95% interval, >= "
            f"{100 * lo:.0f}%): the cheapest fixed step count is `{fixed[0].label}` at {fixed[0].nfe:.1f} NFE")
    if not adaptive:
        return head + "; no other schedule reaches it."
    best = adaptive[0]
    if best.nfe >= fixed[0].nfe:
        return (head + f", and no other schedule reaches it for less (the cheapest, `{best.label}`, takes "
                f"{best.nfe:.1f} NFE): fixed Euler wins here.")
    test = paired(records, best.solver, fixed[0].solver)
    return (head + f"; `{best.label}` reaches it at {best.nfe:.1f} NFE ({fixed[0].nfe / best.nfe:.2f}x fewer), "
            f"{100 * test.difference:+.1f} points against `{fixed[0].label}` on the same {test.episodes} episodes "
            f"(McNemar p = {test.p_value:.2g}): the adaptive schedule wins on NFE.")


def baseline_table(rows: list[Baseline]) -> str:
    lines = [
        "| Method | NFE | Success % | 95% CI | cheapest Euler reaching it | Euler with <= its NFE | paired Δ (points) "
        "| wins / losses | McNemar p | dominated |",
        "|---|---:|---:|---:|---|---|---:|---:|---:|---|",
    ]
    for b in rows:
        s, lo, hi = b.summary, *b.summary.success_ci95
        cheapest = f"`{b.cheapest_euler.label}`" if b.cheapest_euler else "none"
        if b.versus is None or b.euler_at_nfe is None:
            vs = "none | | | "
        else:
            vs = (f"`{b.euler_at_nfe.label}` | {100 * b.versus.difference:+.1f} | {b.versus.a_only} / {b.versus.b_only} "
                  f"| {b.versus.p_value:.2g}")
        lines.append(f"| `{s.label}` | {s.nfe:.1f} | {100 * s.success_mean:.1f} | {100 * lo:.0f}–{100 * hi:.0f} | "
                     f"{cheapest} | {vs} | {'yes' if b.dominated else ''} |")
    return "\n".join(lines)


# ------------------------------------------------------------------ offline error against closed-loop success
def spearman(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN with fewer than 3 pairs."""
    if len(xs) != len(ys) or len(xs) < 3:
        return math.nan

    def ranks(values: Sequence[float]) -> np.ndarray:
        order = np.argsort(values, kind="stable")
        r = np.empty(len(values))
        r[order] = np.arange(len(values), dtype=float)
        for v in set(values):  # ties share their mean rank
            tied = np.asarray(values) == v
            r[tied] = r[tied].mean()
        return r

    rx, ry = ranks(list(xs)), ranks(list(ys))
    if rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def offline_vs_closed_loop(summaries: list[SolverSummary], offline: Mapping[str, Mapping[str, float]]) -> tuple[str, float, float]:
    """A table of each solver's offline chunk error next to its closed-loop success, and Spearman's rho of
    success against the mean and the p95 error (over the solvers present in both)."""
    rows = [(s, offline[s.solver]) for s in summaries if s.solver in offline]
    lines = ["| Method | NFE (closed loop) | offline error mean | offline error p95 | success % |",
             "|---|---:|---:|---:|---:|"]
    lines += [f"| `{s.label}` | {s.nfe:.1f} | {o['error_mean']:.4f} | {o['error_p95']:.4f} | {100 * s.success_mean:.1f} |"
              for s, o in rows]
    success = [s.success_mean for s, _ in rows]
    return ("\n".join(lines), spearman([o["error_mean"] for _, o in rows], success),
            spearman([o["error_p95"] for _, o in rows], success))
