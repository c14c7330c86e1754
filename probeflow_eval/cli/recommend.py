"""``recommend``: which solver for my policy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from probeflow_eval.cli._common import _WORKERS, EXIT_FAULT, EXIT_UNDECIDED, boundary, run_flags


def _recommend_default(name: str) -> str:
    from probeflow_eval.core._command import with_default
    from probeflow_eval.recommend import config as recommend_config

    text, default = {
        "calibration_seeds": ("seeds whose chunks the offline screen replays", recommend_config.CALIBRATION_SEEDS),
        "confirm_seeds": ("fresh seeds of the closed-loop confirmation", recommend_config.CONFIRM_SEEDS),
        "max_candidates": ("screened settings confirmed closed loop, at most", recommend_config.MAX_CANDIDATES),
    }[name]
    return with_default(text, default)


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
