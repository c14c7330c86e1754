"""Numbers you can trust: a machine fault is never scored as a policy failure, nothing is written through a
link or before a refusal, every bad file is named, and the checkpoint behind a run is pinned.

Each test drives the real command (real subprocesses for the process and disk cases) and checks what a user
sees: the exit code, one line on stderr, what is on disk.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app

pytestmark = pytest.mark.sim
CLI = [sys.executable, "-m", "probeflow_eval.cli"]
OUTCOME = (
    "task",
    "seed",
    "episode",
    "solver",
    "success",
    "env_steps",
    "chunks",
    "chunk_nfe",
    "chunk_steps",
    "chunk_similarity",
    "failure",
)


def run_args(policy, out, *extra, episodes=2, seeds="0"):
    return [
        "run",
        "--policy",
        str(policy),
        "--solver",
        "euler:n=2",
        "--solver",
        "probeflow",
        "--episodes",
        str(episodes),
        "--seeds",
        seeds,
        "--max-steps",
        "20",
        "--out",
        str(out),
        *extra,
    ]


def invoke(args):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_error_line(res) -> str:
    """The single stderr line a refused command prints (no traceback)."""
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert "Traceback" not in res.stderr and res.exception is None or isinstance(res.exception, SystemExit), res.stderr
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, res.stderr
    return errors[0]


def outcomes(out: Path) -> list[tuple]:
    """Every record's outcome fields (no timings), sorted: what two equal runs share."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return sorted(tuple(json.dumps(r.get(k)) for k in OUTCOME) for r in rows)


@pytest.fixture
def finished(checkpoint, tmp_path):
    out = tmp_path / "run"
    res = invoke(run_args(checkpoint, out))
    assert res.exit_code == 0, res.output
    return out


