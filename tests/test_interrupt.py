"""Interrupting and sharing a run, for real: signals to real multi-worker runs, a second run on one directory,
damaged and duplicated records. Each signal test checks the exit code, that no process of the run is left,
and that resuming gives the same episodes as a run never interrupted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app

pytestmark = pytest.mark.sim
EXIT_DEADLINE_S = 30  # a hang, not a speed goal: the measured times are in the closing note


def run_args(checkpoint, out, *extra, episodes=12):
    return [
        "run",
        "--policy",
        str(checkpoint),
        "--solver",
        "euler:n=2",
        "--tasks",
        "reach-v3",
        "--episodes",
        str(episodes),
        "--seeds",
        "0,1",
        "--max-steps",
        "60",
        "--out",
        str(out),
        *extra,
    ]


def start(args):
    """The CLI in its own session and process group, as a terminal would run it."""
    return subprocess.Popen(
        [sys.executable, "-m", "probeflow_eval.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )


def wait_for_records(out: Path, proc, n: int = 1, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        path = out / "episodes.jsonl"
        if path.exists() and len(path.read_bytes().splitlines()) >= n:
            return
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        time.sleep(0.1)
    raise AssertionError(f"no {n} records in {out} after {timeout} s")


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, pgid) of a process, None if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1]), int(fields[2])


def processes_of(root: int) -> set[int]:
    """Every live process in ``root``'s process group or descending from it."""
    table = {int(p.name): _stat(int(p.name)) for p in Path("/proc").iterdir() if p.name.isdigit()}
    live = {pid: st for pid, st in table.items() if st is not None and st[0] != "Z"}
    found = {pid for pid, (_, _, pgid) in live.items() if pgid == root}
    frontier = {root}
    while frontier:
        frontier = {pid for pid, (_, ppid, _) in live.items() if ppid in frontier and pid not in found} - found
        found |= frontier
    return found - {root}


def gone(pids: set[int], timeout: float = 10) -> set[int]:
    """The pids still alive after ``timeout`` seconds of waiting."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        alive = {p for p in pids if (st := _stat(p)) is not None and st[0] != "Z"}
        if not alive:
            return set()
        time.sleep(0.1)
    return alive


def episodes(out: Path) -> list[tuple]:
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return sorted(
        (r["task"], r["seed"], r["episode"], r["solver"], r["success"], r["env_steps"], r["chunk_nfe"]) for r in rows
    )


@pytest.fixture(scope="module")
def uninterrupted(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    res = CliRunner().invoke(app, run_args(checkpoint, out))
    assert res.exit_code == 0, res.output
    return episodes(out)


def interrupt_and_resume(checkpoint, tmp_path, send, expected_code, *extra):
    out = tmp_path / "run"
    proc = start(run_args(checkpoint, out, *extra))
    wait_for_records(out, proc, n=2)
    members = processes_of(proc.pid)
    t0 = time.monotonic()
    send(proc)
    _, err = proc.communicate(timeout=EXIT_DEADLINE_S)
    elapsed = time.monotonic() - t0
    assert proc.returncode == expected_code, err.decode()[-3000:]
    assert "resume with: probeflow-eval run" in err.decode()
    assert "Traceback" not in err.decode(), err.decode()[-3000:]  # no worker's either
    assert gone(members | processes_of(proc.pid)) == set(), "processes of the run outlived it"
    summary = json.loads((out / "summary.json").read_text())  # written on the way out, strict JSON
    partial = len((out / "episodes.jsonl").read_text().splitlines())
    assert summary["solvers"][0]["episodes"] == partial < 24
    res = CliRunner().invoke(app, run_args(checkpoint, out, *extra))
    assert res.exit_code == 0, res.output
    return elapsed, episodes(out)


@pytest.mark.slow
def test_ctrl_c_to_the_group_stops_a_two_worker_run_and_resuming_completes_it(checkpoint, tmp_path, uninterrupted):
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), 130, "--workers", "2"
    )
    assert resumed == uninterrupted


@pytest.mark.slow
def test_sigterm_to_the_main_process_leaves_no_worker(checkpoint, tmp_path, uninterrupted):
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: p.send_signal(signal.SIGTERM), 143, "--workers", "2"
    )
    assert resumed == uninterrupted


@pytest.mark.slow
def test_ctrl_c_stops_a_batched_two_worker_run_and_resuming_gives_the_batch_1_records(
    checkpoint, tmp_path, uninterrupted
):
    """The episodes in flight in every slot are cancelled and rerun; records equal the unbatched run's."""
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), 130, "--workers", "2", "--batch", "3"
    )
    assert resumed == uninterrupted


