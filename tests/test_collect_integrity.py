"""`probeflow-eval collect` for real: signals to a two-worker collection, resuming it, refusing a complete
dataset or another config's, and outputs that cannot be written (a file, a read-only disk, a full disk).

Every case runs the installed command in a subprocess, so what is checked is what a user gets: the exit code,
one line on stderr and no traceback, no process left behind, no ``.tmp`` file, and a dataset that is either
complete (``meta.json``) or resumable to the same bytes as a collection never interrupted."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim
COMMAND = str(Path(sys.executable).with_name("probeflow-eval"))
ENV = {**os.environ, "MUJOCO_GL": "egl", "PYTHONWARNINGS": "ignore"}  # MetaWorld's warnings are not our stderr
EXIT_DEADLINE_S = 10  # a hang, not a speed goal: the measured times are in the closing note
#: long enough that a signal sent when the first task is written finds the others in flight or queued
SLOW = [
    "--tasks",
    "reach-v3,push-v3,door-open-v3,drawer-close-v3",
    "--episodes",
    "6",
    "--max-steps",
    "150",
    "--style",
    "scripted",
]
TINY = ["--tasks", "reach-v3,push-v3", "--episodes", "2", "--max-steps", "30", "--style", "scripted"]


def collect(out: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [COMMAND, "collect", *args, "--out", str(out)], capture_output=True, text=True, env=ENV, timeout=timeout
    )


def start(out: Path, *args: str) -> subprocess.Popen:
    """The command in its own session and process group, as a terminal would run it. Its output goes to files,
    not pipes: an orphaned worker holding a pipe open would hang the test instead of failing it."""
    log = out.parent / "collect.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [COMMAND, "collect", *args, "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=fh,
            env=ENV,
            start_new_session=True,
        )
    proc.log = log  # type: ignore[attr-defined]
    return proc


def one_error_line(res: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in res.stderr, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


def tmp_files(root: Path) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.name.endswith(".tmp")] if root.exists() else []


def dataset_bytes(root: Path) -> dict[str, bytes]:
    """Every task file's bytes, and meta.json without what may differ between two runs of one collection."""
    files = {p.name: p.read_bytes() for p in root.glob("*.npz")}
    meta = json.loads((root / "meta.json").read_text())
    files["meta.json"] = json.dumps(
        {k: v for k, v in meta.items() if k not in {"seconds", "command", "workers"}}, sort_keys=True
    ).encode()
    return files


# ------------------------------------------------------------ processes
def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, pgid) of a process, None if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1]), int(fields[2])


def processes_of(root: int) -> set[int]:
    """Every live process in ``root``'s process group (its session's, here) or descending from it."""
    live = {
        pid: st
        for pid in (int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit())
        if (st := _stat(pid)) is not None and st[0] != "Z"
    }
    found = {pid for pid, (_, _, pgid) in live.items() if pgid == root}
    frontier = {root}
    while frontier:
        frontier = {pid for pid, (_, ppid, _) in live.items() if ppid in frontier} - found
        found |= frontier
    return found - {root}


def alive_after(pids: set[int], timeout: float) -> set[int]:
    deadline = time.monotonic() + timeout
    while (alive := {p for p in pids if (st := _stat(p)) is not None and st[0] != "Z"}) and time.monotonic() < deadline:
        time.sleep(0.1)
    return alive


def wait_for_a_task(out: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not list(out.glob("*.npz")):
        assert proc.poll() is None, proc.log.read_text()[-2000:]
        assert time.monotonic() < deadline, f"no task written in {out} after {timeout} s"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    pytest.importorskip("metaworld")
    out = tmp_path_factory.mktemp("uninterrupted") / "demos"
    res = collect(out, *SLOW, "--workers", "2")
    assert res.returncode == 0, res.stderr
    return dataset_bytes(out)


def interrupt_then_resume(tmp_path: Path, send, expected_code: int) -> tuple[float, dict[str, bytes]]:
    out = tmp_path / "demos"
    proc = start(out, *SLOW, "--workers", "2")
    members: set[int] = set()
    try:
        wait_for_a_task(out, proc)
        members = processes_of(proc.pid)
        assert len(members) >= 2, "expected the two workers to be running"
        t0 = time.monotonic()
        send(proc)
        proc.wait(timeout=EXIT_DEADLINE_S)
        elapsed = time.monotonic() - t0
        left = alive_after(members | processes_of(proc.pid), timeout=5)
        err = proc.log.read_text()
    finally:
        for pid in members | processes_of(proc.pid):  # never leave an orphan on the machine, pass or fail
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == expected_code, err[-3000:]
    assert left == set(), f"processes of the collection outlived it: {sorted(left)}"
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert "of 4 tasks kept" in last and "resume with: probeflow-eval collect" in last, err
    assert not (out / "meta.json").exists(), "an interrupted collection must not look complete"
    assert tmp_files(out) == []
    kept = {p.name: p.read_bytes() for p in out.glob("*.npz")}
    assert 1 <= len(kept) < 4
    res = collect(out, *SLOW, "--workers", "2")
    assert res.returncode == 0, res.stderr
    resumed = dataset_bytes(out)
    assert all(resumed[name] == data for name, data in kept.items())
    return elapsed, resumed


@pytest.mark.slow
def test_sigterm_stops_a_two_worker_collection_with_no_worker_left_and_resuming_completes_it(tmp_path, uninterrupted):
    elapsed, resumed = interrupt_then_resume(tmp_path, lambda p: p.send_signal(signal.SIGTERM), 143)
    assert resumed == uninterrupted
    assert elapsed < EXIT_DEADLINE_S


@pytest.mark.slow
def test_ctrl_c_to_the_group_stops_a_two_worker_collection_at_once_and_resuming_completes_it(tmp_path, uninterrupted):
    elapsed, resumed = interrupt_then_resume(tmp_path, lambda p: os.killpg(p.pid, signal.SIGINT), 130)
    assert resumed == uninterrupted
    assert elapsed < EXIT_DEADLINE_S


# ------------------------------------------------------------ what is already in --out
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    pytest.importorskip("metaworld")
    out = tmp_path_factory.mktemp("tiny") / "demos"
    res = collect(out, *TINY)
    assert res.returncode == 0, res.stderr
    return out


def copy_of(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


@pytest.mark.slow
def test_a_complete_dataset_is_refused_before_any_work_unless_overwrite(tmp_path, tiny):
    out = copy_of(tiny, tmp_path / "demos")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = collect(out, *TINY[:2], "--episodes", "3", *TINY[4:])
    assert res.returncode == 2
    assert "already holds meta.json; pass --overwrite" in one_error_line(res)
    assert "expert success" not in res.stdout, "refused after the work, not before"  # no episode was rolled out
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    res = collect(out, *TINY[:2], "--episodes", "3", *TINY[4:], "--overwrite")
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "meta.json").read_text())["episodes_per_task"] == 3


