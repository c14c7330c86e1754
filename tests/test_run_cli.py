"""`collect`, `train` and `run` end to end on a tiny MetaWorld setup, plus the runner's bad-input contract."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.solvers import make_solver

pytestmark = pytest.mark.sim
KEYS = {
    "suite",
    "task",
    "seed",
    "episode",
    "solver",
    "success",
    "env_steps",
    "nfe",
    "steps",
    "encoder_ms",
    "solver_ms",
    "total_ms",
    "error",
    "calls",
    "chunk_calls",
}
PROBEFLOW = make_solver("probeflow").spec  # records are keyed on canonical specs


def run_args(checkpoint, out, *extra):
    return [
        "run",
        "--policy",
        str(checkpoint),
        "--solver",
        "euler:n=2",
        "--solver",
        "probeflow",
        "--episodes",
        "2",
        "--seeds",
        "0",
        "--max-steps",
        "20",
        "--out",
        str(out),
        *extra,
    ]


def test_run_writes_records_and_resumes(checkpoint, tmp_path):
    cli = CliRunner()
    res = cli.invoke(app, run_args(checkpoint, tmp_path / "run"))
    assert res.exit_code == 0, res.output
    assert "| `euler:n=2` |" in res.output and "| `probeflow` |" in res.output
    lines = (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert len(records) == 4 and all(KEYS <= set(r) for r in records)
    assert {(r["solver"], r["episode"]) for r in records} == {(s, e) for s in ("euler:n=2", PROBEFLOW) for e in (0, 1)}
    assert all(r["nfe"] == 2 for r in records if r["solver"] == "euler:n=2")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert [(s["solver"], s["label"]) for s in summary["solvers"]] == [
        ("euler:n=2", "euler:n=2"),
        (PROBEFLOW, "probeflow"),
    ]
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["config"]["seeds"] == [0] and manifest["versions"]["torch"]
    # the same command resumes: nothing is run twice
    res = cli.invoke(app, run_args(checkpoint, tmp_path / "run"))
    assert res.exit_code == 0, res.output
    assert (tmp_path / "run" / "episodes.jsonl").read_text().splitlines() == lines
    # a different config on the same directory is refused, and nothing already written is lost
    res = cli.invoke(app, run_args(checkpoint, tmp_path / "run", "--n-action-steps", "4"))
    assert res.exit_code == 2 and "different config" in res.stderr
    assert (tmp_path / "run" / "episodes.jsonl").read_text().splitlines() == lines


def test_same_seed_same_scene_and_noise_for_every_solver(checkpoint, tmp_path):
    res = CliRunner().invoke(app, run_args(checkpoint, tmp_path / "run"))
    assert res.exit_code == 0, res.output
    records = [json.loads(x) for x in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    again = tmp_path / "again"
    CliRunner().invoke(app, run_args(checkpoint, again))
    records2 = [json.loads(x) for x in (again / "episodes.jsonl").read_text().splitlines()]
    strip = lambda rs: [(r["solver"], r["episode"], r["success"], r["env_steps"], r["chunk_nfe"]) for r in rs]
    assert strip(records) == strip(records2)


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--solver", "eulr:n=3"], "unknown solver 'eulr'"),
        (["--solver", "probeflow:epsilon=0"], "epsilon must be > 0"),
        (["--seeds", ""], "--seeds must be a comma-separated list"),
        (["--seeds", "0,x"], "--seeds must be a comma-separated list of ints"),
        (["--tasks", "reach-v9"], "'reach-v9'; expected one of"),
        (["--suite", "metaworld"], "unknown env suite 'metaworld'"),
        (["--episodes", "0"], "episodes must be in 1..1000"),
        (["--episodes", "1001"], "episodes must be in 1..1000"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(checkpoint, tmp_path, extra, message):
    args = [
        "run",
        "--policy",
        str(checkpoint),
        "--episodes",
        "1",
        "--seeds",
        "0",
        "--out",
        str(tmp_path / "run"),
        *extra,
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.stderr and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


def test_missing_policy_is_reported(tmp_path):
    res = CliRunner().invoke(app, ["run", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "run")])
    assert res.exit_code == 2 and "error:" in res.stderr and not (tmp_path / "run").exists()


def test_report_is_rebuilt_from_stored_results(checkpoint, tmp_path):
    cli = CliRunner()
    assert cli.invoke(app, run_args(checkpoint, tmp_path / "run")).exit_code == 0
    res = cli.invoke(app, ["report", "markdown", str(tmp_path / "run"), "--out", str(tmp_path / "rep" / "r.md")])
    assert res.exit_code == 0, res.output
    text = (tmp_path / "rep" / "r.md").read_text()
    assert "| `euler:n=2` | 2.0 | 2.0 |" in text and "| `probeflow` |" in text
    assert "probe similarity S" in text and "probeflow-eval run" in text
    pytest.importorskip("matplotlib")
    assert (tmp_path / "rep" / "r_pareto.png").stat().st_size > 1000
    # the same run twice is refused: an episode would count double
    res = cli.invoke(
        app, ["report", "markdown", str(tmp_path / "run"), str(tmp_path / "run"), "--out", str(tmp_path / "x.md")]
    )
    assert res.exit_code == 2 and "appears in both" in res.stderr
    res = cli.invoke(app, ["report", "markdown", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.md")])
    assert res.exit_code == 2 and "not a run directory" in res.stderr


def test_export_float16_halves_the_checkpoint_and_keeps_actions(checkpoint, tmp_path):
    import numpy as np

    from probeflow_eval.policies import load_policy

    res = CliRunner().invoke(app, ["export", "--policy", str(checkpoint), "--out", str(tmp_path / "small")])
    assert res.exit_code == 0, res.output
    size = lambda p: (p / "model.safetensors").stat().st_size
    assert size(tmp_path / "small") < 0.6 * size(checkpoint)
    obs = {"state": np.linspace(-1, 1, 39, dtype=np.float32)}
    a, b = load_policy(checkpoint), load_policy(tmp_path / "small")
    a.reset(seed=3, task="reach-v3")
    b.reset(seed=3, task="reach-v3")
    assert np.abs(a.predict_chunk(obs) - b.predict_chunk(obs)).max() < 1e-2
    res = CliRunner().invoke(
        app, ["export", "--policy", str(checkpoint), "--out", str(tmp_path / "x"), "--dtype", "int8"]
    )
    assert res.exit_code == 2 and "weights_dtype must be one of float32, float16, bfloat16" in res.stderr


def test_two_workers_give_the_same_episodes_as_one(checkpoint, tmp_path):
    cli = CliRunner()
    args = lambda out, w: [
        "run",
        "--policy",
        str(checkpoint),
        "--tasks",
        "reach-v3",
        "--solver",
        "euler:n=2",
        "--solver",
        "probeflow",
        "--episodes",
        "2",
        "--seeds",
        "0,1",
        "--max-steps",
        "16",
        "--workers",
        str(w),
        "--out",
        str(out),
    ]
    for w in (1, 2):
        res = cli.invoke(app, args(tmp_path / f"w{w}", w))
        assert res.exit_code == 0, res.output
    load = lambda out: sorted(
        (
            r["task"],
            r["seed"],
            r["episode"],
            r["solver"],
            r["success"],
            r["env_steps"],
            r["chunk_nfe"],
            r["chunk_similarity"],
        )
        for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())
    )
    one, two = load(tmp_path / "w1"), load(tmp_path / "w2")
    assert len(one) == 8 and one == two
    res = cli.invoke(app, args(tmp_path / "w0", 0))
    assert res.exit_code == 2 and "--workers must be >= 1" in res.stderr and not (tmp_path / "w0").exists()


def test_a_task_the_policy_was_not_trained_on_is_refused_up_front(checkpoint, tmp_path):
    res = CliRunner().invoke(
        app, ["run", "--policy", str(checkpoint), "--tasks", "push-v3", "--out", str(tmp_path / "r")]
    )
    assert res.exit_code == 2 and "was not trained on push-v3" in res.stderr and not (tmp_path / "r").exists()


def test_a_policy_from_another_suite_is_refused_up_front(checkpoint, tmp_path):
    res = CliRunner().invoke(
        app, ["run", "--suite", "libero_object", "--policy", str(checkpoint), "--out", str(tmp_path / "r")]
    )
    assert res.exit_code == 2, res.output
    assert "trained on suite 'metaworld_mt50', not 'libero_object'" in res.stderr and not (tmp_path / "r").exists()


def test_each_suite_runs_its_own_bundled_policy_by_default(tmp_path):
    from probeflow_eval.policies import DEFAULT_POLICIES, bundled_policies, load_checkpoint

    for suite, names in DEFAULT_POLICIES.items():  # every default is shipped and was trained on its suite
        for name in names:
            assert name in bundled_policies(), name
            assert load_checkpoint(name)[2].dataset["suite"] == suite
    res = CliRunner().invoke(app, ["run", "--suite", "libero_goal", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "no bundled policy for suite 'libero_goal'" in res.stderr


@pytest.mark.parametrize(
    "tasks,policy",
    [
        (None, "metaworld_wall_multimodal"),  # what `make run` runs: two tasks, minutes
        ("reach-wall-v3", "metaworld_wall_multimodal"),
        ("all", "metaworld_mt50_multimodal"),
        ("easy", "metaworld_mt50_multimodal"),
        ("reach-v3,reach-wall-v3", "metaworld_mt50_multimodal"),
    ],
)
def test_metaworld_runs_the_first_bundled_policy_that_knows_the_tasks(tasks, policy):
    from probeflow_eval.run import RunConfig

    config = RunConfig.resolve(tasks=tasks)
    assert config.policy == policy and (tasks != "all" or len(config.tasks) == 50)


def test_tasks_no_bundled_policy_knows_are_refused_naming_what_is_missing(tmp_path):
    task = "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate"
    res = CliRunner().invoke(app, ["run", "--suite", "libero_spatial", "--tasks", "all", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and f"'libero_spatial_rim' lacks {task}" in res.stderr
    assert not (tmp_path / "r").exists()


def test_sweep_writes_a_normal_run_directory(checkpoint, tmp_path):
    res = CliRunner().invoke(
        app,
        [
            "sweep",
            "probe-dt",
            "--values",
            "0.3,0.7",
            "--policy",
            str(checkpoint),
            "--episodes",
            "1",
            "--seeds",
            "0",
            "--max-steps",
            "10",
            "--out",
            str(tmp_path / "s"),
        ],
    )
    assert res.exit_code == 0, res.output
    solvers = json.loads((tmp_path / "s" / "manifest.json").read_text())["config"]["solvers"]
    assert solvers == ["probeflow:probe_dt=0.3", "probeflow:probe_dt=0.7"]
    assert len((tmp_path / "s" / "episodes.jsonl").read_text().splitlines()) == 2
    pytest.importorskip("matplotlib")
    res = CliRunner().invoke(app, ["report", "markdown", str(tmp_path / "s"), "--out", str(tmp_path / "r.md")])
    assert res.exit_code == 0, res.output
    assert "r_probe_dt.png" in (tmp_path / "r.md").read_text() and (tmp_path / "r_probe_dt.png").is_file()


@pytest.mark.parametrize(
    "args,message",
    [
        (["epsilon", "--values", "0.004,0"], "epsilon must be > 0"),
        (["probe-dt", "--values", "0.5,1.5"], r"probe_dt must be in (0, 1)"),
        (["epsilon", "--values", "a,b"], "--values must be comma-separated numbers"),
        (["temperature", "--values", "1"], "unknown sweep 'temperature'"),
        (["epsilon", "--values", "0.1", "--base", "euler:n=3"], "--base must be a probeflow spec"),
    ],
)
def test_bad_sweeps_are_refused(checkpoint, tmp_path, args, message):
    res = CliRunner().invoke(app, ["sweep", *args, "--policy", str(checkpoint), "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and message in res.stderr and not (tmp_path / "s").exists()


@pytest.mark.slow
def test_ray_backend_gives_the_same_episodes(checkpoint, tmp_path):
    pytest.importorskip("ray")
    cli = CliRunner()
    args = lambda out, *extra: [
        "run",
        "--policy",
        str(checkpoint),
        "--solver",
        "euler:n=2",
        "--solver",
        "probeflow",
        "--episodes",
        "2",
        "--seeds",
        "0,1",
        "--max-steps",
        "12",
        "--out",
        str(out),
        *extra,
    ]
    assert cli.invoke(app, args(tmp_path / "local")).exit_code == 0
    res = cli.invoke(app, args(tmp_path / "ray", "--backend", "ray", "--workers", "2"))
    assert res.exit_code == 0, res.output
    load = lambda out: sorted(
        (r["task"], r["seed"], r["episode"], r["solver"], r["success"], r["env_steps"], r["chunk_nfe"])
        for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())
    )
    assert load(tmp_path / "local") == load(tmp_path / "ray") and len(load(tmp_path / "ray")) == 8


def test_unknown_backend_is_refused(checkpoint, tmp_path):
    res = CliRunner().invoke(
        app, ["run", "--policy", str(checkpoint), "--backend", "slurm", "--out", str(tmp_path / "r")]
    )
    assert res.exit_code == 2 and "unknown --backend 'slurm'" in res.stderr and not (tmp_path / "r").exists()


def test_videos_of_the_first_episodes(checkpoint, tmp_path):
    av = pytest.importorskip("av")
    res = CliRunner().invoke(
        app,
        [
            "run",
            "--policy",
            str(checkpoint),
            "--solver",
            "euler:n=2",
            "--episodes",
            "2",
            "--seeds",
            "0,1",
            "--max-steps",
            "3",
            "--videos",
            "1",
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 0, res.output
    videos = sorted(p.name for p in (tmp_path / "r" / "videos").iterdir())
    assert videos == ["reach-v3_seed0_ep0_euler-n-2_failure.mp4"]  # 3 steps never reach the goal
    with av.open(str(tmp_path / "r" / "videos" / videos[0])) as clip:
        frames = [f.to_ndarray(format="rgb24") for f in clip.decode(video=0)]
    assert len(frames) == 4 and frames[0].shape == (128, 128, 3)  # the reset frame + 3 steps, MetaWorld's camera


def _spawned_workers(parent: int) -> list[int]:
    """PIDs of the multiprocessing workers (not the resource tracker) started by ``parent``."""
    from pathlib import Path

    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and b"spawn_main" in cmd:
            pids.append(int(proc.name))
    return pids


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_nothing_is_lost_or_doubled(checkpoint, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "probeflow_eval.cli",
        "run",
        "--policy",
        str(checkpoint),
        "--solver",
        "euler:n=2",
        "--episodes",
        "6",
        "--seeds",
        "0,1,2",
        "--max-steps",
        "40",
        "--workers",
        "2",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "MUJOCO_GL": "egl"})
    deadline = time.time() + 120
    while time.time() < deadline and not ((out / "episodes.jsonl").exists() and (out / "episodes.jsonl").read_text()):
        time.sleep(0.2)
    workers = _spawned_workers(proc.pid)
    assert workers, "no worker process found"
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err.decode()[-2000:]
    assert "retrying its unit once in a fresh worker" in err.decode()
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    keys = [(r["seed"], r["episode"]) for r in records]
    assert sorted(keys) == [(s, e) for s in range(3) for e in range(6)]  # every episode once
    assert all(r["error"] is None for r in records)  # the retry ran them for real


def test_unwritable_output_directory_is_refused(checkpoint, tmp_path):
    (tmp_path / "file").write_text("not a directory")
    res = CliRunner().invoke(app, run_args(checkpoint, tmp_path / "file" / "run"))
    assert res.exit_code == 2 and "file is not a directory, so" in res.stderr and "run cannot be made" in res.stderr
    assert not (tmp_path / "file").is_dir()


def test_a_line_cut_by_a_kill_is_run_again(checkpoint, tmp_path):
    cli = CliRunner()
    assert cli.invoke(app, run_args(checkpoint, tmp_path / "run")).exit_code == 0
    path = tmp_path / "run" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])  # killed mid-write
    assert cli.invoke(app, run_args(checkpoint, tmp_path / "run")).exit_code == 0
    from probeflow_eval.run import read_run

    _, records = read_run(tmp_path / "run")
    assert sorted((r.solver, r.episode) for r in records) == sorted(
        (json.loads(x)["solver"], json.loads(x)["episode"]) for x in lines
    )


def test_an_env_that_raises_is_recorded_and_the_run_goes_on(checkpoint):
    import gymnasium as gym

    from probeflow_eval.envs import make_env
    from probeflow_eval.policies import load_policy
    from probeflow_eval.run import run_episode

    class Unstable(gym.Wrapper):  # fault injection around the real env
        def reset(self, **kwargs):
            self.steps = 0
            return super().reset(**kwargs)

        def step(self, action):
            if self.steps >= 3:
                raise RuntimeError("MuJoCo instability")
            self.steps += 1
            return super().step(action)

    env = make_env("metaworld_mt50", "reach-v3", max_episode_steps=20)
    policy = load_policy(checkpoint)
    rec = run_episode(
        Unstable(env), policy, suite="metaworld_mt50", task="reach-v3", seed=0, episode=0, solver="euler:n=10"
    )
    assert rec.error == "RuntimeError: MuJoCo instability" and rec.success is False and rec.env_steps == 3
    ok = run_episode(env, policy, suite="metaworld_mt50", task="reach-v3", seed=0, episode=1, solver="euler:n=10")
    assert ok.error is None and ok.env_steps > 3
    env.close()


def test_each_suite_says_its_own_step_limit():
    from probeflow_eval.envs import get_suite

    assert get_suite("metaworld_mt50").default_max_steps() == 500
    assert [
        get_suite(s).default_max_steps() for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    ] == [220, 280, 300, 520]


def test_command_lines_are_written_once_and_shell_quoted():
    import shlex

    from probeflow_eval.core._command import command_line

    line = command_line(
        "report experts",
        [("--out", "a b.md"), ("--overwrite", True), ("--title", None), ("--record-chunks", False)],
        positional=["data/x y", "data/z"],
    )
    assert line == "probeflow-eval report experts 'data/x y' data/z --out 'a b.md' --overwrite"
    assert shlex.split(line)[3:] == ["data/x y", "data/z", "--out", "a b.md", "--overwrite"]


def test_sweep_solvers_are_built_by_the_registry_with_the_users_spelling():
    from probeflow_eval.run.config import sweep_solvers

    choices = sweep_solvers("epsilon", "0.001, 0.002", " probeflow:n_max=20 ")
    assert [c.label for c in choices] == ["probeflow:n_max=20,epsilon=0.001", "probeflow:n_max=20,epsilon=0.002"]
    assert [c.solver for c in choices] == [make_solver(c.label) for c in choices]
    with pytest.raises(ValueError, match="must not set epsilon"):
        sweep_solvers("epsilon", "0.1", "probeflow:epsilon=0.2")


def test_config_refuses_any_run_flag_given_even_at_its_default(tmp_path):
    from probeflow_eval.run import RunConfig

    # refused before the manifest is read: a flag equal to its default was still given
    with pytest.raises(ValueError, match=r"leave out the run flags given beside it \(episodes\)"):
        RunConfig.from_manifest(tmp_path / "missing.json", {"episodes": 10, "seeds": None})
    res = CliRunner().invoke(app, ["run", "--config", str(tmp_path / "missing.json"), "--device", "cpu"])
    assert res.exit_code == 2 and "(device)" in res.output
