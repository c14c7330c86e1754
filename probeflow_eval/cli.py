"""The ``probeflow-eval`` command line."""

from __future__ import annotations

if __name__ == "__main__":  # `python -m probeflow_eval.cli` is `python -m probeflow_eval`: quiet before the imports
    import runpy

    runpy.run_module("probeflow_eval", run_name="__main__", alter_sys=True)
    raise SystemExit(0)

import errno
import functools
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape
from rich.table import Table

from probeflow_eval.core._progress import console

app = typer.Typer(
    name="probeflow-eval",
    help="Pick the flow solver for your policy: success rate and latency, measured.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


#: Exit codes, the same for every command (docs/reliability.md "Exit codes"). EXIT_UNDECIDED: ``recommend``
#: finished, but its evidence cannot separate candidates, so it names no spec (its last line says so; a script's
#: ``set -e`` stops there instead of passing that line on as a solver).
EXIT_OK, EXIT_FAULT, EXIT_REFUSED, EXIT_UNDECIDED = 0, 1, 2, 3
#: The reader of stdout went away (``| head``): 128 + SIGPIPE, what a shell reports for any program it stopped.
EXIT_CLOSED_PIPE = 128 + signal.SIGPIPE
EXIT_INTERRUPTED = 128 + signal.SIGINT
#: OSErrors that mean the user named a path that cannot be used (refused), not a machine fault mid-work.
_BAD_PATH = {
    errno.ENOENT,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.EACCES,
    errno.EPERM,
    errno.ELOOP,
    errno.EROFS,
    errno.ENAMETOOLONG,
}


def _one_line(err: BaseException) -> str:
    text = str(err)
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        text = f"{err.filename}: {err.strerror}"
    return " ".join(text.split())


def boundary(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The one error boundary of every command: the project's errors and OSError become one line on stderr.

    Bad input (ValueError, a missing file, a missing optional dependency, a path that cannot be used) exits 2;
    a machine fault during the work (a full disk, an I/O error) or a diverged training exits 1. A bug still
    shows its traceback, so it can be reported. A reader that stopped reading (``| head -1``) ends the command
    with 141 and nothing on stderr, as a shell reports any program SIGPIPE stopped; a Ctrl-C before the command's
    own handler is in place (``run``'s and ``collect``'s clean stop) is one line and 130.
    """
    from probeflow_eval.envs import MissingDependencyError

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except BrokenPipeError as err:
            if not _reader_gone():
                typer.echo(f"error: {_one_line(err)}", err=True)  # a pipe of the work's own (a worker's)
                raise typer.Exit(EXIT_FAULT) from None
            raise typer.Exit(EXIT_CLOSED_PIPE) from None
        except (ValueError, MissingDependencyError, OSError, FloatingPointError) as err:
            typer.echo(f"error: {_one_line(err)}", err=True)
            raise typer.Exit(_exit_code(err)) from None
        except KeyboardInterrupt:  # a Ctrl-C before a command's own handler (run's, collect's) is in place
            typer.echo("interrupted", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    return wrapper


def _reader_gone() -> bool:
    """True when stdout or stderr is a pipe whose reader closed it (``| head -1``): stopping to read is normal,
    so the command leaves quietly. Python's "Note on SIGPIPE": the closed stream's descriptor is pointed at
    devnull, so the buffered rest is dropped there at exit instead of raising again."""
    import select

    gone = []
    for stream in (sys.stdout, sys.stderr):
        try:
            fd = stream.fileno()
            poll = select.poll()
            poll.register(fd, select.POLLOUT)
            if any(events & select.POLLERR for _, events in poll.poll(0)):  # a pipe with no reader left
                gone.append(fd)
        except (AttributeError, OSError, ValueError):  # no descriptor (a test's capture), or closed
            continue
    for fd in gone:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    return bool(gone)


def _exit_code(err: BaseException) -> int:
    if isinstance(err, (FileNotFoundError, PermissionError, NotADirectoryError, IsADirectoryError)):
        return EXIT_REFUSED
    if isinstance(err, OSError):
        return EXIT_REFUSED if err.errno in _BAD_PATH else EXIT_FAULT
    return EXIT_FAULT if isinstance(err, FloatingPointError) else EXIT_REFUSED


@app.callback()
def _root() -> None:
    """Pick the flow solver for your policy: success rate and latency, measured."""


@app.command("solvers")
@boundary
def solvers_command() -> None:
    """List the registered solvers with their options and defaults (spec: NAME[:key=value,...])."""
    from probeflow_eval.solvers import SOLVERS

    table = Table(title="Registered solvers", show_lines=True)
    table.add_column("name", style="bold")
    table.add_column("what it is")
    table.add_column("options (default)")
    for name, cls in SOLVERS.items():
        opts = "\n".join(
            escape(f"{o.name}: {o.type_name} = {o.default_text}") + f"  [dim]{escape(o.doc)}[/dim]"
            for o in cls.options()
        )
        table.add_row(name, cls.summary(), opts)
    console().print(table)


@app.command("protocols")
@boundary
def protocols_command() -> None:
    """List the evaluation protocols (`run --protocol NAME`): budgets per suite, render size, image timing,
    instructions, default seeds; then where each is read from and what it does not reproduce."""
    from probeflow_eval.envs.protocols import get_protocol, list_protocols, protocols_markdown

    typer.echo(protocols_markdown() + "\n")
    for name in list_protocols():
        protocol = get_protocol(name)
        typer.echo(f"{name}: {protocol.summary}. Source: {protocol.source}. Seeds: {protocol.seed_note}.")
        for difference in protocol.differences:
            typer.echo(f"  not reproduced: {difference}")


@app.command("latency-profiles")
@boundary
def latency_profiles_command() -> None:
    """List the bundled device profiles (`run --latency profile:NAME`): each a linear latency model, base ms plus
    ms per sequential velocity call, with the source of its numbers."""
    from probeflow_eval.run.latency import PROFILES

    for name, p in PROFILES.items():
        typer.echo(f"{name}: {p.base_ms:.2f} ms + {p.per_call_ms:.3f} ms per call. Source: {p.source}.")


def _train_option(name: str, text: str) -> Any:
    """A ``train`` option ``--name``: None is "not given", and the help shows TrainConfig's default for ``name``."""
    import dataclasses

    from probeflow_eval.core._command import with_default
    from probeflow_eval.demos.train import TrainConfig

    default = {f.name: f.default for f in dataclasses.fields(TrainConfig)}[name]
    return typer.Option(None, "--" + name.replace("_", "-"), help=with_default(text, default).strip())


@app.command("train")
@boundary
def train_command(
    data: Path = typer.Option(..., "--data", help="demonstration dataset directory (from `probeflow-eval collect`)"),
    out: Path = typer.Option(..., "--out", help="checkpoint directory to write"),
    tasks: str | None = typer.Option(None, "--tasks", help="comma-separated tasks to train on (default: all)"),
    state_keys: str | None = typer.Option(
        None,
        "--state-keys",
        help="comma-separated regexes over the state's slice "
        "names (meta.json state_layout) to train on, e.g. 'robot0_eef_pos,robot0_gripper_qpos,.*_pos' "
        "(default: the whole state)",
    ),
    steps: int | None = _train_option("steps", "optimiser iterations"),
    seed: int | None = _train_option("seed", "seed for weights, batches and noise"),
    horizon: int | None = _train_option("horizon", "action chunk length H"),
    n_action_steps: int | None = _train_option("n_action_steps", "actions executed per chunk K"),
    arch: str | None = _train_option("arch", "velocity head: film_mlp or dit"),
    width: int | None = _train_option("width", "head and encoder width"),
    blocks: int | None = _train_option("blocks", "residual blocks (film_mlp) or layers (dit)"),
    batch_size: int | None = _train_option("batch_size", ""),
    lr: float | None = _train_option("lr", "peak AdamW learning rate (cosine decay)"),
    weight_decay: float | None = _train_option("weight_decay", ""),
    warmup_steps: int | None = _train_option("warmup_steps", ""),
    grad_clip: float | None = _train_option("grad_clip", "max gradient norm; 0 disables"),
    t_sampling: str | None = _train_option("t_sampling", "uniform, beta or logit_normal"),
    use_task_id: bool | None = typer.Option(None, "--task-id/--no-task-id", help="learned task embedding"),
    device: str | None = _train_option("device", "torch device, e.g. cpu or cuda"),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar with the loss"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a checkpoint already at --out"),
) -> None:
    """Train a flow-matching policy on demonstrations and save a checkpoint (unset options: TrainConfig's defaults)."""
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    import torch

    from probeflow_eval.demos.train import TrainConfig, train_policy
    from probeflow_eval.policies import set_single_thread

    if threads == 1:
        set_single_thread()
    else:
        torch.set_num_threads(threads)
    config = TrainConfig.resolve(
        tasks=tasks,
        state_keys=state_keys,
        steps=steps,
        seed=seed,
        horizon=horizon,
        n_action_steps=n_action_steps,
        arch=arch,
        width=width,
        blocks=blocks,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        warmup_steps=warmup_steps,
        grad_clip=grad_clip,
        t_sampling=t_sampling,
        use_task_id=use_task_id,
        device=device,
        progress=progress,
    )
    path = train_policy(data, out, config, overwrite=overwrite)
    import json

    summary = json.loads((path / "config.json").read_text())["training"]
    console().print(
        f"saved {path}: train loss {summary['initial_train_loss']:.4f} -> {summary['final_train_loss']:.4f} "
        f"({summary['steps_per_s']} steps/s, {summary['examples']} examples)"
    )


def _collect_option(name: str, flag: str, text: str) -> Any:
    """A ``collect`` option: None is "not given", and the help shows CollectConfig's default for field ``name``."""
    from probeflow_eval.core._command import with_default
    from probeflow_eval.demos.collect import _COLLECT_DEFAULTS

    return typer.Option(None, flag, help=with_default(text, _COLLECT_DEFAULTS[name]))


@app.command("collect")
@boundary
def collect_command(
    suite: str | None = _collect_option("suite", "--suite", "env suite"),
    tasks: str = typer.Option(..., "--tasks", help="comma-separated tasks or groups, or 'all'"),
    episodes: int | None = _collect_option("episodes", "--episodes", "demonstrations per task"),
    style: str | None = _collect_option(
        "style",
        "--style",
        "expert style: scripted (one mode), or multimodal: "
        "wall_detour (MetaWorld's walls), bowl_rim (libero_spatial), via_point",
    ),
    seed: int | None = _collect_option(
        "seed", "--seed", "collection seed (demo scenes never overlap evaluation scenes)"
    ),
    max_steps: int | None = _collect_option("max_episode_steps", "--max-steps", "step limit per demonstration"),
    first_scene: int | None = _collect_option(
        "first_scene",
        "--first-scene",
        "scene of the first demo; LIBERO: 10 holds out the init states 0-9 that evaluation episodes 0-9 use",
    ),
    workers: int = typer.Option(
        1, "--workers", help="tasks collected in parallel processes (the data do not depend on it)"
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        help="dataset directory to write; rerunning the command on an unfinished "
        "one (no meta.json) keeps its finished tasks",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace a dataset already at --out, or start an unfinished one over"
    ),
) -> None:
    """Roll out scripted experts into a demonstration dataset (one .npz per task + meta.json).

    Ctrl-C or SIGTERM stops it within seconds (exit 130 / 143), keeping the tasks already written."""
    from probeflow_eval.demos.collect import CollectConfig, CollectInterrupted, collect

    config = CollectConfig.resolve(
        tasks,
        suite=suite,
        episodes=episodes,
        style=style,
        seed=seed,
        max_episode_steps=max_steps,
        first_scene=first_scene,
    )
    try:
        rates = collect(config, out, command=config.command(out, tasks), workers=workers, overwrite=overwrite)
    except CollectInterrupted as stop:
        typer.echo(f"{stop}; resume with: {config.command(out, tasks, workers)}", err=True)
        raise typer.Exit(stop.exit_code) from None
    console().print("expert success: " + ", ".join(f"{t} {r:.2f}" for t, r in rates.items()))


report_app = typer.Typer(help="Reports rebuilt from stored run directories.", no_args_is_help=True)
app.add_typer(report_app, name="report")


@report_app.command("markdown")
@boundary
def report_markdown_command(
    runs: list[Path] = typer.Argument(..., help="run directories written by `probeflow-eval run`"),
    out: Path = typer.Option(Path("report.md"), "--out", help="markdown file; PNG plots are written beside it"),
    title: str | None = typer.Option(None, "--title", help="the report's heading  \\[default: probeflow-eval report]"),
    fidelity: Path | None = typer.Option(
        None,
        "--fidelity",
        help="JSON from `probeflow-eval fidelity --out`: adds "
        "offline chunk error next to closed-loop success, with the rank correlation",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a report (and its PNGs) already at --out"),
) -> None:
    """Paper-style tables (and plots, with the `plots` extra) from stored results only; of a `recommend` output
    directory, its whole story (offline screen, closed-loop evidence, the decision)."""
    from probeflow_eval.report.markdown import write_markdown

    if len(runs) == 1 and (runs[0] / "recommend.json").is_file():
        from probeflow_eval.recommend.report import write_report

        if fidelity is not None or title is not None:
            raise ValueError("a recommend directory's report takes no --fidelity or --title (it has its own)")
        from probeflow_eval.core._command import command_line

        line = command_line("report markdown", [("--out", out)], [runs[0]])
        typer.echo(f"wrote {write_report(runs[0], out, overwrite=overwrite, command=line)}")
        return

    given = {"title": title} if title is not None else {}  # the default lives in write_markdown
    path = write_markdown(list(runs), out, fidelity=fidelity, overwrite=overwrite, **given)
    typer.echo(f"wrote {path}")


@report_app.command("experts")
@boundary
def report_experts_command(
    data: list[Path] = typer.Argument(
        ..., help="demonstration dataset directories written by `probeflow-eval collect`"
    ),
    out: Path | None = typer.Option(None, "--out", help="markdown file to write (default: print)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a file already at --out"),
) -> None:
    """Expert success per task, and per mode for multimodal styles, from stored demonstrations."""
    from probeflow_eval.report.markdown import expert_table, write_experts

    if out is None:
        typer.echo(expert_table(list(data)))
        return
    typer.echo(f"wrote {write_experts(list(data), out, overwrite=overwrite)}")


@app.command("export")
@boundary
def export_command(
    policy: str = typer.Option(..., "--policy", help="checkpoint directory or bundled name"),
    out: Path = typer.Option(..., "--out", help="directory to write (e.g. policies/<name> to bundle it)"),
    dtype: str = typer.Option("float16", "--dtype", help="storage dtype of the weights: float32, float16, bfloat16"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace a checkpoint already at --out (never the source)"
    ),
) -> None:
    """Copy a checkpoint with its weights stored in a smaller dtype (bundled policies use float16)."""
    from probeflow_eval.policies import export_policy

    path = export_policy(policy, out, weights_dtype=dtype, overwrite=overwrite)
    size = sum(f.stat().st_size for f in path.iterdir()) / 1e6
    console().print(f"wrote {path} ({size:.1f} MB, weights {dtype})")


def run_flags(
    *, exclude: tuple[str, ...] = (), only: tuple[str, ...] | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The command takes every run setting (``RunConfig``'s fields, each declaring its flag, type, help and default
    once, in run/config.py) but ``exclude`` (or just those in ``only``) as a flag, and receives them as one
    ``settings`` dict of raw values (None: not given). A new run setting is a new field: every command using this
    gets it."""
    import inspect
    import typing

    from probeflow_eval.run.config import run_settings

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        hints = typing.get_type_hints(fn)
        own = [p for p in inspect.signature(fn).parameters.values() if p.name != "settings"]
        arguments = [p for p in own if isinstance(p.default, typer.models.ArgumentInfo)]
        flags = [
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=typer.Option(None, flag, help=text))
            for name, flag, _, text in run_settings()
            if name not in exclude and (only is None or name in only)
        ]
        params = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in arguments]
        params += flags + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if p not in arguments]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            settings = {p.name: kwargs.pop(p.name) for p in flags}
            return fn(settings=settings, **kwargs)

        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        kinds = {name: kind for name, _, kind, _ in run_settings()}
        command.__annotations__ = {**hints, **{p.name: kinds[p.name] | None for p in flags}}
        return command

    return wrap


def _run_option(name: str) -> object:
    """A ``run``/``sweep`` option with the flag and help its RunConfig field declares; None is "not given", so the
    field's default (shown in the help) is the only one."""
    from probeflow_eval.run.config import flag_help

    flag, help_text = flag_help(name)
    return typer.Option(None, flag, help=help_text)


_WORKERS = typer.Option(1, "--workers", help="worker processes, one torch thread each (results do not depend on it)")
_BACKEND = typer.Option("local", "--backend", help="local (worker processes) or ray (RAY_ADDRESS, else a local Ray)")


@app.command("run")
@boundary
@run_flags()
def run_command(
    settings: dict[str, Any],
    config: Path | None = typer.Option(
        None,
        "--config",
        help="rerun the config stored in a run directory's "
        "manifest.json (leave the other run flags out; --out, --workers, --backend apply)",
    ),
    workers: int = _WORKERS,
    backend: str = _BACKEND,
    out: Path = typer.Option(Path("runs/default"), "--out", help="run directory (rerunning resumes it)"),
) -> None:
    """Evaluate a policy under several solvers on the same seeded episodes; prints the paper-style table."""
    from probeflow_eval.run import RunConfig

    run_config = RunConfig.from_manifest(config, settings) if config is not None else RunConfig.resolve(**settings)
    _execute(run_config, out, workers, backend)


def _sweep_help() -> str:
    from probeflow_eval.run.config import SETTING_SWEEPS, SWEEPS

    return f"what to sweep: {', '.join([*SWEEPS, *SETTING_SWEEPS])}"


def _base_help() -> str:
    from probeflow_eval.core._command import with_default
    from probeflow_eval.run.config import SWEEP_BASE

    return with_default("the ProbeFlow spec the values are set on", SWEEP_BASE)


@app.command("sweep")
@boundary
@run_flags(exclude=("videos", "record_chunks"))
def sweep_command(
    settings: dict[str, Any],
    parameter: str = typer.Argument(..., help=_sweep_help()),
    values: str = typer.Option(
        ...,
        "--values",
        help="comma-separated values, e.g. 0.001,0.002,0.004,0.008; for latency, ms of fixed:ms=M or latency "
        "specs (0,20,50,100 or profile:pi0_a800_openpi,profile:pi05_flashrt; none adds the synchronous run)",
    ),
    base: str | None = typer.Option(None, "--base", help=_base_help()),
    workers: int = _WORKERS,
    backend: str = _BACKEND,
    out: Path | None = typer.Option(
        None,
        "--out",
        help="run directory (default: runs/sweep_<parameter>); for latency, one run directory per value under it",
    ),
) -> None:
    """Sweep one ProbeFlow option (the paper's Tables III/IV and Fig. 4) into a normal run directory, or the latency
    model (`--solver`s under each value, docs/realtime.md) into one run directory per value."""
    from probeflow_eval.core._io import refuse_link
    from probeflow_eval.run.config import sweep_runs

    out = refuse_link(out or Path(f"runs/sweep_{parameter}"))
    runs = sweep_runs(parameter, values, base, settings, out)  # every run checked before the first starts
    for config, directory in runs:
        _execute(config, directory, workers, backend)
    if len(runs) > 1:
        from probeflow_eval.core._command import command_line

        typer.echo(f"report: {command_line('report markdown', [('--out', 'REPORT.md')], [d for _, d in runs])}")


def _execute(config: Any, out: Path, workers: int, backend: str) -> None:
    """Evaluate a resolved config; bad input was one stderr line and exit 2 before this, with nothing written.

    Episodes that stopped on machine errors: the table of the outcomes, then one line and exit 1.
    """
    from probeflow_eval.results.tables import markdown_table, per_task_table
    from probeflow_eval.run import RunErrors, RunInterrupted, evaluate, make_backend

    make_backend(backend, workers)  # refused here, before the run directory exists
    typer.echo(config.header())
    try:
        summaries = evaluate(config, out, workers=workers, backend=backend)
    except RunInterrupted as stop:
        typer.echo(f"{stop}; resume with: {config.command(out)}", err=True)
        raise typer.Exit(stop.exit_code) from None
    except RunErrors as errors:
        typer.echo(markdown_table(errors.summaries) + f"\n\nresults: {out}")
        typer.echo(
            f"error: {' '.join(str(errors).split())}; fix the cause and rerun to retry them: {config.command(out)}",
            err=True,
        )
        raise typer.Exit(EXIT_FAULT) from None
    typer.echo(markdown_table(summaries) + "\n\n" + per_task_table(summaries) + f"\n\nresults: {out}")
    typer.echo(_throughput_line(out))


def _throughput_line(out: Path) -> str:
    """What this command ran per minute (from the summary it wrote); empty when it ran nothing."""
    import json

    try:
        t = json.loads((out / "summary.json").read_text()).get("throughput") or {}
    except (OSError, ValueError):
        return ""
    if not t.get("episodes"):
        return "nothing left to run: every episode was already in the run directory"
    return (
        f"ran {t['episodes']} episodes in {t['wall_s']:.1f} s: {t['episodes_per_minute']:.1f} episodes per "
        f"minute (batch {t['batch']}, {t['workers']} worker(s), {t['backend']})"
    )


def _replay_option(cls_name: str, name: str, flag: str, text: str) -> Any:
    """A ``fidelity``/``calibrate`` option: None is "not given", and the help shows the default of field ``name``
    of ``probeflow_eval.offline.config.<cls_name>``."""
    from probeflow_eval.core._command import with_default
    from probeflow_eval.offline import config as replay_config

    default = replay_config.default_of(getattr(replay_config, cls_name), name)
    return typer.Option(None, flag, help=with_default(text, default))


@app.command("fidelity")
@boundary
def fidelity_command(
    run: Path = typer.Argument(..., help="a run directory made with `probeflow-eval run --record-chunks`"),
    solver: list[str] | None = typer.Option(
        None, "--solver", help="solver spec to replay, repeatable (default: the run's own)"
    ),
    reference: str | None = _replay_option(
        "FidelityConfig", "reference", "--reference", "the solve errors are measured against"
    ),
    tolerance: float | None = _replay_option(
        "FidelityConfig", "tolerance", "--tolerance", "chunk RMS error (normalised actions) the oracle must meet"
    ),
    seeds: str | None = typer.Option(None, "--seeds", help="only chunks recorded under these seeds (default: all)"),
    recorded_under: str | None = typer.Option(None, "--recorded-under", help="only chunks recorded under this solver"),
    max_chunks: int | None = typer.Option(None, "--max-chunks", help="replay at most this many chunks (>= 1)"),
    out: Path | None = typer.Option(
        None, "--out", help="markdown file (.md) to write, its JSON and PNG plot beside it; default: print"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace files already at --out"),
) -> None:
    """Replay recorded chunks under any solvers, offline: error against a reference, NFE, ms, the Euler oracle."""
    from probeflow_eval.offline.config import FidelityConfig
    from probeflow_eval.offline.fidelity import check_report, markdown, write_report

    if out is not None:
        check_report(run, out, overwrite)  # before the replay, which can take minutes
    config = FidelityConfig.resolve(
        run,
        solvers=solver,
        reference=reference,
        tolerance=tolerance,
        seeds=seeds,
        recorded_under=recorded_under,
        max_chunks=max_chunks,
    )
    result = config.replay()
    if out is None:
        typer.echo(markdown(result))
        return
    written = write_report(result, out, config.command(out), overwrite)
    typer.echo(f"wrote {' and '.join(map(str, written[:2]))}")


@app.command("calibrate")
@boundary
def calibrate_command(
    run: Path = typer.Argument(..., help="a run directory made with `probeflow-eval run --record-chunks`"),
    family: str = typer.Option(
        ..., "--family", help="euler, probeflow, probe_table, ab2, dense_jump, heun, midpoint or rk4"
    ),
    tolerance: float | None = typer.Option(
        None, "--tolerance", help="the error statistic to meet (chunk RMS, normalised)"
    ),
    nfe_budget: float | None = typer.Option(None, "--nfe-budget", help="the mean NFE per chunk not to exceed"),
    statistic: str | None = _replay_option(
        "CalibrateConfig", "statistic", "--statistic", "mean or p95 of the chunk errors"
    ),
    base: str | None = typer.Option(
        None, "--base", help="probeflow family: the spec epsilon is set on (e.g. probeflow:n_max=20)"
    ),
    fit_seeds: str | None = typer.Option(None, "--fit-seeds", help="seeds to fit on (default: all but the last)"),
    test_seeds: str | None = typer.Option(None, "--test-seeds", help="held-out seeds (default: the others)"),
    reference: str | None = _replay_option(
        "CalibrateConfig", "reference", "--reference", "the solve errors are measured against"
    ),
    recorded_under: str | None = typer.Option(None, "--recorded-under", help="only chunks recorded under this solver"),
) -> None:
    """Pick a schedule's setting on recorded chunks of some seeds, check it on the others; the last line is the spec."""
    from probeflow_eval.offline.calibrate import markdown
    from probeflow_eval.offline.config import CalibrateConfig

    config = CalibrateConfig.resolve(
        run,
        family,
        tolerance=tolerance,
        nfe_budget=nfe_budget,
        statistic=statistic,
        base=base,
        fit_seeds=fit_seeds,
        test_seeds=test_seeds,
        reference=reference,
        recorded_under=recorded_under,
    )
    result = config.calibrate()
    typer.echo(markdown(result) + "\n\n" + result.chosen.spec)


def _recommend_default(name: str) -> str:
    from probeflow_eval.core._command import with_default
    from probeflow_eval.recommend import config as recommend_config

    text, default = {
        "calibration_seeds": ("seeds whose chunks the offline screen replays", recommend_config.CALIBRATION_SEEDS),
        "confirm_seeds": ("fresh seeds of the closed-loop confirmation", recommend_config.CONFIRM_SEEDS),
        "max_candidates": ("screened settings confirmed closed loop, at most", recommend_config.MAX_CANDIDATES),
    }[name]
    return with_default(text, default)


@app.command("recommend")
@boundary
@run_flags(only=("policy", "suite", "tasks", "episodes", "max_steps", "protocol", "latency", "execution", "control_hz"))
def recommend_command(
    settings: dict[str, Any],
    match: str | None = typer.Option(
        None,
        "--match",
        help="match this reference's success for the fewest NFE (default objective; default REF: "
        "the policy's own solver, else euler:n=50)",
    ),
    nfe_budget: float | None = typer.Option(None, "--nfe-budget", help="the best success within B NFE per chunk"),
    ms_budget: float | None = typer.Option(
        None, "--ms-budget", help="the best success within M ms per chunk (encoder + solver, batch 1, this machine)"
    ),
    reference: str | None = typer.Option(
        None, "--reference", help="with a budget: the reference to reach (default: as for --match)"
    ),
    calibration_seeds: str | None = typer.Option(
        None, "--calibration-seeds", help=_recommend_default("calibration_seeds")
    ),
    confirm_seeds: str | None = typer.Option(None, "--confirm-seeds", help=_recommend_default("confirm_seeds")),
    max_candidates: int | None = typer.Option(None, "--max-candidates", help=_recommend_default("max_candidates")),
    quick: bool = typer.Option(
        False,
        "--quick",
        help="a smoke answer in minutes: 2 tasks x 3 episodes, one calibration and one confirmation seed (6 "
        "episodes per solver are rarely evidence: it usually ends with no spec, exit 3)",
    ),
    workers: int = _WORKERS,
    out: Path = typer.Option(Path("runs/recommend"), "--out", help="output directory (rerunning resumes it)"),
) -> None:
    """Which solver for my policy: record chunks, screen every family offline, confirm closed loop on fresh seeds
    against the cheapest fixed Euler, decide; the last line is the spec to use, or, when the evidence cannot
    separate candidates, a line starting "no spec:" (exit 3)."""
    from probeflow_eval.recommend import Recommendation, RecommendConfig, StageInterrupted
    from probeflow_eval.run import RunErrors, RunInterrupted, make_backend

    make_backend("local", workers)
    config = RecommendConfig.resolve(
        **settings,
        match=match,
        reference=reference,
        nfe_budget=nfe_budget,
        ms_budget=ms_budget,
        calibration_seeds=calibration_seeds,
        confirm_seeds=confirm_seeds,
        max_candidates=max_candidates,
        quick=quick,
    )
    try:
        decision = Recommendation(config, out, workers=workers, say=typer.echo).run()
    except (RunInterrupted, StageInterrupted) as stop:
        typer.echo(f"{stop}; resume with: {config.command(out, workers)}", err=True)
        raise typer.Exit(stop.exit_code) from None
    except KeyboardInterrupt:  # between stages, or in one without its own handler: nothing half written
        typer.echo(f"interrupted; resume with: {config.command(out, workers)}", err=True)
        raise typer.Exit(130) from None
    except RunErrors as errors:
        typer.echo(
            f"error: {' '.join(str(errors).split())}; fix the cause and resume: {config.command(out, workers)}",
            err=True,
        )
        raise typer.Exit(EXIT_FAULT) from None
    from probeflow_eval.recommend.report import evidence_table, last_line

    typer.echo("\n" + evidence_table(decision) + "\n")
    if config.quick:
        typer.echo(f"{config.label()}: rerun without --quick for the evidence")
    typer.echo(f"{decision.reason}. Report: {out / 'report.md'}")
    typer.echo(last_line(decision))
    if decision.spec is None:
        raise typer.Exit(EXIT_UNDECIDED)


def main() -> None:
    """The app alone (``probeflow_eval.__main__.main`` is the entry point; this serves scripts installed before)."""
    app()
