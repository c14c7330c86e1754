"""Offline replay of recorded chunks: ``fidelity`` and ``calibrate``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from probeflow_eval.cli._common import boundary


def _replay_option(cls_name: str, name: str, flag: str, text: str) -> Any:
    """A ``fidelity``/``calibrate`` option: None is "not given", and the help shows the default of field ``name``
    of ``probeflow_eval.offline.config.<cls_name>``."""
    from probeflow_eval.core._command import with_default
    from probeflow_eval.offline import config as replay_config

    default = replay_config.default_of(getattr(replay_config, cls_name), name)
    return typer.Option(None, flag, help=with_default(text, default))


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
