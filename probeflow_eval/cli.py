"""The ``probeflow-eval`` command line."""

from __future__ import annotations

from pathlib import Path
import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    name="probeflow-eval",
    help="Pick the flow solver for your policy: success rate and latency, measured.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Pick the flow solver for your policy: success rate and latency, measured."""


@app.command("solvers")
def solvers_command() -> None:
    """List the registered solvers with their options and defaults (spec: NAME[:key=value,...])."""
    from probeflow_eval.solvers import SOLVERS

    table = Table(title="Registered solvers", show_lines=True)
    table.add_column("name", style="bold")
    table.add_column("what it is")
    table.add_column("options (default)")
    for name, cls in SOLVERS.items():
        opts = "\n".join(
            f"{o.name}: {o.type.__name__} = {_show(o.default)}  [dim]{o.doc}[/dim]" for o in cls.options()
        )
        table.add_row(name, cls.summary(), opts)
    Console().print(table)


@app.command("train")
def train_command(
    data: Path = typer.Option(..., "--data", help="demonstration dataset directory (from `probeflow-eval collect`)"),
    out: Path = typer.Option(..., "--out", help="checkpoint directory to write"),
    tasks: str | None = typer.Option(None, "--tasks", help="comma-separated tasks to train on (default: all)"),
    state_keys: str | None = typer.Option(None, "--state-keys", help="comma-separated regexes over the state's slice "
                                          "names (meta.json state_layout) to train on, e.g. 'robot0_eef_pos,robot0_gripper_qpos,.*_pos' "
                                          "(default: the whole state)"),
    steps: int | None = typer.Option(None, "--steps", help="optimiser iterations"),
    seed: int | None = typer.Option(None, "--seed", help="seed for weights, batches and noise"),
    horizon: int | None = typer.Option(None, "--horizon", help="action chunk length H"),
    n_action_steps: int | None = typer.Option(None, "--n-action-steps", help="actions executed per chunk K"),
    arch: str | None = typer.Option(None, "--arch", help="velocity head: film_mlp or dit"),
    width: int | None = typer.Option(None, "--width", help="head and encoder width"),
    blocks: int | None = typer.Option(None, "--blocks", help="residual blocks (film_mlp) or layers (dit)"),
    batch_size: int | None = typer.Option(None, "--batch-size"),
    lr: float | None = typer.Option(None, "--lr", help="peak AdamW learning rate (cosine decay)"),
    weight_decay: float | None = typer.Option(None, "--weight-decay"),
    warmup_steps: int | None = typer.Option(None, "--warmup-steps"),
    grad_clip: float | None = typer.Option(None, "--grad-clip", help="max gradient norm; 0 disables"),
    t_sampling: str | None = typer.Option(None, "--t-sampling", help="uniform, beta or logit_normal"),
    use_task_id: bool | None = typer.Option(None, "--task-id/--no-task-id", help="learned task embedding"),
    device: str | None = typer.Option(None, "--device", help="torch device, e.g. cpu or cuda"),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar with the loss"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a checkpoint already at --out"),
) -> None:
    """Train a flow-matching policy on demonstrations and save a checkpoint. Unset options take TrainConfig's defaults."""
    options = dict(
        steps=steps, seed=seed, horizon=horizon, n_action_steps=n_action_steps, arch=arch, width=width,
        blocks=blocks, batch_size=batch_size, lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps,
        grad_clip=grad_clip, t_sampling=t_sampling, use_task_id=use_task_id, device=device,
    )
    try:
        if threads < 1:
            raise ValueError(f"--threads must be >= 1, got {threads}")
        import torch

        from probeflow_eval.policies import TrainConfig, set_single_thread, train_policy

        if threads == 1:
            set_single_thread()
        else:
            torch.set_num_threads(threads)
        task_list = None if tasks is None else tuple(t.strip() for t in tasks.split(","))
        if task_list is not None and not all(task_list):
            raise ValueError(f"--tasks must be comma-separated task names, got {tasks!r}")
        keys = None if state_keys is None else tuple(k.strip() for k in state_keys.split(","))
        config = TrainConfig(tasks=task_list, state_keys=keys, progress=progress,
                             **{k: v for k, v in options.items() if v is not None})
        path = train_policy(data, out, config, overwrite=overwrite)
    except (ValueError, FileNotFoundError) as err:
        typer.echo(f"error: {' '.join(str(err).split())}", err=True)
        raise typer.Exit(2) from None
    except FloatingPointError as err:  # diverged: not bad input, but still one line
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    import json

    summary = json.loads((path / "config.json").read_text())["training"]
    Console().print(
        f"saved {path}: train loss {summary['initial_train_loss']:.4f} -> {summary['final_train_loss']:.4f} "
        f"({summary['steps_per_s']} steps/s, {summary['examples']} examples)"
    )


