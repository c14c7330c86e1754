"""Stopping and reading, quietly and truly: Ctrl-C at any moment of a command (importing, workers starting) is one
line and exit 130, never a traceback; a stop during a batched solve records nothing of that batch, so the summary
counts what the records file holds; a reader that closes stdout (``| head -1``) ends a command with 141 and
nothing on stderr; a chunk file with odd shapes is named itself, not its intact neighbour; a fidelity file that
shares no solver with the runs is refused, and a rank correlation that cannot be computed says why."""

from __future__ import annotations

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

DEADLINE_S = 60  # a hang, not a speed goal


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def start(*args, module="probeflow_eval.cli", stdout=subprocess.DEVNULL):
    """The CLI in its own session and process group, as a terminal would run it."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *map(str, args)],
        stdout=stdout,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )


# ------------------------------------------------------------------ processes, as /proc shows them
def _read(path: str) -> str:
    try:
        return Path(path).read_text(errors="replace")
    except OSError:
        return ""


def children(root: int) -> set[int]:
    """Every live descendant of ``root``."""
    parent = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and (stat := _read(f"/proc/{p.name}/stat")):
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parent[int(p.name)] = int(fields[1])
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, ppid in parent.items() if ppid in frontier} - found
        found |= frontier
    return found


def importing_torch(pid: int) -> bool:
    """``pid`` has begun loading torch: the CLI is in the middle of its seconds of imports."""
    return "libtorch" in _read(f"/proc/{pid}/maps")


def a_worker_importing(proc: subprocess.Popen) -> bool:
    """A spawned worker of ``proc`` is importing its modules (numpy, torch: up to seconds), so Python's own
    handlers are in place there (a signal before them would just end it, quietly) and its loop's are not yet."""
    return any(
        "spawn_main" in _read(f"/proc/{pid}/cmdline") and any(lib in _read(f"/proc/{pid}/maps") for lib in IMPORTS)
        for pid in children(proc.pid)
    )


IMPORTS = ("_multiarray_umath", "libtorch")  # numpy's and torch's extensions, loaded early in a worker's imports


def wait_until(proc: subprocess.Popen, moment, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not moment(proc):
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert time.monotonic() < deadline, f"{moment.__name__} never came"
        time.sleep(0.01)


MOMENTS = {"importing": lambda p: importing_torch(p.pid), "workers starting": a_worker_importing}


@pytest.fixture(scope="module")
def tiny_run_args(checkpoint):
    def args(out):
        return ["run", "--policy", checkpoint, "--solver", "euler:n=2", "--tasks", "reach-v3", "--episodes", "1",
                "--seeds", "0,1", "--max-steps", "20", "--workers", "2", "--out", out]  # fmt: skip

    return args


def collect_args(out):
    return ["collect", "--tasks", "reach-v3,push-v3", "--episodes", "1", "--max-steps", "20", "--workers", "2",
            "--out", out]  # fmt: skip


def test_ctrl_c_while_the_cli_imports_is_one_line_and_130():
    """Both entry points (the console script runs probeflow_eval.__main__:main), before typer and torch load."""
    for module in ("probeflow_eval", "probeflow_eval.cli"):
        proc = start("protocols", module=module)
        wait_until(proc, MOMENTS["importing"])
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=DEADLINE_S)
        assert proc.returncode == 130, err.decode()[-3000:]
        assert err.decode().strip().splitlines() == ["interrupted while starting; nothing was done"], module


def test_ctrl_c_inside_a_command_without_its_own_handler_is_one_line_and_130(monkeypatch):
    import probeflow_eval.envs.protocols

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(probeflow_eval.envs.protocols, "protocols_markdown", interrupted)
    res = invoke("protocols")
    assert (res.exit_code, res.stderr.strip()) == (130, "interrupted"), res.output  # was click's "Aborted!", exit 1


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("moment", list(MOMENTS))
@pytest.mark.parametrize("command", ["run", "collect"])
def test_ctrl_c_at_any_moment_of_a_two_worker_command_prints_no_traceback(command, moment, tiny_run_args, tmp_path):
    out = tmp_path / "out"
    args = tiny_run_args(out) if command == "run" else collect_args(out)
    proc = start(*args)
    try:
        wait_until(proc, MOMENTS[moment])
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = err.decode()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert "a worker died" not in err, err  # a worker stopped by the Ctrl-C is not "retried" while stopping
    assert proc.returncode == 130, err[-3000:]
    if moment == "importing":
        assert not out.exists()  # nothing was started, nothing written
        return
    assert "resume with: probeflow-eval " + command in err.strip().splitlines()[-1], err
    if command == "run":  # what finished is kept, and the summary written on the way out counts exactly that
        lines = (out / "episodes.jsonl").read_text().splitlines() if (out / "episodes.jsonl").exists() else []
        summary = json.loads((out / "summary.json").read_text())["solvers"]
        assert sum(s["episodes"] + s["errors"] for s in summary) == len(lines)
    res = invoke(*args)  # rerunning resumes it to the end
    assert res.exit_code == 0, res.output


