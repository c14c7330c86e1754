"""Offline fidelity: replay recorded chunks under any solver, without the simulator.

A run made with ``--record-chunks`` stores, per action chunk, the encoder's inputs and the noise. Replaying
``encode`` once and then each solver from the same noise gives every solver's chunk for the same closed-loop
states; its error against a reference solve (default ``euler:n=200``) is measured as the RMS over the whole
chunk in the policy's normalised action space (the space the flow lives in). The **oracle** is the fewest
Euler steps that bring a chunk within a tolerance: per-chunk allocation with perfect knowledge, the lower
bound any adaptive schedule that integrates with Euler can reach.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from probeflow_eval.core._io import OutputError, check_outputs, make_dir, write_bytes, write_text
from probeflow_eval.results.aggregate import quantile
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.run.chunks import CHUNKS, ChunkSet, read_chunk_files, with_chunks
from probeflow_eval.run.config import SolverChoice, _check_solvers, canonical_spec
from probeflow_eval.run.rundir import labels_of, pinned_policy, read_run
from probeflow_eval.solvers import Solver, make_solver

DEFAULT_REFERENCE = "euler:n=200"
DEFAULT_TOLERANCE = 0.02  # normalised RMS; about Euler-10's mean error on the bundled benchmark policies
ORACLE_MAX_STEPS = 50
BATCH = 4096


@dataclasses.dataclass(frozen=True)
class SolverFidelity:
    label: str
    spec: str
    family: str  #: the solver's registry name (curves are drawn per family)
    chunks: int
    nfe: float  #: mean per chunk
    error_mean: float
    error_p50: float
    error_p95: float
    above_tolerance: float  #: share of chunks whose error exceeds the tolerance
    ms_b1: float  #: median solve ms for one chunk (batch 1), over a sample spread evenly over the chunks


@dataclasses.dataclass(frozen=True)
class Oracle:
    tolerance: float
    nfe: float  #: mean fewest Euler steps meeting the tolerance
    nfe_with_probe: (
        float  #: the same, where a 2-evaluation probe must be paid to learn it (max(N, 2) + 1 unless N <= 2)
    )
    unmet: float  #: share of chunks no N <= ORACLE_MAX_STEPS brings within the tolerance
    steps: np.ndarray  #: per chunk (ORACLE_MAX_STEPS + 1 where unmet)
    #: the fewest uniform Euler steps within the tolerance on >= 95% of chunks (None: no N <= ORACLE_MAX_STEPS)
    uniform_p95: int | None = None

    @property
    def median(self) -> float:
        return float(np.median(self.steps))

    @property
    def share_4x_median(self) -> float:
        """How heterogeneous the chunks are: the share needing >= 4x the median chunk's steps."""
        return float((self.steps >= 4 * self.median).mean())

    @property
    def saving(self) -> float | None:
        """What a per-chunk step count could save: uniform_p95 / the oracle's mean NFE."""
        return None if self.uniform_p95 is None else self.uniform_p95 / self.nfe


@dataclasses.dataclass
class FidelityResult:
    run: Path
    reference: str
    tolerance: float
    chunks: int
    rows: list[SolverFidelity]
    oracle: Oracle
    oracle_curve: list[tuple[float, float, float]]  #: (tolerance, mean oracle NFE, mean error at the oracle's N)
    seconds: float