def _fail(err: Exception) -> typer.Exit:
    """Bad input: one clear line on stderr, exit code 2, no traceback."""
    typer.echo(f"error: {' '.join(str(err).split())}", err=True)
    return typer.Exit(2)


def _split(value: str, what: str) -> tuple[str, ...]:
    items = tuple(v.strip() for v in value.split(","))
    if not value.strip() or not all(items):
        raise ValueError(f"{what} must be a comma-separated list, got {value!r}")
    return items


@app.command("collect")
def collect_command(
    suite: str = typer.Option("metaworld_mt50", "--suite", help="env suite"),
    tasks: str = typer.Option(..., "--tasks", help="comma-separated tasks or groups, or 'all'"),
    episodes: int = typer.Option(50, "--episodes", help="demonstrations per task"),
    style: str = typer.Option("via_point", "--style", help="expert style: scripted (one mode), or multimodal: wall_detour "
                 "(MetaWorld's walls), bowl_rim (libero_spatial), via_point"),
    seed: int = typer.Option(0, "--seed", help="collection seed (demo scenes never overlap evaluation scenes)"),
    max_steps: int = typer.Option(500, "--max-steps", help="step limit per demonstration"),
    first_scene: int = typer.Option(0, "--first-scene", help="scene of the first demo; LIBERO: 10 holds out the "
                                    "init states 0-9 that evaluation episodes 0-9 use"),
    workers: int = typer.Option(1, "--workers", help="tasks collected in parallel processes (the data do not depend on it)"),
    out: Path = typer.Option(..., "--out", help="dataset directory to write"),
) -> None:
    """Roll out scripted experts into a demonstration dataset (one .npz per task + meta.json)."""
    import shlex

    try:
        from probeflow_eval.collect import CollectConfig, collect
        from probeflow_eval.envs import resolve_tasks

        config = CollectConfig(suite, tuple(resolve_tasks(suite, tasks)), episodes, style, seed, max_steps, first_scene)
        command = " ".join(shlex.quote(str(a)) for a in (
            "probeflow-eval", "collect", "--suite", suite, "--tasks", tasks, "--episodes", episodes, "--style", style,
            "--seed", seed, "--max-steps", max_steps, "--first-scene", first_scene, "--out", out))
        rates = collect(config, out, command=command, workers=workers)
    except (ValueError, FileNotFoundError) as err:
        raise _fail(err) from None
    Console().print("expert success: " + ", ".join(f"{t} {r:.2f}" for t, r in rates.items()))


report_app = typer.Typer(help="Reports rebuilt from stored run directories.", no_args_is_help=True)
app.add_typer(report_app, name="report")


@report_app.command("markdown")
def report_markdown_command(
    runs: list[Path] = typer.Argument(..., help="run directories written by `probeflow-eval run`"),
    out: Path = typer.Option(Path("report.md"), "--out", help="markdown file; PNG plots are written beside it"),
    title: str = typer.Option("probeflow-eval report", "--title"),
) -> None:
    """Paper-style tables (and plots, with the `plots` extra) from stored results only."""
    try:
        from probeflow_eval.report import write_markdown

        path = write_markdown(list(runs), out, title=title)
    except (ValueError, FileNotFoundError) as err:
        raise _fail(err) from None
    typer.echo(f"wrote {path}")


