"""Calibration: pick a schedule's setting from recorded chunks, on some seeds, and check it on the others.

The paper leaves ProbeFlow's threshold to be calibrated per policy. Here a *family* proposes candidate
settings; each is replayed on the fit seeds' chunks (offline, no simulator), and the rule picks one:

- ``--tolerance E``: the cheapest candidate (mean NFE) whose error statistic is <= E;
- ``--nfe-budget B``: the candidate with the lowest error statistic whose mean NFE is <= B.

The statistic is the mean chunk error or its 95th percentile (``--statistic p95``: the tail, where the bad
chunks are). The pick is then measured on the held-out seeds next to fixed Euler picked by the same rule.
Families: ``euler`` (n), ``probeflow`` (epsilon, on a ``--base`` spec), ``probe_table`` (a monotone S -> N
table fitted per S band: each band's N is the fewest Euler steps that bring 95 % of its chunks within a
tolerance, for a grid of tolerances), ``ab2``, ``heun``, ``midpoint``, ``rk4``, ``dpmpp2m``, ``unipc`` (n),
``dense_jump`` (n and t_jump) and ``grid`` (a calibrated K-step time grid per K, ``schedule:times=...``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from probeflow_eval.core.registry import Registry
from probeflow_eval.offline.fidelity import (
    BATCH,
    DEFAULT_REFERENCE,
    ORACLE_MAX_STEPS,
    RecordedRun,
    Replay,
    euler_errors,
    oracle,
    rms_error,
    unique_seeds,
)
from probeflow_eval.solvers import make_solver

STATISTICS: dict[str, Callable[[np.ndarray], float]] = {
    "mean": lambda err: float(err.mean()),
    "p95": lambda err: float(np.quantile(err, 0.95)),
}


@dataclasses.dataclass(frozen=True)
class Measured:
    spec: str
    nfe: float
    error_mean: float
    error_p95: float

    @classmethod
    def of(cls, spec: str, nfe: np.ndarray | float, err: np.ndarray) -> Measured:
        return cls(spec, float(np.mean(nfe)), float(err.mean()), float(np.quantile(err, 0.95)))

    def stat(self, statistic: str) -> float:
        return self.error_mean if statistic == "mean" else self.error_p95


class SeedChunks:
    """One seed split's chunks: the replay, the reference actions and Euler-1..50's per-chunk errors."""

    def __init__(self, replay: Replay, reference: str) -> None:
        self.replay = replay
        self.reference = replay.solve(make_solver(reference))[0]

    @functools.cached_property
    def euler(self) -> np.ndarray:
        """[50, chunks]: Euler-1..50's error per chunk (1275 NFE per chunk: computed when first asked for)."""
        return euler_errors(self.replay, self.reference)

    def measure(self, spec: str) -> Measured:
        x1, nfe, _ = self.replay.solve(make_solver(spec))
        return Measured.of(make_solver(spec).spec, nfe.double().numpy(), rms_error(x1, self.reference))


Family = Callable[[SeedChunks, str], list[str]]  # (fit data, base spec) -> candidate specs
FAMILIES: Registry[Family] = Registry("calibration family")


@FAMILIES.register("euler")
def _euler(data: SeedChunks, base: str) -> list[str]:
    return [f"euler:n={n}" for n in range(1, ORACLE_MAX_STEPS + 1)]


@FAMILIES.register("probeflow")
def _probeflow(data: SeedChunks, base: str) -> list[str]:
    base = base or "probeflow"
    sep = "," if ":" in base else ":"
    return [f"{base}{sep}epsilon={eps:.3g}" for eps in np.geomspace(2e-4, 0.2, 31)]


@FAMILIES.register("probe_table")
def _probe_table(data: SeedChunks, base: str) -> list[str]:
    similarity = _similarities(data.replay)
    tolerances = np.geomspace(data.euler[-1].mean(), data.euler[0].mean(), 16)
    return sorted({fit_table(similarity, data.euler, float(tol)) for tol in tolerances})


@FAMILIES.register("ab2")
def _ab2(data: SeedChunks, base: str) -> list[str]:
    return [f"ab2:n={n}" for n in range(2, 21)]


