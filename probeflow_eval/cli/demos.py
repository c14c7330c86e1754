"""Demonstrations and policies: ``collect``, ``train``, ``export``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from probeflow_eval.cli._common import boundary, config_flags
from probeflow_eval.core._progress import console


def _train_flags(fn: Any) -> Any:
    from probeflow_eval.demos.train import TrainConfig

    return config_flags(TrainConfig, panel="Training settings (each declared once, on its TrainConfig field)")(fn)


@boundary
@_train_flags
def train_command(
    settings: dict[str, Any],
    data: Path = typer.Option(..., "--data", help="demonstration dataset directory (from `probeflow-eval collect`)"),
    out: Path = typer.Option(..., "--out", help="checkpoint directory to write"),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads"),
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
    config = TrainConfig.resolve(**settings)
    path = train_policy(data, out, config, overwrite=overwrite)

    summary = json.loads((path / "config.json").read_text())["training"]
    console().print(
        f"saved {path}: train loss {summary['initial_train_loss']:.4f} -> {summary['final_train_loss']:.4f} "
        f"({summary['steps_per_s']} steps/s, {summary['examples']} examples)"
    )


def _collect_flags(fn: Any) -> Any:
    from probeflow_eval.demos.collect import CollectConfig

    return config_flags(CollectConfig, panel="Collection settings (each declared once, on its CollectConfig field)")(fn)


@boundary
@_collect_flags
def collect_command(
    settings: dict[str, Any],
    tasks: str = typer.Option(..., "--tasks", help="comma-separated tasks or groups, or 'all'"),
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

    config = CollectConfig.resolve(tasks, **settings)
    try:
        rates = collect(config, out, command=config.command(out, tasks), workers=workers, overwrite=overwrite)
    except CollectInterrupted as stop:
        typer.echo(f"{stop}; resume with: {config.command(out, tasks, workers)}", err=True)
        raise typer.Exit(stop.exit_code) from None
    console().print("expert success: " + ", ".join(f"{t} {r:.2f}" for t, r in rates.items()))


@boundary
def export_command(
    policy: str = typer.Option(..., "--policy", help="checkpoint directory or bundled name"),
    out: Path = typer.Option(
        ..., "--out", help="directory to write (e.g. probeflow_eval/policies/bundled/<name> to bundle it)"
    ),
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