@report_app.command("experts")
def report_experts_command(
    data: list[Path] = typer.Argument(..., help="demonstration dataset directories written by `probeflow-eval collect`"),
    out: Path | None = typer.Option(None, "--out", help="markdown file to write (default: print)"),
) -> None:
    """Expert success per task, and per mode for multimodal styles, from stored demonstrations."""
    try:
        from probeflow_eval.report import expert_table

        table = expert_table(list(data))
    except (ValueError, FileNotFoundError) as err:
        raise _fail(err) from None
    if out is None:
        typer.echo(table)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    command = "probeflow-eval report experts " + " ".join(map(str, data)) + f" --out {out}"
    out.write_text(f"# Expert success\n\n{table}\n\nMade with `{command}`.\n")
    typer.echo(f"wrote {out}")


@app.command("export")
def export_command(
    policy: str = typer.Option(..., "--policy", help="checkpoint directory or bundled name"),
    out: Path = typer.Option(..., "--out", help="directory to write (e.g. policies/<name> to bundle it)"),
    dtype: str = typer.Option("float16", "--dtype", help="storage dtype of the weights: float32, float16, bfloat16"),
) -> None:
    """Copy a checkpoint with its weights stored in a smaller dtype (bundled policies use float16)."""
    try:
        from probeflow_eval.policies import export_policy

        path = export_policy(policy, out, weights_dtype=dtype)
    except (ValueError, FileNotFoundError) as err:
        raise _fail(err) from None
    size = sum(f.stat().st_size for f in path.iterdir()) / 1e6
    Console().print(f"wrote {path} ({size:.1f} MB, weights {dtype})")


_SUITE = typer.Option("metaworld_mt50", "--suite", help="env suite")
_TASKS = typer.Option(None, "--tasks", help="comma-separated tasks or groups, or 'all' (default: the policy's tasks)")
_POLICY = typer.Option(None, "--policy", help="a bundled policy name or a checkpoint directory (default: the suite's "
                       "bundled policy: metaworld_mt50 metaworld_wall_multimodal, libero_object libero_object_scripted, "
                       "libero_spatial libero_spatial_rim)")
_EPISODES = typer.Option(10, "--episodes", help="episodes per task per seed")
_SEEDS = typer.Option("0,1,2,3,4", "--seeds", help="comma-separated evaluation seeds")
_MAX_STEPS = typer.Option(None, "--max-steps", help="env step limit per episode (default: the suite's; MetaWorld 500, LIBERO 220-520)")
_ACTION_STEPS = typer.Option(None, "--n-action-steps", help="actions executed per chunk (default: the policy's)")
_DEVICE = typer.Option("cpu", "--device", help="torch device")
_WORKERS = typer.Option(1, "--workers", help="worker processes, one torch thread each (results do not depend on it)")
_BACKEND = typer.Option("local", "--backend", help="local (worker processes) or ray (RAY_ADDRESS, else a local Ray)")


@app.command("run")
def run_command(
    suite: str = _SUITE,
    tasks: str | None = _TASKS,
    policy: str | None = _POLICY,
    solver: list[str] = typer.Option(None, "--solver", help="solver spec, repeatable (default: the paper's set)"),
    episodes: int = _EPISODES,
    seeds: str = _SEEDS,
    max_steps: int = _MAX_STEPS,
    n_action_steps: int | None = _ACTION_STEPS,
    device: str = _DEVICE,
    workers: int = _WORKERS,
    backend: str = _BACKEND,
    videos: int = typer.Option(0, "--videos", help="GIFs of the first N episodes of the first seed, per task and solver (renders: slow)"),
    out: Path = typer.Option(Path("runs/default"), "--out", help="run directory (rerunning resumes it)"),
) -> None:
    """Evaluate a policy under several solvers on the same seeded episodes; prints the paper-style table."""
    from probeflow_eval.evaluate import DEFAULT_SOLVERS

    _execute(suite, tasks, policy, tuple(solver or DEFAULT_SOLVERS), episodes, seeds, max_steps, n_action_steps,
             device, workers, backend, out, videos)


#: sweep parameter -> the ProbeFlow option it sets
SWEEPS = {"epsilon": "epsilon", "probe-dt": "probe_dt"}