def _steps_of(name: str, steps: range) -> Family:
    return lambda data, base: [f"{name}:n={n}" for n in steps]


FAMILIES.register("heun")(_steps_of("heun", range(1, 11)))  # 2 NFE per step
FAMILIES.register("midpoint")(_steps_of("midpoint", range(1, 11)))
FAMILIES.register("rk4")(_steps_of("rk4", range(1, 6)))  # 4 NFE per step
# the multistep solvers of diffusion models, on the flow: n NFE (on a flow they equal Euler-n for n <= 3 / n = 2)
FAMILIES.register("dpmpp2m")(_steps_of("dpmpp2m", range(2, 21)))
FAMILIES.register("unipc")(_steps_of("unipc", range(2, 21)))


#: the step counts the calibrated grids are searched for (``grid`` family: one optimised schedule per K)
GRID_STEPS = range(2, 11)


@FAMILIES.register("grid")
def _grid(data: SeedChunks, base: str) -> list[str]:
    """One calibrated time grid per step count K (``schedule:times=...``), each the lowest mean error found on the fit
    chunks (:func:`optimise_grid`)."""
    return [optimise_grid(data, k) for k in GRID_STEPS]


def schedule_spec(times: Sequence[float]) -> str:
    return "schedule:times=" + "/".join(f"{t:.4g}" for t in times)


def optimise_grid(data: SeedChunks, k: int, *, passes: int = 2, shrink: tuple[float, ...] = (0.5, 0.25, 0.1)) -> str:
    """The K-step Euler grid (``schedule:times=0/.../1``) with the lowest mean chunk error on ``data``, by a
    gradient-free pattern search started from the uniform grid.

    Each interior time in turn is moved towards either neighbour by a fraction of its gap (the fractions in
    ``shrink``, coarse to fine, ``passes`` sweeps each) and a move is kept only if it lowers the mean error of the
    whole replay. So the search optimises the true objective (a K-step solve's error against the reference, not a
    sum of per-step local errors as BOSS's dynamic program does, which is only a proxy for it once errors carry
    from step to step), keeps the grid strictly increasing, and can never end above the uniform grid it started
    from: uniform is a feasible point. Its cost is about ``2 (K - 1) x len(shrink) x passes`` replays of K NFE.
    """
    times = [i / k for i in range(k + 1)]
    best = data.measure(schedule_spec(times)).error_mean
    for fraction in shrink:
        for _ in range(passes):
            moved = False
            for i in range(1, k):
                for neighbour in (i - 1, i + 1):
                    trial = list(times)
                    trial[i] = round(times[i] + fraction * (times[neighbour] - times[i]), 4)
                    if not times[i - 1] < trial[i] < times[i + 1] or trial[i] == times[i]:
                        continue
                    error = data.measure(schedule_spec(trial)).error_mean
                    if error < best:
                        times, best, moved = trial, error, True
            if not moved:
                break
    return schedule_spec(times)


@FAMILIES.register("dense_jump")
def _dense_jump(data: SeedChunks, base: str) -> list[str]:
    return [f"dense_jump:n={n},t_jump={t:g}" for n in range(2, 13) for t in (0.5, 0.6, 0.7, 0.8)]


def _similarities(replay: Replay) -> np.ndarray:
    """ProbeFlow's probe S for every chunk (the probe is the same whatever N follows)."""
    from probeflow_eval.core import _tree

    solver = make_solver("probeflow")
    out = []
    with torch.inference_mode():
        for start in range(0, len(replay.chunks), BATCH):
            rows = torch.arange(start, min(start + BATCH, len(replay.chunks)))
            out.append(solver.solve(replay.model.velocity, replay.x0[rows], _tree.take(replay.cond, rows)).similarity)
    return torch.cat(out).double().numpy()