@pytest.mark.slow
def test_an_unfinished_dataset_resumes_keeping_its_tasks_and_a_stray_tmp_is_swept(tmp_path, tiny):
    out = copy_of(tiny, tmp_path / "demos")
    (out / "meta.json").unlink()  # as a collection stopped after writing both tasks
    (out / "push-v3.npz").unlink()
    (out / ".push-v3.npz.0badc0de.tmp").write_bytes(b"half")  # a killed writer's
    kept = (out / "reach-v3.npz").stat()
    res = collect(out, *TINY)
    assert res.returncode == 0, res.stderr
    assert (out / "reach-v3.npz").stat().st_mtime_ns == kept.st_mtime_ns, "a complete task was collected again"
    assert dataset_bytes(out) == dataset_bytes(tiny)
    assert tmp_files(out) == []


@pytest.mark.slow
def test_an_unfinished_dataset_of_another_config_is_refused_unless_overwrite(tmp_path, tiny):
    out = copy_of(tiny, tmp_path / "demos")
    (out / "meta.json").unlink()
    res = collect(out, *TINY[:2], "--episodes", "3", *TINY[4:])
    assert res.returncode == 2
    line = one_error_line(res)
    assert "another collect config" in line and "episodes" in line and "--overwrite" in line
    res = collect(out, *TINY[:2], "--episodes", "3", *TINY[4:], "--overwrite")
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "meta.json").read_text())["episodes_per_task"] == 3


# ------------------------------------------------------------ outputs that cannot be written
@contextlib.contextmanager
def tmpfs(where: Path, options: str):
    """A small tmpfs mounted at ``where`` (root only; the test is skipped where mounting fails)."""
    where.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


def bad_out(kind: str, tmp_path: Path, stack: contextlib.ExitStack) -> Path:
    (tmp_path / "file").write_text("not a directory")
    if kind == "a file":
        return tmp_path / "file"
    if kind == "under a file":
        return tmp_path / "file" / "demos"
    if kind == "a link":
        (tmp_path / "real").mkdir()
        (tmp_path / "link").symlink_to(tmp_path / "real")
        return tmp_path / "link"
    if kind == "under a dangling link":
        (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
        return tmp_path / "dangling" / "demos"
    if kind == "a damaged collect.json":
        (tmp_path / "demos").mkdir()
        (tmp_path / "demos" / "collect.json").write_text('{"format": "probeflow-collect/1", "done": [')
        return tmp_path / "demos"
    return stack.enter_context(tmpfs(tmp_path / "ro", "ro,size=64k")) / "demos"  # read-only, even for root


@pytest.mark.parametrize(
    "kind", ["a file", "under a file", "a link", "under a dangling link", "read-only", "a damaged collect.json"]
)
def test_an_out_that_cannot_be_written_is_one_line_and_exit_2_before_any_work(tmp_path, kind):
    with contextlib.ExitStack() as stack:
        out = bad_out(kind, tmp_path, stack)
        res = collect(out, *TINY, timeout=60)
        assert res.returncode == 2, res.stderr
        one_error_line(res)
        assert tmp_files(tmp_path) == []
        assert not (tmp_path / "real" / "meta.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_full_disk_is_one_line_and_leaves_no_tmp(tmp_path, workers):
    pytest.importorskip("metaworld")
    with tmpfs(tmp_path / "small", "size=200k") as disk:
        with contextlib.suppress(OSError), open(disk / "filler", "wb", buffering=0) as fh:
            while True:
                fh.write(b"\0" * 4096)
        os.truncate(disk / "filler", (disk / "filler").stat().st_size - 8192)  # room for collect.json only
        res = collect(disk / "demos", *TINY, "--workers", workers)
        assert res.returncode == 1, res.stderr
        assert "No space left on device" in one_error_line(res)
        assert tmp_files(disk) == []
        assert not (disk / "demos" / "meta.json").exists()