@pytest.mark.slow
def test_sigterm_stops_a_batched_ray_run_and_resuming_gives_the_batch_1_records(checkpoint, tmp_path, uninterrupted):
    pytest.importorskip("ray")
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: p.send_signal(signal.SIGTERM), 143, "--backend", "ray", "--workers", "2",
        "--batch", "4",
    )  # fmt: skip
    assert resumed == uninterrupted


def test_ctrl_c_stops_a_serial_run(checkpoint, tmp_path, uninterrupted):
    _, resumed = interrupt_and_resume(checkpoint, tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), 130)
    assert resumed == uninterrupted


@pytest.mark.slow
def test_a_second_ctrl_c_exits_at_once(checkpoint, tmp_path):
    out = tmp_path / "run"
    proc = start(run_args(checkpoint, out, "--workers", "2", episodes=40))
    wait_for_records(out, proc)
    members = processes_of(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=EXIT_DEADLINE_S)
    assert proc.returncode == 130
    assert "Traceback" not in err.decode(), err.decode()[-3000:]
    assert gone(members) == set()
    lines = (out / "episodes.jsonl").read_bytes()
    assert lines.endswith(b"\n") and all(json.loads(x) for x in lines.splitlines())  # never half a record


@pytest.mark.slow
def test_ctrl_c_stops_a_ray_run(checkpoint, tmp_path, uninterrupted):
    pytest.importorskip("ray")
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), 130, "--backend", "ray", "--workers", "2"
    )
    assert resumed == uninterrupted


@pytest.mark.slow
def test_sigterm_stops_a_ray_run(checkpoint, tmp_path, uninterrupted):
    pytest.importorskip("ray")  # ray.init installs its own SIGTERM handler (exit 1): ours must win
    _, resumed = interrupt_and_resume(
        checkpoint, tmp_path, lambda p: p.send_signal(signal.SIGTERM), 143, "--backend", "ray", "--workers", "2"
    )
    assert resumed == uninterrupted


def test_workers_die_with_a_killed_main_process_and_its_lock_does_not_block(checkpoint, tmp_path, uninterrupted):
    out = tmp_path / "run"
    proc = start(run_args(checkpoint, out, "--workers", "2"))
    wait_for_records(out, proc)
    members = processes_of(proc.pid)
    assert len(members) >= 2  # the two workers (and the resource tracker)
    # a second run on the same directory is refused while the first lives, naming its pid
    res = CliRunner().invoke(app, run_args(checkpoint, out, "--workers", "2"))
    assert res.exit_code == 2 and f"another probeflow-eval run (pid {proc.pid})" in res.stderr
    proc.kill()
    proc.wait()
    assert gone(members) == set(), "workers outlived a SIGKILLed main process"
    res = CliRunner().invoke(app, run_args(checkpoint, out))  # the dead run's lock died with it
    assert res.exit_code == 0, res.output
    assert episodes(out) == uninterrupted


def test_a_damaged_line_is_named_moved_aside_and_its_episode_run_again(checkpoint, tmp_path):
    out = tmp_path / "run"
    args = run_args(checkpoint, out, episodes=2)
    assert CliRunner().invoke(app, args).exit_code == 0
    path = out / "episodes.jsonl"
    lines, before = path.read_text().splitlines(), episodes(out)
    damaged = "#" + lines[1][1:]  # e.g. a disk error or a hand edit gone wrong
    path.write_text("\n".join([lines[0], damaged, *lines[2:]]) + "\n")
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert f"{path}:2 is not an episode record" in res.stderr
    rejected = [json.loads(x) for x in (out / "episodes.rejected.jsonl").read_text().splitlines()]
    assert [(r["line"], r["text"]) for r in rejected] == [(2, damaged)]
    assert episodes(out) == before  # the file is clean again, the episode re-run with the same outcome


def test_duplicates_from_two_concurrent_old_runs_are_reported_and_the_first_kept(checkpoint, tmp_path):
    out = tmp_path / "run"
    args = run_args(checkpoint, out, episodes=2)
    assert CliRunner().invoke(app, args).exit_code == 0
    path = out / "episodes.jsonl"
    lines = path.read_text().splitlines()
    twin = json.loads(lines[0])
    twin["wall_s"] = 123.0  # the second writer's copy of the same episode
    path.write_text("\n".join([*lines, json.dumps(twin)]) + "\n")
    res = CliRunner().invoke(app, ["report", "markdown", str(out), "--out", str(tmp_path / "r.md")])
    assert res.exit_code == 0, res.output
    assert "1 duplicate episode record(s)" in res.stderr and "kept the first of each (e.g. line 1" in res.stderr
    assert f"{len(lines)} episodes" in (tmp_path / "r.md").read_text()
    res = CliRunner().invoke(app, args)  # a writer moves the duplicate aside
    assert res.exit_code == 0 and path.read_text().splitlines() == lines
    assert json.loads((out / "episodes.rejected.jsonl").read_text())["reason"] == "duplicate of line 1"
