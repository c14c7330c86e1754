"""The closed loop: ``run`` and ``sweep``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from probeflow_eval.cli._common import _BACKEND, _WORKERS, EXIT_FAULT, boundary, run_flags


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


@boundary
@run_flags(exclude=("videos", "video_format", "record_chunks"))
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
