"""``evaluate``: every (task, seed, episode, solver) of a config not yet in its run directory, then the summary.

Before anything is written, a **preflight** loads the policy and builds, resets (and, for videos, renders) one
env in this process, so a broken setup (a bad ``MUJOCO_GL``, unreadable weights, an unusable device, no
display for videos) is refused with nothing on disk, instead of becoming an error record per episode.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from probeflow_eval.core._io import check_output_dir
from probeflow_eval.core._progress import progress_bar
from probeflow_eval.results.aggregate import SolverSummary, summarize
from probeflow_eval.results.records import EpisodeRecord, RecordKey
from probeflow_eval.run.backends import SerialBackend, make_backend
from probeflow_eval.run.config import RunConfig
from probeflow_eval.run.interrupt import Interrupt, RunInterrupted
from probeflow_eval.run.rundir import EPISODES, MANIFEST, RunDir, read_manifest, scan_episodes
from probeflow_eval.run.video import FORMATS
from probeflow_eval.run.worker import Worker, make_units

#: the protocol whose runs get ``eval_info/`` (lerobot-eval's output) at the end of every ``evaluate``
LEROBOT = "lerobot"


class PreflightError(ValueError):
    """The setup cannot run one episode (refused before anything is written)."""


class RunErrors(Exception):
    """Raised by ``evaluate`` when episodes stopped on machine errors: they are recorded as errors, in no rate,
    and a rerun of the same command retries them. ``summaries`` holds what was written."""

    def __init__(self, summaries: list[SolverSummary], count: int, first: str) -> None:
        self.summaries, self.count, self.first = summaries, count, first
        super().__init__(f"{count} episode(s) stopped on a machine error and are in no rate (first: {first})")


def evaluate(
    config: RunConfig, out: str | Path, *, workers: int = 1, backend: str = "local", progress: bool = True
) -> list[SolverSummary]:
    """Run what ``out`` does not hold yet (resuming it); records are flushed as episodes end.

    With ``workers > 1`` units run in that many processes (spawned, one torch thread each); ``backend="ray"``
    runs them on Ray actors (a cluster from ``RAY_ADDRESS``, else a local one on loopback). The first Ctrl-C
    or SIGTERM cancels the episodes in flight, writes the summary of what finished and raises
    :class:`RunInterrupted`; a second one exits at once. Only one run writes a directory at a time.
    """
    from probeflow_eval.policies import set_single_thread

    out = Path(out)
    check_output_dir(out)  # a file, a dangling link or a read-only disk in the way: refused before the preflight
    runner = make_backend(backend, workers, out)  # bad --backend / --workers: refused before anything is written
    set_single_thread()  # before the manifest, which records the thread count
    worker = preflight(config, out) if work_remains(config, out) else None
    if isinstance(runner, SerialBackend):
        runner.worker = worker  # the serial backend runs on the policy and env the preflight built
    elif worker is not None:
        worker.close()
    with RunDir.open(out, config) as run, Interrupt() as interrupt, _Progress(config, run, progress) as bar:
        ran, started = [0], time.perf_counter()

        def emit(rec: EpisodeRecord) -> None:
            run.append(rec)
            bar.update(rec)
            ran[0] += 1

        runner.run(config, make_units(config, run.done), run.done, emit, interrupt)
        summaries = summarize(run.records, labels=run.labels, order=config.specs)
        wall = time.perf_counter() - started
        run.write_summary(
            summaries,
            throughput={
                "episodes": ran[0],
                "wall_s": wall,
                "episodes_per_minute": 60 * ran[0] / wall if ran[0] else None,
                "batch": config.batch,
                "workers": workers,
                "backend": backend,
            },
        )
        if config.protocol == LEROBOT:  # beside the summary, as lerobot-eval writes it (report eval-info: any run)
            run.write_eval_info()
        if interrupt.signum is not None:
            raise RunInterrupted(interrupt.signum, len(run.done), _total(config))
    errors = [r for r in run.records if r.is_error]
    if errors:
        raise RunErrors(summaries, len(errors), str(errors[0].error))
    return summaries


def preflight(config: RunConfig, out: Path) -> Worker:
    """Load the policy and build, reset (and render, for videos) the first task's env, in this process."""
    from probeflow_eval.run.episode import episode_seed

    stage = "loading the policy"
    try:
        worker = Worker(config, out)
        stage = f"building the {config.suite} env for {config.tasks[0]}"
        env = worker._env(config.tasks[0], bool(config.videos))
        stage = f"resetting the {config.tasks[0]} env"
        env.reset(seed=episode_seed(config.seeds[0], 0))
        if config.videos:
            stage = "rendering a video frame"
            env.render()
            stage = f"encoding a test {config.video_format} video"
            FORMATS.get(config.video_format).check()  # a missing encoder is refused here, not per episode
    except (ValueError, FileNotFoundError) as err:
        raise PreflightError(f"preflight ({stage}): {err}") from None
    except Exception as err:  # noqa: BLE001 - any failure here would fail every episode the same way
        raise PreflightError(
            f"preflight ({stage}) failed, so no episode could run; nothing was written: {type(err).__name__}: {err}"
        ) from None
    return worker


def work_remains(config: RunConfig, out: Path) -> bool:
    """False when ``out`` already holds an outcome for every episode of ``config`` (a rerun only prints)."""
    if not (out / MANIFEST).is_file():
        return True
    try:
        records = scan_episodes(out / EPISODES, read_manifest(out)["config"]).records
    except (OSError, ValueError):
        return True  # opening the directory will say what is wrong with it
    done: set[RecordKey] = {r.key() for r in records if not r.is_error}
    return any(
        (config.suite, t, s, e, spec) not in done
        for t in config.tasks
        for s in config.seeds
        for e in range(config.episodes)
        for spec in config.specs
    )


def _total(config: RunConfig) -> int:
    return len(config.tasks) * len(config.seeds) * config.episodes * len(config.solvers)


class _Progress:
    """A rich progress bar with the running success rate per solver."""

    def __init__(self, config: RunConfig, run: RunDir, enabled: bool) -> None:
        self.labels = run.labels
        self.wins: Counter[str] = Counter()
        self.runs: Counter[str] = Counter()
        self.videos = 0 if config.videos else None  #: videos this command wrote (``--videos``)
        self.bar = progress_bar(enabled)
        self.handle = self.bar.add_task("episodes", total=_total(config), completed=len(run.done), sr="")

    def update(self, rec: EpisodeRecord) -> None:
        self.wins[rec.solver] += rec.success
        self.runs[rec.solver] += 1
        sr = "  ".join(f"{self.labels.get(s, s)}: {self.wins[s] / n:.2f}" for s, n in self.runs.items())
        if self.videos is not None:
            self.videos += rec.video is not None
            sr += f"  videos: {self.videos}"
        self.bar.update(self.handle, advance=1, description=f"{rec.task} seed {rec.seed}", sr=sr)

    def __enter__(self) -> _Progress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)