def fit_table(
    similarity: np.ndarray,
    euler: np.ndarray,
    tolerance: float,
    bands: int = 10,
    coverage: float = 0.95,
    n_max: int = 20,
) -> str:
    """A ``probe_table`` spec: S-quantile bands, each the fewest Euler steps (>= 2) meeting ``tolerance`` for
    ``coverage`` of its chunks (n_max where none does), made non-increasing in S."""
    edges = np.unique(np.quantile(similarity, np.linspace(0, 1, bands + 1)[1:-1]))
    band = np.searchsorted(edges, similarity, side="right")
    steps = []
    for b in range(len(edges) + 1):
        ok = (euler[1:n_max, band == b] <= tolerance).mean(axis=1) >= coverage if (band == b).any() else [True]
        steps.append(int(np.argmax(ok)) + 2 if np.any(ok) else n_max)
    for i in range(len(steps) - 2, -1, -1):  # a band of lower S never gets fewer steps than the one above it
        steps[i] = max(steps[i], steps[i + 1])
    keep = [i for i in range(len(edges)) if steps[i] != steps[i + 1]]  # drop thresholds between equal bands
    if not keep:
        return f"probe_table:s=1.0,n={steps[0]}/{steps[0]}"
    return (
        "probe_table:s="
        + "/".join(f"{edges[i]:.6g}" for i in keep)
        + ",n="
        + "/".join(str(steps[i]) for i in [*keep, len(steps) - 1])
    )


def pick(
    measured: list[Measured], statistic: str, tolerance: float | None, nfe_budget: float | None
) -> Measured | None:
    if tolerance is not None:
        ok = [m for m in measured if m.stat(statistic) <= tolerance]
        return min(ok, key=lambda m: (m.nfe, m.stat(statistic))) if ok else None
    ok = [m for m in measured if m.nfe <= nfe_budget]
    return min(ok, key=lambda m: (m.stat(statistic), m.nfe)) if ok else None


@dataclasses.dataclass
class Calibration:
    family: str
    rule: str
    statistic: str
    fit_seeds: list[int]
    test_seeds: list[int]
    fit_chunks: int
    test_chunks: int
    chosen: Measured  #: on the fit seeds
    chosen_test: Measured
    euler: Measured | None  #: fixed Euler picked by the same rule on the fit seeds
    euler_test: Measured | None
    oracle_test_nfe: float | None  #: with --tolerance: the per-chunk oracle's mean NFE on the test seeds


def calibrate(
    run: Path,
    family: str,
    *,
    tolerance: float | None = None,
    nfe_budget: float | None = None,
    statistic: str = "mean",
    base: str = "",
    fit_seeds: Sequence[int] | None = None,
    test_seeds: Sequence[int] | None = None,
    reference: str = DEFAULT_REFERENCE,
    source_solver: str | None = None,
) -> Calibration:
    from probeflow_eval.policies import set_single_thread

    proposer = check_request(family, tolerance, nfe_budget, statistic, base, fit_seeds, test_seeds, reference)
    recorded = RecordedRun.open(Path(run))
    fit_seeds, test_seeds = _fit_and_test(recorded, fit_seeds, test_seeds, source_solver)
    set_single_thread()
    fit = SeedChunks(recorded.replay(fit_seeds, source_solver, flag="--fit-seeds"), reference)
    test = SeedChunks(recorded.replay(test_seeds, source_solver, flag="--test-seeds"), reference)
    measured = [fit.measure(spec) for spec in proposer(fit, base)]
    chosen = pick(measured, statistic, tolerance, nfe_budget)
    rule = f"{statistic} error <= {tolerance:g}" if tolerance is not None else f"mean NFE <= {nfe_budget:g}"
    if chosen is None:
        best = min(measured, key=lambda m: m.stat(statistic))
        raise ValueError(
            f"no {family} setting meets {rule} on the fit seeds (best {statistic} error "
            f"{best.stat(statistic):.4g} at {best.nfe:.1f} NFE: {best.spec})"
        )
    euler = pick([fit.measure(spec) for spec in _euler(fit, "")], statistic, tolerance, nfe_budget)
    return Calibration(
        family,
        rule,
        statistic,
        list(fit_seeds),
        list(test_seeds),
        len(fit.replay.chunks),
        len(test.replay.chunks),
        chosen,
        test.measure(chosen.spec),
        euler,
        test.measure(euler.spec) if euler else None,
        oracle(test.euler, tolerance).nfe if tolerance is not None and statistic == "mean" else None,
    )