@app.command("sweep")
def sweep_command(
    parameter: str = typer.Argument(..., help=f"what to sweep: {', '.join(SWEEPS)}"),
    values: str = typer.Option(..., "--values", help="comma-separated values, e.g. 0.001,0.002,0.004,0.008"),
    base: str = typer.Option("probeflow", "--base", help="the ProbeFlow spec the values are set on"),
    suite: str = _SUITE,
    tasks: str | None = _TASKS,
    policy: str | None = _POLICY,
    episodes: int = _EPISODES,
    seeds: str = _SEEDS,
    max_steps: int = _MAX_STEPS,
    n_action_steps: int | None = _ACTION_STEPS,
    device: str = _DEVICE,
    workers: int = _WORKERS,
    backend: str = _BACKEND,
    out: Path | None = typer.Option(None, "--out", help="run directory (default: runs/sweep_<parameter>)"),
) -> None:
    """Sweep one ProbeFlow option (the paper's Tables III/IV and Fig. 4) into a normal run directory."""
    try:
        from probeflow_eval.solvers import make_solver, parse_spec

        if parameter not in SWEEPS:
            raise ValueError(f"unknown sweep {parameter!r}; expected one of: {', '.join(SWEEPS)}")
        name, options = parse_spec(base)
        if name != "probeflow":
            raise ValueError(f"--base must be a probeflow spec, got {base!r}")
        key = SWEEPS[parameter]
        if key in options:
            raise ValueError(f"--base must not set {key}: the sweep sets it")
        _floats(values, "--values")
        specs = tuple(f"{base.strip()}{',' if ':' in base else ':'}{key}={v.strip()}" for v in values.split(","))
        for spec in specs:
            make_solver(spec)  # epsilon <= 0, probe_dt outside (0, 1): refused before anything runs
    except ValueError as err:
        raise _fail(err) from None
    _execute(suite, tasks, policy, specs, episodes, seeds, max_steps, n_action_steps, device, workers, backend,
             out or Path(f"runs/sweep_{parameter}"))


def _floats(value: str, what: str) -> list[float]:
    try:
        return [float(v) for v in _split(value, what)]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers, got {value!r}") from None


def _execute(suite, tasks, policy, solvers, episodes, seeds, max_steps, n_action_steps, device, workers, backend, out,
             videos: int = 0) -> None:
    """Validate everything, then evaluate; bad input is one stderr line and exit 2, with nothing written."""
    from probeflow_eval.envs import MissingDependencyError
    from probeflow_eval.evaluate import BACKENDS

    try:
        from probeflow_eval.aggregate import markdown_table, per_task_table
        from probeflow_eval.envs import resolve_tasks
        from probeflow_eval.evaluate import RunConfig, evaluate
        from probeflow_eval.envs import get_suite
        from probeflow_eval.policies import default_policy, load_checkpoint

        get_suite(suite)  # an unknown suite is named before anything else
        policy = default_policy(suite) if policy is None else policy
        _, _, policy_config = load_checkpoint(policy)
        trained_on = (policy_config.dataset or {}).get("suite")
        if trained_on is not None and trained_on != suite:
            raise ValueError(f"policy {policy!r} was trained on suite {trained_on!r}, not {suite!r}; "
                             f"pass --suite {trained_on} or another --policy")

        task_list = resolve_tasks(suite, tasks) if tasks else list(policy_config.tasks)
        max_steps = get_suite(suite).default_max_steps() if max_steps is None else max_steps
        unknown = [t for t in task_list if policy_config.tasks and t not in policy_config.tasks]
        if unknown:
            raise ValueError(f"policy {policy!r} was not trained on {', '.join(unknown)}; it knows: {', '.join(policy_config.tasks)}")
        try:
            seed_list = tuple(int(s) for s in _split(seeds, "--seeds"))
        except ValueError:
            raise ValueError(f"--seeds must be a comma-separated list of ints, got {seeds!r}") from None
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")

        if backend not in BACKENDS:
            raise ValueError(f"unknown --backend {backend!r}; expected one of: {', '.join(BACKENDS)}")
        config = RunConfig(suite, tuple(task_list), policy, tuple(solvers), episodes, seed_list, max_steps,
                           n_action_steps, device, videos)
        summaries = evaluate(config, out, workers=workers, backend=backend)
    except (ValueError, FileNotFoundError, PermissionError, MissingDependencyError) as err:
        raise _fail(err) from None
    typer.echo(markdown_table(summaries) + "\n\n" + per_task_table(summaries) + f"\n\nresults: {out}")


def _show(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