class Replay:
    """One policy's model and a set of chunks, encoded once; solves them under any solver."""

    def __init__(self, policy: Any, chunks: ChunkSet) -> None:
        self.model = policy.model
        self.chunks = chunks
        with torch.inference_mode():
            self.device = device = _device(self.model)
            self.cond = self.model.encode(
                {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in chunks.obs.items()}
            )
            self.x0 = chunks.x0.to(device)

    def solve(self, solver: Solver) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x1 [N, H, A], NFE [N] and steps [N] for every chunk, in batches (with torch's fast batched kernels: a
        chunk's result may differ from its batch-1 solve by float32 rounding)."""
        from probeflow_eval.core import _tree
        from probeflow_eval.policies.models import batch_kernels

        outs = []
        with torch.inference_mode(), batch_kernels():
            for start in range(0, len(self.chunks), BATCH):
                rows = torch.arange(start, min(start + BATCH, len(self.chunks)), device=self.x0.device)
                outs.append(solver.solve(self.model.velocity, self.x0[rows], _tree.take(self.cond, rows)))
        return tuple(torch.cat([getattr(o, k) for o in outs]) for k in ("x1", "nfe", "steps"))

    def time_b1(self, solver: Solver, sample: int) -> float:
        """Median ms of batch-1 solves over ``sample`` chunks spread evenly over the set."""
        from probeflow_eval.core import _tree

        times = []
        with torch.inference_mode():
            for i in np.unique(np.linspace(0, len(self.chunks) - 1, min(sample, len(self.chunks))).astype(int)):
                row = torch.tensor([int(i)], device=self.x0.device)
                x0, cond = self.x0[row], _tree.take(self.cond, row)
                start = time.perf_counter()
                solver.solve(self.model.velocity, x0, cond)
                times.append(1e3 * (time.perf_counter() - start))
        return float(np.median(times)) if times else math.nan


def _device(model: Any) -> Any:
    return next(iter(model.parameters())).device if hasattr(model, "parameters") else "cpu"


def rms_error(x: torch.Tensor, reference: torch.Tensor) -> np.ndarray:
    """Per-chunk RMS over every action of the chunk."""
    return (x.double() - reference.double()).pow(2).flatten(1).mean(1).sqrt().cpu().numpy()


def euler_errors(replay: Replay, reference: torch.Tensor, max_steps: int = ORACLE_MAX_STEPS) -> np.ndarray:
    """[max_steps, N]: per-chunk error of Euler-1 .. Euler-max_steps."""
    return np.stack([rms_error(replay.solve(make_solver("euler", n=n))[0], reference) for n in range(1, max_steps + 1)])


def oracle(errors: np.ndarray, tolerance: float) -> Oracle:
    """The fewest Euler steps per chunk meeting ``tolerance``, from ``euler_errors``."""
    ok = errors <= tolerance
    met = ok.any(axis=0)
    steps = np.where(met, ok.argmax(axis=0) + 1, errors.shape[0] + 1)
    with_probe = np.where(steps <= 2, 2, steps + 1)
    share_ok = ok.mean(axis=1)  # per uniform N
    uniform = int(np.argmax(share_ok >= 0.95)) + 1 if (share_ok >= 0.95).any() else None
    return Oracle(tolerance, float(steps.mean()), float(with_probe.mean()), float(1 - met.mean()), steps, uniform)


def unique_seeds(seeds: Sequence[int] | None, flag: str = "--seeds") -> list[int] | None:
    """``seeds`` as a list, or ValueError naming a seed given twice (it would weigh its chunks twice)."""
    if seeds is None:
        return None
    twice = sorted({s for s in seeds if list(seeds).count(s) > 1})
    if twice:
        raise ValueError(f"{flag} names seed(s) {', '.join(map(str, twice))} more than once; give each seed once")
    return list(seeds)


@dataclasses.dataclass
class RecordedRun:
    """A run's manifest, pinned policy and the records that have chunk files: read once and cheaply (no chunk
    file is opened, no model loaded), so seeds and solvers are checked before any replay."""

    path: Path
    manifest: dict[str, Any]
    policy_spec: str
    records: list[EpisodeRecord]

    @classmethod
    def open(cls, run: Path) -> RecordedRun:
        manifest, records = read_run(run)
        return cls(Path(run), manifest, pinned_policy(manifest, Path(run)), with_chunks(Path(run), records))

    def seeds(self, source_solver: str | None = None) -> list[int]:
        return sorted({r.seed for r in self._recorded_under(source_solver)})

    def _recorded_under(self, source_solver: str | None) -> list[EpisodeRecord]:
        spec = canonical_spec(source_solver) if source_solver else None
        found = [r for r in self.records if spec is None or r.solver == spec]
        if not found:
            solvers = ", ".join(sorted({r.solver for r in self.records}))
            raise ValueError(
                f"--recorded-under {source_solver}: {self.path} recorded no chunks under {spec}; "
                f"it recorded chunks under: {solvers}"
            )
        return found

    def select(
        self, seeds: Sequence[int] | None = None, source_solver: str | None = None, flag: str = "--seeds"
    ) -> list[EpisodeRecord]:
        """The records of ``seeds`` (all if None) recorded under ``source_solver`` (any if None); ValueError
        naming the seeds that have chunks when one asked for has none."""
        pool = self._recorded_under(source_solver)
        seeds = unique_seeds(seeds, flag)
        have = sorted({r.seed for r in pool})
        absent = sorted(set(seeds or ()) - set(have))
        if absent:
            under = f" under {canonical_spec(source_solver)}" if source_solver else ""
            raise ValueError(
                f"{flag}: no recorded chunks{under} for seed(s) {', '.join(map(str, absent))}; "
                f"{self.path} has chunks for seeds {', '.join(map(str, have))}"
            )
        return [r for r in pool if seeds is None or r.seed in seeds]

    def replay(
        self,
        seeds: Sequence[int] | None = None,
        source_solver: str | None = None,
        max_chunks: int | None = None,
        flag: str = "--seeds",
    ) -> Replay:
        chunks = read_chunk_files(self.path, self.select(seeds, source_solver, flag), self.takes)
        if max_chunks is not None and len(chunks) > max_chunks:
            chunks = chunks.subset(list(range(max_chunks)))
        return Replay(self.policy, chunks)

    def takes(self, obs: dict[str, Any], x0: torch.Tensor) -> tuple[str, str] | None:
        """None when the pinned policy takes a chunk of these inputs (one row each), else (expected, found): the
        per-chunk shapes of its noise and an encoder that accepts the observation."""
        model = self.policy.model
        want, got = [model.horizon, model.action_dim], list(x0.shape[1:])
        if got != want:
            return f"the per-chunk shapes the policy takes: x0 {want} (its horizon, action_dim)", f"x0 {got}"
        device = _device(model)
        try:
            with torch.inference_mode():
                model.encode({k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in obs.items()})
        except Exception as err:  # noqa: BLE001 - any refusal of the encoder means inputs it cannot take
            shapes = {f"obs.{k}": list(v.shape[1:]) if isinstance(v, torch.Tensor) else "list" for k, v in obs.items()}
            return "the per-chunk shapes the policy's encoder takes", f"{shapes}, which it refused ({_one(err)})"
        return None

    @functools.cached_property
    def policy(self) -> Any:
        """The pinned policy, loaded once, fed the run's suite (a LeRobot policy needs it to map observations)."""
        from probeflow_eval.policies import load_policy

        return load_policy(self.policy_spec, device="cpu", suite=self.manifest["config"].get("suite"))


def _one(err: BaseException) -> str:
    return " ".join(f"{type(err).__name__}: {err}".split())[:200]


def load_replay(
    run: Path, seeds: Sequence[int] | None = None, source_solver: str | None = None, max_chunks: int | None = None
) -> tuple[Replay, dict[str, Any]]:
    recorded = RecordedRun.open(run)
    return recorded.replay(seeds, source_solver, max_chunks), recorded.manifest


def check_request(
    solvers: Sequence[str], reference: str, tolerance: float, seeds: Sequence[int] | None, max_chunks: int | None
) -> list[SolverChoice]:
    """Everything about a fidelity request that can be checked without the run: one line each, before any work."""
    if not tolerance > 0:
        raise ValueError(f"--tolerance must be > 0, got {tolerance}")
    if max_chunks is not None and max_chunks < 1:
        raise ValueError(f"--max-chunks must be >= 1, got {max_chunks}")
    make_solver(reference)
    unique_seeds(seeds)
    choices = tuple(SolverChoice.parse(s) for s in solvers)
    _check_solvers(choices)  # one solver in two spellings would be two rows of one measurement
    return list(choices)


def fidelity(
    run: Path,
    solvers: Sequence[str],
    *,
    reference: str = DEFAULT_REFERENCE,
    tolerance: float = DEFAULT_TOLERANCE,
    seeds: Sequence[int] | None = None,
    source_solver: str | None = None,
    max_chunks: int | None = None,
    time_sample: int = 64,
) -> FidelityResult:
    """Every solver's chunk error against ``reference``, NFE and batch-1 ms, plus the per-chunk Euler oracle."""
    from probeflow_eval.policies import set_single_thread

    started = time.perf_counter()
    choices = check_request(solvers, reference, tolerance, seeds, max_chunks)
    recorded = RecordedRun.open(Path(run))
    set_single_thread()  # ms are one-thread latencies, as in runs; tiny batched ops gain nothing from more threads
    replay = recorded.replay(seeds, source_solver, max_chunks)
    ref = replay.solve(make_solver(reference))[0]
    rows = []
    for choice in choices:
        x1, nfe, _ = replay.solve(choice.solver)
        err = rms_error(x1, ref)
        ms = replay.time_b1(choice.solver, time_sample)
        rows.append(
            SolverFidelity(
                choice.label,
                choice.spec,
                choice.solver.name,
                len(err),
                float(nfe.double().mean()),
                float(err.mean()),
                quantile(err, 0.5),
                quantile(err, 0.95),
                float((err > tolerance).mean()),
                ms,
            )
        )
    errors = euler_errors(replay, ref)
    curve = [
        (tol, o.nfe, float(np.take_along_axis(errors, np.minimum(o.steps, len(errors))[None] - 1, 0).mean()))
        for tol in np.geomspace(errors[-1].mean(), errors[0].mean(), 12)
        for o in [oracle(errors, float(tol))]
    ]
    return FidelityResult(
        Path(run),
        make_solver(reference).spec,
        tolerance,
        len(replay.chunks),
        rows,
        oracle(errors, tolerance),
        curve,
        time.perf_counter() - started,
    )


# ------------------------------------------------------------------ output
def markdown(result: FidelityResult) -> str:
    o = result.oracle
    lines = [
        f"{result.chunks} recorded chunks of `{result.run}`; error = RMS over the chunk in normalised action space "
        f"against `{result.reference}`; tolerance {result.tolerance:g}; ms = median batch-1 solve on this machine.",
        "",
        "| Solver | NFE | Error mean | p50 | p95 | > tolerance | ms (B=1) |",
        "|---|---:|---:|---:|---:|---:|---:|",
        *[
            f"| `{r.label}` | {r.nfe:.2f} | {r.error_mean:.4g} | {r.error_p50:.4g} | {r.error_p95:.4g} "
            f"| {100 * r.above_tolerance:.1f}% | {r.ms_b1:.2f} |"
            for r in result.rows
        ],
        f"| oracle (fewest Euler steps per chunk with error <= {result.tolerance:g}) | {o.nfe:.2f} | | | "
        f"| {100 * o.unmet:.1f}% | |",
        f"| oracle, paying ProbeFlow's 2-evaluation probe | {o.nfe_with_probe:.2f} | | | | | |",
        "",
        _heterogeneity(o),
        "",
        f"Replayed in {result.seconds:.1f} s.",
    ]
    return "\n".join(lines)


def plot_png(result: FidelityResult) -> bytes | None:
    """NFE against mean error, one curve per solver family, the oracle as the lower bound: PNG bytes (None
    without matplotlib), so the file goes through the one safe writer like every other output."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    families: dict[str, list[SolverFidelity]] = {}
    for r in result.rows:
        families.setdefault(r.family, []).append(r)
    for family, rows in families.items():
        rows = sorted(rows, key=lambda r: r.nfe)
        ax.plot([r.nfe for r in rows], [r.error_mean for r in rows], "o-", label=family)
    ax.plot([c[1] for c in result.oracle_curve], [c[2] for c in result.oracle_curve], "k--", label="per-chunk oracle")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("mean NFE per chunk (log)")
    ax.set_ylabel(f"mean chunk RMS error vs {result.reference} (log)")
    ax.set_title("Offline fidelity on recorded chunks")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    return buffer.getvalue()


def _heterogeneity(o: Oracle) -> str:
    """One sentence: how unequal the chunks' needs are, and what a per-chunk step count could save at most."""
    share = f"{100 * o.share_4x_median:.1f}% of chunks need >= 4x the median chunk's {o.median:g} steps"
    if o.uniform_p95 is None:
        return f"Heterogeneity: {share}; no uniform Euler up to {ORACLE_MAX_STEPS} steps meets the tolerance on 95%."
    return (
        f"Heterogeneity: {share}; the fewest uniform Euler steps within the tolerance on 95% of chunks is "
        f"{o.uniform_p95}, {o.saving:.2f}x the oracle's mean (the most a per-chunk step count could save here)."
    )


def to_json(result: FidelityResult) -> dict[str, Any]:
    o = result.oracle
    return {
        "run": str(result.run),
        "reference": result.reference,
        "tolerance": result.tolerance,
        "chunks": result.chunks,
        "rows": [dataclasses.asdict(r) for r in result.rows],
        "oracle": {
            "tolerance": o.tolerance,
            "nfe": o.nfe,
            "nfe_with_probe": o.nfe_with_probe,
            "unmet": o.unmet,
            "median": o.median,
            "share_4x_median": o.share_4x_median,
            "uniform_p95": o.uniform_p95,
        },
        "oracle_curve": [list(c) for c in result.oracle_curve],
        "seconds": result.seconds,
    }


def labels_for(run: Path) -> dict[str, str]:
    """The run's own solvers (spec -> label): what ``fidelity`` replays when no --solver is given."""
    from probeflow_eval.run.rundir import read_manifest

    return labels_of(read_manifest(run))


def report_paths(out: Path) -> tuple[Path, Path, Path]:
    """``--out`` and the JSON and PNG written beside it. Only a .md name is taken: any other suffix would make
    the JSON (``with_suffix``) the markdown itself, or hide it behind a name nobody asked for."""
    out = Path(out)
    if out.suffix != ".md":
        raise OutputError(f"--out must name a markdown file ending in .md (the JSON and PNG go beside it), got {out}")
    return out, out.with_suffix(".json"), out.with_suffix(".png")


def run_inputs(run: Path) -> list[Path]:
    """Every file of a run directory that fidelity reads, which no output may replace."""
    from probeflow_eval.run.rundir import ARCHIVED, EPISODES, MANIFEST, REJECTED, SUMMARY

    run = Path(run)
    chunks = sorted(p for p in (run / CHUNKS).rglob("*") if p.is_file()) if (run / CHUNKS).is_dir() else []
    return [run / name for name in (MANIFEST, SUMMARY, EPISODES, ARCHIVED, REJECTED)] + chunks


def check_report(run: Path, out: Path, overwrite: bool = False) -> None:
    """Refuse, before the replay, a report that would replace one of the run's files or (without ``overwrite``)
    an existing file."""
    md, js, png = report_paths(out)
    try:
        check_outputs([md, js, png], inputs=run_inputs(run), overwrite=overwrite)
    except OutputError as err:
        raise OutputError(f"{err} (--out {md} writes {js.name} and {png.name} beside it)") from None


def write_report(result: FidelityResult, out: Path, command: str, overwrite: bool = False) -> list[Path]:
    """The markdown (with its reproducing ``command``), its JSON and, with matplotlib, the PNG plot."""
    from probeflow_eval.core._json import dumps

    check_report(result.run, out, overwrite)
    md, js, png = report_paths(out)
    make_dir(md.parent)
    figure = plot_png(result)
    if figure is not None:
        write_bytes(png, figure)
    image = f"![NFE vs error]({png.name})\n\n" if figure else ""
    write_text(md, f"# Offline fidelity\n\n{markdown(result)}\n\n{image}Made with `{command}`.\n")
    write_text(js, dumps({**to_json(result), "command": command}, indent=2) + "\n")
    return [md, js, *([png] if figure else [])]