# ------------------------------------------------------------------ 1. machine faults are not outcomes
def test_a_broken_renderer_is_refused_before_anything_is_written(checkpoint, tmp_path):
    out = tmp_path / "x"
    proc = subprocess.run(
        [*CLI, *run_args(checkpoint, out, "--workers", "2")],
        capture_output=True,
        text=True,
        env={**os.environ, "MUJOCO_GL": "bogus"},
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert "preflight" in proc.stderr and "MUJOCO_GL" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()  # before: 0.0 % success, exit 0, and a resume that reran nothing


def test_unreadable_weights_and_an_unusable_device_are_refused_with_nothing_written(checkpoint, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    (broken / "model.safetensors").write_bytes(b"not weights")
    for policy, extra in ((broken, ()), (checkpoint, ("--device", "meta"))):
        out = tmp_path / f"out_{len(extra)}"
        res = invoke(run_args(policy, out, *extra))
        assert res.exit_code == 2 and one_error_line(res).startswith("error: preflight"), res.output
        assert not out.exists()


def test_error_records_are_in_no_rate_exit_1_and_are_rerun_on_resume(checkpoint, finished, tmp_path):
    """What a fault leaves (a write that failed, a worker that died twice): an error record. The table counts it
    apart, the run exits 1, and resuming reruns that episode to the record an unfaulted run has."""
    from probeflow_eval.results.records import EpisodeRecord
    from probeflow_eval.run.rundir import read_run

    reference = outcomes(finished)
    path = finished / "episodes.jsonl"
    lines = path.read_text().splitlines()
    victim = json.loads(lines[0])
    error = EpisodeRecord.errored(
        suite=victim["suite"],
        task=victim["task"],
        seed=victim["seed"],
        episode=victim["episode"],
        solver=victim["solver"],
        error="OSError: [Errno 28] No space left on device",
    )
    from probeflow_eval.core._json import dumps

    path.write_text("\n".join([dumps(error.to_json()), *lines[1:]]) + "\n")
    res = invoke(["report", "markdown", finished, "--out", tmp_path / "r.md"])
    assert res.exit_code == 0, res.output
    _, records = read_run(finished)
    from probeflow_eval.results.aggregate import summarize
    from probeflow_eval.results.tables import markdown_table

    summary = {s.solver: s for s in summarize(records)}[victim["solver"]]
    assert (summary.episodes, summary.errors) == (1, 1)  # one outcome left; the error counts in no rate
    assert "Errors (not counted)" in markdown_table(list(summarize(records)))
    res = invoke(run_args(checkpoint, finished))
    assert res.exit_code == 0, res.output
    assert "machine error" in res.stderr and outcomes(finished) == reference
    kept = [json.loads(x) for x in (finished / "episodes.errors.jsonl").read_text().splitlines()]
    assert [r["error"] for r in kept] == ["OSError: [Errno 28] No space left on device"]


@pytest.mark.slow
def test_a_disk_that_fills_mid_run_exits_non_zero_and_resumes_to_the_uninterrupted_run(checkpoint, tmp_path):
    reference = tmp_path / "reference"
    res = invoke(run_args(checkpoint, reference, "--record-chunks", episodes=6, seeds="0,1"))
    assert res.exit_code == 0, res.output
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=40k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        out = disk / "run"
        cmd = [*CLI, *run_args(checkpoint, out, "--record-chunks", episodes=6, seeds="0,1")]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 1, proc.stdout + proc.stderr
        assert "Traceback" not in proc.stderr and "No space left on device" in proc.stderr, proc.stderr
        if (out / "summary.json").exists():  # the faulted episodes are errors, in no rate
            summary = json.loads((out / "summary.json").read_text())["solvers"]
            assert sum(s["errors"] for s in summary) >= 1
        subprocess.run(["mount", "-o", "remount,size=20m", str(disk)], check=True)
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert outcomes(out) == outcomes(reference)  # episode for episode
        assert len(list((out / "chunks").rglob("*.safetensors"))) == len(outcomes(reference))
        assert not list(out.rglob("*.tmp"))
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


# ------------------------------------------------------------------ 2. no write follows a link
@pytest.mark.parametrize("member", [".lock", "summary.json", "episodes.jsonl", "manifest.json"])
def test_a_run_directory_whose_members_are_links_is_refused(checkpoint, finished, tmp_path, member):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (finished / member).unlink()
    (finished / member).symlink_to(victim)
    res = invoke(run_args(checkpoint, finished))
    assert res.exit_code == 2 and "symbolic link" in one_error_line(res)
    assert victim.read_text() == "precious\n"  # before: .lock held the pid, summary.json the summary


def test_the_safe_writer_never_writes_through_a_link_or_leaves_a_temp_file(tmp_path):
    from probeflow_eval.core._io import OutputError, open_append, write_text

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (tmp_path / "out.json").symlink_to(victim)
    for write in (lambda: write_text(tmp_path / "out.json", "x"), lambda: open_append(tmp_path / "out.json")):
        with pytest.raises(OutputError, match="symbolic link"):
            write()
    assert victim.read_text() == "precious\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "out.json",
        "victim.txt",
    ]


# ------------------------------------------------------------------ 4. the checkpoint behind a run is pinned
def test_resume_refuses_a_checkpoint_retrained_in_place(checkpoint, tmp_path):
    ck = tmp_path / "ck"
    shutil.copytree(checkpoint, ck)
    out = tmp_path / "run"
    assert invoke(run_args(ck, out, episodes=1)).exit_code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["policy_pin"]["location"] == str(ck.resolve()) and len(manifest["policy_pin"]["sha256"]) == 64
    res = invoke(
        [
            "train",
            "--data",
            checkpoint.parent / "demos",
            "--out",
            ck,
            "--steps",
            "20",
            "--batch-size",
            "32",
            "--width",
            "32",
            "--blocks",
            "1",
            "--seed",
            "7",
            "--no-progress",
            "--overwrite",
        ]
    )
    assert res.exit_code == 0, res.output
    res = invoke(run_args(ck, out, episodes=1))  # before: resumed, mixing two sets of weights in one table
    assert res.exit_code == 2 and "changed since" in one_error_line(res)
    res = invoke(["run", "--config", out / "manifest.json", "--out", tmp_path / "again"])
    assert res.exit_code == 2 and "changed since" in one_error_line(res)
    assert not (tmp_path / "again").exists()


def test_a_relative_policy_is_pinned_to_where_it_was(checkpoint, tmp_path, monkeypatch):
    from probeflow_eval.run.rundir import pinned_policy, read_manifest

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    shutil.copytree(checkpoint, tmp_path / "a" / "ck")
    monkeypatch.chdir(tmp_path / "a")
    out = tmp_path / "run"
    assert invoke(run_args("ck", out, episodes=1)).exit_code == 0
    monkeypatch.chdir(tmp_path / "b")  # another directory: "ck" is not there, or is another checkpoint
    assert pinned_policy(read_manifest(out), out) == str((tmp_path / "a" / "ck").resolve())
    shutil.copytree(checkpoint, tmp_path / "b" / "ck")
    res = invoke(run_args("ck", out, episodes=1))
    assert res.exit_code == 2 and "run into another --out" in one_error_line(res)


# ------------------------------------------------------------------ 6-7. strict readers
@pytest.mark.parametrize(
    "field, value, why",
    [
        ("success", "false", "success must be true or false"),
        ("solver", "euler:n=9", "solver 'euler:n=9' is not in the run's config"),
        ("seed", 7, "seed 7 is not in the run's config"),
        ("episode", 5, "episode 5 is outside its 0..1"),
        ("task", "push-v3", "task 'push-v3' is not in the run's config"),
        ("chunk_nfe", [2], "chunk_nfe has 1 entries"),
    ],
)
def test_a_record_that_is_not_of_this_run_is_damaged_named_and_rerun(checkpoint, finished, field, value, why):
    from probeflow_eval.run.rundir import read_run

    reference = outcomes(finished)
    path = finished / "episodes.jsonl"
    lines = path.read_text().splitlines()
    bad = {**json.loads(lines[0]), field: value}
    path.write_text("\n".join([json.dumps(bad), *lines[1:]]) + "\n")
    _, records = read_run(finished)
    assert len(records) == len(lines) - 1  # before: "false" counted as a success, euler:n=9 got a table row
    res = invoke(run_args(checkpoint, finished))
    assert res.exit_code == 0 and why in res.stderr and f"{path}:1" in res.stderr, res.stderr
    assert outcomes(finished) == reference
    rejected = [json.loads(x) for x in (finished / "episodes.rejected.jsonl").read_text().splitlines()]
    assert rejected[0]["line"] == 1 and why in rejected[0]["reason"]


@pytest.mark.parametrize(
    "manifest, message",
    [
        ([1, 2], "expected a JSON object, got list"),
        ({"format": "probeflow-run", "version": 2}, "its 'config' must be an object"),
        ({"format": "probeflow-run", "version": True, "config": {"solvers": ["euler"]}}, "version True"),
        ({"format": "probeflow-run", "version": 3, "config": {"solvers": ["euler"]}}, "versions 1 to 2"),
    ],
)
def test_a_bad_manifest_is_named_in_one_line(finished, tmp_path, manifest, message):
    (finished / "manifest.json").write_text(json.dumps(manifest))
    res = invoke(["report", "markdown", finished, "--out", tmp_path / "r.md"])
    assert res.exit_code == 2 and message in one_error_line(res) and "manifest.json" in res.stderr
    assert not (tmp_path / "r.md").exists()


def test_a_truncated_archive_is_named_in_one_line(finished, tmp_path):
    data = gzip.compress((finished / "episodes.jsonl").read_bytes())
    (finished / "episodes.jsonl").unlink()
    (finished / "episodes.jsonl.gz").write_bytes(data[: len(data) // 2])
    res = invoke(["report", "markdown", finished, "--out", tmp_path / "r.md"])  # before: "Aborted."
    assert res.exit_code == 2 and "episodes.jsonl.gz is not a readable gzip archive" in one_error_line(res)


# ------------------------------------------------------------------ 10. bounds, and a stop inside a solve
def test_an_absurd_step_count_is_refused_with_its_bound(checkpoint, tmp_path):
    res = invoke(["run", "--policy", checkpoint, "--solver", "euler:n=100000000", "--out", tmp_path / "x"])
    assert res.exit_code == 2 and "must be in 1..1000, got 100000000" in one_error_line(res)
    assert not (tmp_path / "x").exists()


def test_a_stop_request_cancels_a_solve_between_velocity_calls(checkpoint):
    import numpy as np

    from probeflow_eval.core.errors import Cancelled
    from probeflow_eval.policies import load_policy

    policy = load_policy(checkpoint, solver="euler:n=1000")
    calls = []
    velocity = policy.model.velocity
    policy.model.velocity = lambda x, t, c: (calls.append(1), velocity(x, t, c))[1]
    policy.should_stop = lambda: len(calls) >= 5
    policy.reset(seed=0, task="reach-v3")
    with pytest.raises(Cancelled):
        policy.act({"state": np.zeros(39, dtype=np.float32)})
    assert len(calls) == 5  # before: all 1000 calls of the chunk ran before the stop flag was read


def test_sigterm_during_long_solves_stops_the_run_in_seconds(checkpoint, tmp_path):
    out = tmp_path / "run"
    args = [
        "run",
        "--policy",
        str(checkpoint),
        "--solver",
        "euler:n=1000",
        "--solver",
        "rk45:rtol=1e-7,atol=1e-9",
        "--episodes",
        "20",
        "--seeds",
        "0",
        "--max-steps",
        "500",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while not (out / "manifest.json").exists() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        time.sleep(0.1)
    time.sleep(2)  # inside the first episodes' solves
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err.decode()[-2000:]
    assert time.monotonic() - sent < 10, "a stop must not wait for a whole episode of long solves"


@pytest.mark.parametrize("where", ["a_file", "a_file/run"])
def test_an_out_that_cannot_be_a_run_directory_is_refused_before_the_preflight(
    checkpoint, tmp_path, where, monkeypatch
):
    import probeflow_eval.run.runner as runner

    (tmp_path / "a_file").write_text("not a directory\n")
    monkeypatch.setattr(runner, "preflight", lambda *a: pytest.fail("the preflight ran before --out was checked"))
    res = invoke(run_args(checkpoint, tmp_path / where))
    assert res.exit_code == 2 and "not a directory" in one_error_line(res)
    assert (tmp_path / "a_file").read_text() == "not a directory\n"
