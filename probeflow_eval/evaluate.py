"""Seeded multi-episode, multi-seed evaluation of one policy under several solvers, into a run directory.

A run directory holds ``manifest.json`` (the resolved config, versions, git revision, hardware),
``episodes.jsonl`` (one record per finished episode, appended and flushed as it finishes) and
``summary.json`` (aggregates). Rerunning the same config resumes: finished episodes are skipped.
A different config pointed at an existing run directory is refused.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

from probeflow_eval.aggregate import SolverSummary, summarize


#: The paper's comparison set (Table I): fixed Euler 50/20/10/3, AB2-10, RK45 and ProbeFlow's defaults.
DEFAULT_SOLVERS = ("euler:n=50", "euler:n=20", "euler:n=10", "euler:n=3", "ab2:n=10", "rk45", "probeflow")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    suite: str
    tasks: tuple[str, ...]
    policy: str
    solvers: tuple[str, ...]
    episodes: int = 10
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    max_steps: int = 500
    n_action_steps: int | None = None  # None: the policy's own
    device: str = "cpu"

    def __post_init__(self) -> None:
        from probeflow_eval.envs import get_suite
        from probeflow_eval.solvers import make_solver

        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not self.seeds:
            raise ValueError("seeds must list at least one seed, e.g. 0,1,2,3,4")
        if len(set(self.seeds)) != len(self.seeds) or any(not 0 <= s < 100 for s in self.seeds):
            raise ValueError(f"seeds must be distinct ints in 0..99, got {list(self.seeds)}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not self.solvers:
            raise ValueError("give at least one --solver spec, e.g. euler:n=10")
        if len(set(self.solvers)) != len(self.solvers):
            raise ValueError(f"solver specs must not repeat, got {list(self.solvers)}")
        for spec in self.solvers:
            make_solver(spec)
        suite = get_suite(self.suite)
        for task in self.tasks:
            suite.check_task(task)

    def command(self, out: Path) -> str:
        """The fully resolved ``probeflow-eval run`` command that reproduces this run."""
        import shlex

        args = ["probeflow-eval", "run", "--suite", self.suite, "--tasks", ",".join(self.tasks), "--policy", self.policy]
        for spec in self.solvers:
            args += ["--solver", spec]
        args += ["--episodes", str(self.episodes), "--seeds", ",".join(map(str, self.seeds)), "--max-steps", str(self.max_steps)]
        if self.n_action_steps is not None:
            args += ["--n-action-steps", str(self.n_action_steps)]
        args += ["--device", self.device, "--out", str(out)]
        return " ".join(shlex.quote(a) for a in args)

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _git_revision() -> str | None:
    """HEAD of the checkout the package runs from, with ``+dirty`` when its tracked files have changes."""
    root = str(Path(__file__).resolve().parents[1])
    try:
        git = lambda *a: subprocess.run(["git", "-C", root, *a], capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        return git("rev-parse", "HEAD") + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in ("probeflow-eval", "torch", "numpy", "metaworld", "mujoco", "gymnasium", "torchdiffeq"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def prepare_run_dir(out: Path, config: RunConfig) -> set[tuple]:
    """Create or reopen a run directory; returns the keys of episodes already done."""
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text()).get("config")
        if old != config.to_json():
            diff = sorted(k for k in set(old or {}) | set(config.to_json()) if (old or {}).get(k) != config.to_json().get(k))
            raise ValueError(f"{out} holds a run with a different config (differs in: {', '.join(diff)}); use another --out")
    else:
        import torch

        manifest = {
            "config": config.to_json(),
            "versions": _versions(),
            "git_revision": _git_revision(),
            "hardware": {"machine": platform.machine(), "processor": platform.processor(), "cpus": os.cpu_count(),
                         "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None},
            "torch_threads": torch.get_num_threads(),
            "command": config.command(out),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        tmp = manifest_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(manifest, indent=2) + "\n")
        os.replace(tmp, manifest_path)
    return {_key(r) for r in read_episodes(out)}


def _key(r: dict[str, Any]) -> tuple:
    return (r["task"], r["seed"], r["episode"], r["solver"])


def read_episodes(out: Path) -> list[dict[str, Any]]:
    path = out / "episodes.jsonl"
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a kill mid-write; that episode is simply run again
    return records


def evaluate(config: RunConfig, out: str | Path, progress: bool = True) -> list[SolverSummary]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from probeflow_eval.envs import make_env
    from probeflow_eval.policies import load_policy, set_single_thread
    from probeflow_eval.rollout import run_episode
    from probeflow_eval.solvers import make_solver

    out = Path(out)
    set_single_thread()  # before the manifest, which records the thread count
    done = prepare_run_dir(out, config)
    policy = load_policy(config.policy, solver=config.solvers[0], device=config.device)
    if config.n_action_steps is not None:
        policy.n_action_steps = config.n_action_steps
    policy.warmup()
    solvers = {spec: make_solver(spec) for spec in config.solvers}
    total = len(config.tasks) * len(config.seeds) * config.episodes * len(solvers)
    wins: dict[str, list[int]] = {s: [0, 0] for s in solvers}
    with open(out / "episodes.jsonl", "a") as sink, Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[sr]}"),
        TimeRemainingColumn(), disable=not progress,
    ) as bar:
        handle = bar.add_task("episodes", total=total, completed=len(done), sr="")
        for task in config.tasks:
            env = make_env(config.suite, task, max_episode_steps=config.max_steps)
            try:
                for seed in config.seeds:
                    for episode in range(config.episodes):
                        for spec, solver in solvers.items():
                            if (task, seed, episode, spec) in done:
                                continue
                            policy.solver = solver
                            rec = run_episode(env, policy, suite=config.suite, task=task, seed=seed, episode=episode, solver=spec)
                            sink.write(json.dumps(rec.to_json()) + "\n")
                            sink.flush()
                            wins[spec][0] += rec.success
                            wins[spec][1] += 1
                            sr = "  ".join(f"{s.split(':')[0]}:{w / n:.2f}" for s, (w, n) in list(wins.items())[:6] if n)
                            bar.update(handle, advance=1, description=f"{task} seed {seed}", sr=sr)
            finally:
                env.close()
    summaries = summarize(read_episodes(out))
    order = {s: i for i, s in enumerate(config.solvers)}
    summaries.sort(key=lambda s: order.get(s.solver, len(order)))
    write_summary(out, summaries)
    return summaries


def write_summary(out: Path, summaries: list[SolverSummary]) -> None:
    path = out / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"solvers": [dataclasses.asdict(s) for s in summaries]}, indent=2) + "\n")
    os.replace(tmp, path)