def check_request(
    family: str,
    tolerance: float | None,
    nfe_budget: float | None,
    statistic: str,
    base: str,
    fit_seeds: Sequence[int] | None,
    test_seeds: Sequence[int] | None,
    reference: str,
) -> Family:
    """Everything about a calibration that can be checked without the run, before anything is loaded (a bad
    flag found after the replay would cost minutes on a large run). Returns the family's proposer."""
    if (tolerance is None) == (nfe_budget is None):
        raise ValueError("give exactly one of --tolerance E and --nfe-budget B")
    if tolerance is not None and not tolerance > 0:
        raise ValueError(f"--tolerance must be > 0, got {tolerance}")
    if nfe_budget is not None and not nfe_budget >= 1:
        raise ValueError(f"--nfe-budget must be >= 1, got {nfe_budget}")
    if statistic not in STATISTICS:
        raise ValueError(f"--statistic must be one of {', '.join(STATISTICS)}, got {statistic!r}")
    proposer = FAMILIES.get(family)
    _check_base(family, base)
    make_solver(reference)
    unique_seeds(fit_seeds, "--fit-seeds")
    unique_seeds(test_seeds, "--test-seeds")
    return proposer


def _check_base(family: str, base: str) -> None:
    """--base is the probeflow family's spec to set epsilon on; every candidate it makes must be a solver."""
    from probeflow_eval.solvers import parse_spec

    if family != "probeflow":
        if base:
            raise ValueError(f"--base applies to the probeflow family only; --family {family} takes none, got {base!r}")
        return
    if base:
        name, options = parse_spec(base)
        if name != "probeflow":
            raise ValueError(f"--base must be a probeflow spec (e.g. probeflow:n_max=20), got {base!r}")
        if "epsilon" in options:
            raise ValueError(f"--base must not set epsilon: the calibration sets it, got {base!r}")
    for spec in _probeflow(None, base):  # type: ignore[arg-type]  # the probeflow grid needs no data
        make_solver(spec)


def _fit_and_test(
    recorded: RecordedRun, fit_seeds: Sequence[int] | None, test_seeds: Sequence[int] | None, source_solver: str | None
) -> tuple[list[int], list[int]]:
    """The fit and test seeds (defaults: all but the last, the last), checked against the seeds with chunks."""
    seeds = recorded.seeds(source_solver)
    fit = list(fit_seeds) if fit_seeds else seeds[:-1] if len(seeds) > 1 else seeds
    test = list(test_seeds) if test_seeds else [s for s in seeds if s not in fit] or fit
    if set(fit) & set(test) and len(seeds) > 1:
        raise ValueError(f"fit seeds {fit} and test seeds {test} overlap; hold some seeds out")
    recorded.select(fit, source_solver, flag="--fit-seeds")  # a seed without chunks is named before the replay
    recorded.select(test, source_solver, flag="--test-seeds")
    return fit, test


def markdown(c: Calibration) -> str:
    rows = [("fit", c.chosen, c.euler), ("test", c.chosen_test, c.euler_test)]
    lines = [
        f"Calibrated `{c.family}` for {c.rule}: fit on seeds {c.fit_seeds} ({c.fit_chunks} chunks), tested on "
        f"seeds {c.test_seeds} ({c.test_chunks} chunks).",
        "",
        "| seeds | setting | NFE | error mean | error p95 | fixed Euler by the same rule "
        "| NFE | error mean | error p95 |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|",
    ]
    for name, m, e in rows:
        euler = f"`{e.spec}` | {e.nfe:.2f} | {e.error_mean:.4g} | {e.error_p95:.4g}" if e else "none meets it | | |"
        lines.append(f"| {name} | `{m.spec}` | {m.nfe:.2f} | {m.error_mean:.4g} | {m.error_p95:.4g} | {euler} |")
    if c.oracle_test_nfe is not None:
        lines += [
            "",
            f"Per-chunk oracle on the test seeds (every chunk within the tolerance): {c.oracle_test_nfe:.2f} NFE.",
        ]
    if c.euler_test is not None and not math.isnan(c.euler_test.nfe):
        lines += [
            "",
            f"NFE ratio fixed Euler / calibrated on the test seeds: {c.euler_test.nfe / c.chosen_test.nfe:.2f}x.",
        ]
    return "\n".join(lines)