# ------------------------------------------------------------------ a stop in the middle of a batched solve
@pytest.mark.sim
def test_a_stop_during_a_batched_solve_records_nothing_of_the_batch_and_the_summary_counts_the_file(
    checkpoint, tmp_path, monkeypatch
):
    """Made deterministic: the Ctrl-C (a real SIGINT to this process) lands inside a two-row solve, after a first
    record. The solve is cancelled; before the fix the batch's episodes became error records appended to the file
    (4 lines where the summary counted 2 episodes, as once seen under load)."""
    from probeflow_eval.policies import FlowPolicy
    from probeflow_eval.run.rundir import RunDir

    appended, sent = [0], [False]
    append, velocity = RunDir.append, FlowPolicy._velocity

    def counting_append(self, record):
        append(self, record)
        appended[0] += 1

    def interrupting_velocity(self):
        inner = velocity(self)

        def v(x, t, cond):
            if appended[0] >= 1 and x.shape[0] >= 2 and not sent[0]:
                sent[0] = True
                os.kill(os.getpid(), signal.SIGINT)
            return inner(x, t, cond)

        return v

    monkeypatch.setattr(RunDir, "append", counting_append)
    monkeypatch.setattr(FlowPolicy, "_velocity", interrupting_velocity)
    out = tmp_path / "run"
    res = invoke("run", "--policy", checkpoint, "--solver", "euler:n=2", "--tasks", "reach-v3", "--episodes", "4",
                 "--seeds", "0", "--max-steps", "20", "--batch", "2", "--out", out)  # fmt: skip
    assert sent[0], "the stop never landed in a batched solve"
    assert res.exit_code == 130, res.output
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert rows and all(r["error"] is None for r in rows), [r["error"] for r in rows]
    (summary,) = json.loads((out / "summary.json").read_text())["solvers"]
    assert (summary["episodes"], summary["errors"]) == (len(rows), 0)
    monkeypatch.undo()
    res = invoke("run", "--policy", checkpoint, "--solver", "euler:n=2", "--tasks", "reach-v3", "--episodes", "4",
                 "--seeds", "0", "--max-steps", "20", "--batch", "2", "--out", out)  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4


# ------------------------------------------------------------------ a reader that went away
@pytest.fixture(scope="module")
def recorded(checkpoint, tmp_path_factory):
    """A tiny recorded run: three Euler solvers, one episode of seeds 0 and 1 (two chunk files per solver)."""
    out = tmp_path_factory.mktemp("quiet") / "run"
    res = invoke("run", "--policy", checkpoint, "--solver", "euler:n=1", "--solver", "euler:n=2", "--solver",
                 "euler:n=3", "--tasks", "reach-v3", "--episodes", "1", "--seeds", "0,1", "--max-steps", "20",
                 "--record-chunks", "--out", out)  # fmt: skip
    assert res.exit_code == 0, res.output
    return out


def closed_stdout(*args) -> subprocess.CompletedProcess:
    """The command with its stdout a pipe whose reader has already gone, as after `| head -1` read its line."""
    read, write = os.pipe()
    os.close(read)
    try:
        cmd = [sys.executable, "-m", "probeflow_eval.cli", *map(str, args)]
        env = {**os.environ, "MUJOCO_GL": "egl"}
        return subprocess.run(cmd, stdout=write, stderr=subprocess.PIPE, timeout=DEADLINE_S, env=env)
    finally:
        os.close(write)


PRINTING = {  # command -> its arguments, given the recorded run and the demonstrations
    "protocols": lambda run, demos: ["protocols"],
    "solvers": lambda run, demos: ["solvers"],
    "report experts": lambda run, demos: ["report", "experts", demos],
    "fidelity": lambda run, demos: ["fidelity", run, "--reference", "euler:n=4", "--recorded-under", "euler:n=2"],
    "run (its tables)": lambda run, demos: ["run", "--config", run / "manifest.json", "--out", run],
}


@pytest.mark.sim
@pytest.mark.parametrize("command", list(PRINTING))
def test_a_closed_stdout_ends_a_command_quietly_with_141(command, recorded, checkpoint):
    res = closed_stdout(*PRINTING[command](recorded, checkpoint.parent / "demos"))
    assert (res.returncode, res.stderr.decode()) == (141, "")


# ------------------------------------------------------------------ a damaged chunk file is the one named
def _rewrite(path, change):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
    tensors = load_file(str(path))
    change(tensors)
    save_file(tensors, str(path), metadata=meta)


DAMAGE = {  # kind -> a change of one file's tensors that every check of the file alone lets through
    "x0 of another horizon": lambda t: t.__setitem__("x0", t["x0"][:, :-1].contiguous()),
    "state of another width": lambda t: t.__setitem__("obs.state", t["obs.state"][:, :-1].contiguous()),
    "an input renamed": lambda t: t.__setitem__("obs.stat", t.pop("obs.state")),
}
READERS = {
    "fidelity": ["fidelity", "--reference", "euler:n=4", "--recorded-under", "euler:n=2"],
    "calibrate": ["calibrate", "--family", "euler", "--tolerance", "0.5", "--reference", "euler:n=4",
                  "--recorded-under", "euler:n=2"],
}  # fmt: skip


def euler2_files(run: Path) -> list[Path]:
    """The two chunk files recorded under euler:n=2, in the order the readers read them (seed 0, then seed 1)."""
    from probeflow_eval.run.chunks import chunk_file

    rows = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    keys = [(r["suite"], r["task"], r["seed"], r["episode"], r["solver"]) for r in rows if r["solver"] == "euler:n=2"]
    return [chunk_file(run, k) for k in sorted(keys, key=lambda k: k[2])]


@pytest.mark.sim
@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("which", [0, 1], ids=["first", "second"])
@pytest.mark.parametrize("kind", list(DAMAGE))
def test_a_chunk_file_of_odd_shapes_is_named_not_its_intact_neighbour(recorded, tmp_path, kind, which, reader):
    run = shutil.copytree(recorded, tmp_path / "run")
    files = euler2_files(run)
    assert len(files) == 2
    damaged, intact = files[which], files[1 - which]
    _rewrite(damaged, DAMAGE[kind])
    res = invoke(READERS[reader][0], run, *READERS[reader][1:])
    assert res.exit_code == 2, res.output
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"error: chunk file {damaged}: expected") and "per-chunk shapes" in line, line
    assert intact.name not in line, line


def test_without_the_policy_the_odd_file_is_told_by_the_majority_and_a_tie_names_both(tmp_path):
    import torch

    from probeflow_eval.results.records import EpisodeRecord
    from probeflow_eval.run.chunks import chunk_file, read_chunk_files, write_chunks

    def record(episode, width):
        times = ["nfe", "steps", "calls", "similarity", "encoder_ms", "solver_ms", "total_ms", "env_ms", "wall_s"]
        rec = EpisodeRecord(suite="s", task="t", seed=0, episode=episode, solver="euler:n=2", success=False,
                            env_steps=1, chunks=1, **dict.fromkeys(times, 1.0))  # fmt: skip
        write_chunks(tmp_path, rec.key(), [{"obs": {"state": torch.zeros(1, width)}, "x0": torch.zeros(1, 2, 2)}])
        return rec

    odd, *usual = [record(0, 5), record(1, 3), record(2, 3)]
    with pytest.raises(ValueError) as raised:
        read_chunk_files(tmp_path, [odd, *usual])
    assert str(raised.value).startswith(f"chunk file {chunk_file(tmp_path, odd.key())}: expected the per-chunk shapes")
    assert "other 2 files" in str(raised.value)
    with pytest.raises(ValueError) as raised:
        read_chunk_files(tmp_path, [odd, usual[0]])
    assert str(chunk_file(tmp_path, odd.key())) in str(raised.value)
    assert str(chunk_file(tmp_path, usual[0].key())) in str(raised.value)
    assert "one of them is damaged" in str(raised.value)


# ------------------------------------------------------------------ report --fidelity: the join says what it joined
def fidelity_file(path: Path, specs, error=lambda i: 0.01 * (i + 1)) -> Path:
    rows = [{"spec": s, "error_mean": error(i), "error_p95": 2 * error(i)} for i, s in enumerate(specs)]
    path.write_text(json.dumps({"reference": "euler:n=64", "chunks": 6, "rows": rows}))
    return path


@pytest.mark.sim
def test_a_fidelity_file_sharing_no_solver_with_the_runs_is_refused_naming_both_sets(recorded, tmp_path):
    fid = fidelity_file(tmp_path / "f.json", ["rk4:n=2", "heun:n=3"])
    res = invoke("report", "markdown", recorded, "--out", tmp_path / "r.md", "--fidelity", fid)
    assert res.exit_code == 2, res.output
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"error: --fidelity {fid}: ") and "shares no solver" in line, line
    assert "euler:n=1, euler:n=2, euler:n=3" in line and "rk4:n=2, heun:n=3" in line, line
    assert not (tmp_path / "r.md").exists()


# shared solvers -> what the report must say instead of nan
UNDEFINED = {
    "one shared": (["euler:n=2", "rk4:n=2"], "1 solver(s) in both the runs and the fidelity file"),
    "two shared": (["euler:n=1", "euler:n=2"], "2 solver(s) in both the runs and the fidelity file"),
    "three shared, one success or one error": (["euler:n=1", "euler:n=2", "euler:n=3"], "every solver in both has"),
}


@pytest.mark.sim
@pytest.mark.parametrize("case", list(UNDEFINED))
def test_a_rank_correlation_that_cannot_be_computed_says_why_instead_of_nan(recorded, tmp_path, case):
    specs, says = UNDEFINED[case]
    fid = fidelity_file(tmp_path / "f.json", specs, error=lambda i: 0.01)  # one error: undefined whatever succeeds
    res = invoke("report", "markdown", recorded, "--out", tmp_path / "r.md", "--fidelity", fid)
    assert res.exit_code == 0, res.output
    (line,) = [x for x in (tmp_path / "r.md").read_text().splitlines() if "Spearman" in x]
    assert "nan" not in line and f"not defined ({says}" in line, line
