"""What `report markdown`, `report experts`, `export` and `train` write, and what they refuse to write.

Every input is read and checked before the first byte goes out; an output that is a link, an input of the same
command, or already there (without --overwrite) is refused before any work; a file system that cannot take the
output (read-only, full, a file in the way) is one `error:` line, never a traceback, and leaves no temporary file.
The checkpoint and the dataset are toys trained here in seconds, so none of this needs a simulator.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.demos.data import TaskDemos, write_meta, write_task_demos
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.solvers import make_solver

EULER, PROBEFLOW = "euler:n=2", make_solver("probeflow").spec
TRAIN = [
    "--steps",
    "5",
    "--batch-size",
    "8",
    "--width",
    "16",
    "--blocks",
    "1",
    "--horizon",
    "4",
    "--n-action-steps",
    "2",
    "--no-progress",
]


# ---------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two tasks of random 3-D states and 1-D actions: enough for `train` and `report experts`."""
    root = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    for task in ("push-v3", "reach-v3"):
        n, length = 4, 10
        write_task_demos(
            root,
            TaskDemos(
                task=task,
                state=rng.normal(size=(n * length, 3)).astype(np.float32),
                action=rng.normal(size=(n * length, 1)).astype(np.float32),
                episode_ends=np.arange(1, n + 1, dtype=np.int64) * length,
                success=np.array([True] * n),
                mode=np.zeros(n, dtype=np.int64),
                seed=np.arange(n, dtype=np.int64),
            ),
        )
    write_meta(root, {"suite": "toy", "tasks": ["push-v3", "reach-v3"], "state_dim": 3, "action_dim": 1})
    return root


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "toy"
    res = CliRunner().invoke(app, ["train", "--data", str(dataset), "--out", str(out), *TRAIN])
    assert res.exit_code == 0, res.output
    return out


def _record(solver: str, seed: int, episode: int, success: bool) -> dict:
    probed = solver == PROBEFLOW
    return EpisodeRecord(
        suite="metaworld_mt50",
        task="reach-v3",
        seed=seed,
        episode=episode,
        solver=solver,
        success=success,
        env_steps=9,
        chunks=2,
        nfe=2.0,
        steps=2.0,
        calls=2.0,
        similarity=0.99 if probed else float("nan"),
        encoder_ms=1.0,
        solver_ms=1.0,
        total_ms=2.0,
        env_ms=0.1,
        wall_s=0.1,
        chunk_nfe=(2, 2),
        chunk_steps=(2, 2),
        chunk_calls=(2, 2),
        chunk_similarity=(0.99, 0.98) if probed else (),
    ).to_json()


@pytest.fixture
def run(tmp_path) -> Path:
    """A finished run directory of two solvers (one with a probe, so the report draws three figures)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "manifest.json").write_text(
        json.dumps(
            {
                "config": {"suite": "metaworld_mt50", "policy": "p", "solvers": [EULER, "probeflow"]},
                "command": "probeflow-eval run",
                "versions": {},
                "hardware": {},
                "torch_threads": 1,
            }
        )
    )
    lines = [
        _record(s, seed, e, success=(seed + e) % 2 == 0) for s in (EULER, PROBEFLOW) for seed in (0, 1) for e in (0, 1)
    ]
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    (run / "summary.json").write_text("{}\n")
    return run


@pytest.fixture
def fidelity(tmp_path) -> Path:
    rows = [{"spec": s, "label": s, "error_mean": e, "error_p95": 2 * e} for s, e in ((EULER, 0.1), (PROBEFLOW, 0.05))]
    path = tmp_path / "fidelity.json"
    path.write_text(json.dumps({"reference": "euler:n=200", "chunks": 8, "rows": rows}))
    return path


@pytest.fixture
def no_work(monkeypatch):
    forbid_work(monkeypatch)


def forbid_work(monkeypatch) -> None:
    """The costly work of each command fails the test: a refusal must come before drawing a figure, loading the
    checkpoint to export, or training."""
    import matplotlib.figure

    import probeflow_eval.demos.train as train_module
    import probeflow_eval.policies.checkpoint as checkpoint_module

    def work(*args, **kwargs):
        raise AssertionError("the command started its work before refusing its output")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", work)
    monkeypatch.setattr(checkpoint_module, "load_checkpoint", work)
    monkeypatch.setattr(train_module, "_fit", work)


# ---------------------------------------------------------------- helpers
def invoke(*args) -> object:
    return CliRunner().invoke(app, [str(a) for a in args])


def refused(res, code: int = 2, *words: str) -> None:
    """Exit ``code`` with exactly one `error:` line on stderr (naming ``words``) and no traceback."""
    assert res.exit_code == code, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output and all(w in lines[0] for w in words), lines[0]


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` (hidden temporary ones too), by relative path."""
    return {p.relative_to(directory).as_posix(): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def leftovers(directory: Path) -> list[Path]:
    """Temporary files (``_io`` names them ``.<name>.<random>.tmp``; the old writers ``<name>.tmp``)."""
    return [p for p in directory.rglob("*") if ".tmp" in p.name]


@contextlib.contextmanager
def mounted(directory: Path, options: str):
    """A tmpfs at ``directory`` (root only: chmod does not stop root, a read-only or full file system does)."""
    directory.mkdir(parents=True, exist_ok=True)
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(directory)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    try:
        yield directory
    finally:
        subprocess.run(["umount", str(directory)], check=False)


def report(run, out, *extra) -> list[str]:
    return ["report", "markdown", run, "--out", out, *extra]


def export(checkpoint, out, *extra) -> list[str]:
    return ["export", "--policy", checkpoint, "--out", out, *extra]


# ---------------------------------------------------------------- 1. every input checked before any output
@pytest.mark.parametrize(
    "content",
    [
        None,
        "not json",
        "[]",
        '{"reference": "euler:n=200", "chunks": 8}',
        '{"reference": "euler:n=200", "chunks": 8, "rows": [{"spec": "euler:n=2", "error_mean": 0.1}]}',
        '{"reference": "euler:n=200", "chunks": 8, "rows": [{"spec": "rk4", "error_mean": "x", "error_p95": 1}]}',
        '{"reference": "euler:n=200", "rows": [{"spec": "euler:n=2", "error_mean": 0.1, "error_p95": 0.2}]}',
    ],
    ids=["missing", "not-json", "not-object", "no-rows", "row-without-p95", "unused-row-not-a-number", "no-chunks"],
)
def test_report_with_a_bad_fidelity_file_writes_nothing(run, tmp_path, content):
    bad = tmp_path / "bad.json"
    if content is not None:
        bad.write_text(content)
    out = tmp_path / "out"
    refused(invoke(*report(run, out / "r.md", "--fidelity", bad)), 2, "--fidelity")
    assert not out.exists() and not list(tmp_path.glob("**/*.png")) and not list(tmp_path.glob("**/r.md"))


# ---------------------------------------------------------------- 2. no output clobbers an input or an older output
def test_report_refuses_an_existing_report_or_figure_unless_overwrite(run, fidelity, tmp_path, monkeypatch):
    out = tmp_path / "r.md"
    out.write_text("an older report\n")
    with monkeypatch.context() as patched:
        forbid_work(patched)
        refused(invoke(*report(run, out)), 2, "--overwrite")
        assert out.read_text() == "an older report\n" and not list(tmp_path.glob("*.png"))
        out.unlink()
        (tmp_path / "r_pareto.png").write_bytes(b"an older figure")
        refused(invoke(*report(run, out)), 2, "r_pareto.png")
        assert not out.exists() and (tmp_path / "r_pareto.png").read_bytes() == b"an older figure"
    res = invoke(*report(run, out, "--overwrite", "--fidelity", fidelity))  # a good --fidelity file is taken
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert text.startswith("# probeflow-eval report") and "## Offline chunk error against closed-loop" in text
    assert (tmp_path / "r_pareto.png").read_bytes().startswith(b"\x89PNG") and not leftovers(tmp_path)


@pytest.mark.parametrize(
    "target", ["run/manifest.json", "run/episodes.jsonl", "run/summary.json", "run/new.md", "fidelity.json", "run"]
)
def test_report_never_writes_over_or_into_its_inputs(run, fidelity, tmp_path, target, no_work):
    before = snapshot(tmp_path)
    refused(invoke(*report(run, tmp_path / target, "--fidelity", fidelity, "--overwrite")), 2)
    assert snapshot(tmp_path) == before


def test_experts_refuses_an_existing_file_unless_overwrite_and_never_its_input(dataset, tmp_path):
    out = tmp_path / "experts.md"
    out.write_text("older\n")
    refused(invoke("report", "experts", dataset, "--out", out), 2, "--overwrite")
    assert out.read_text() == "older\n"
    res = invoke("report", "experts", dataset, "--out", out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert out.read_text().startswith("# Expert success") and "reach-v3" in out.read_text()
    before = snapshot(dataset)
    for target in (dataset / "meta.json", dataset / "reach-v3.npz", dataset / "experts.md"):
        refused(invoke("report", "experts", dataset, "--out", target, "--overwrite"), 2)
    assert snapshot(dataset) == before


def test_export_refuses_an_existing_checkpoint_unless_overwrite(checkpoint, tmp_path):
    out = tmp_path / "exported"
    assert invoke(*export(checkpoint, out)).exit_code == 0
    first = snapshot(out)
    refused(invoke(*export(checkpoint, out, "--dtype", "float32")), 2, "--overwrite")
    assert snapshot(out) == first
    res = invoke(*export(checkpoint, out, "--dtype", "float32", "--overwrite"))
    assert res.exit_code == 0, res.output
    assert snapshot(out)["model.safetensors"] != first["model.safetensors"] and not leftovers(out)


def test_export_onto_its_own_source_is_refused_even_with_overwrite(checkpoint, tmp_path, no_work):
    before = snapshot(checkpoint)
    alias = tmp_path / "alias"
    alias.symlink_to(checkpoint)  # another spelling of the same directory is refused too
    for out in (checkpoint, checkpoint / ".." / checkpoint.name):
        refused(invoke(*export(checkpoint, out, "--overwrite")), 2, "source")
    refused(invoke(*export(alias, checkpoint, "--overwrite")), 2, "source")
    assert snapshot(checkpoint) == before


def test_train_refuses_an_existing_checkpoint_or_its_own_data_before_training(dataset, checkpoint, tmp_path, no_work):
    before, data = snapshot(checkpoint), snapshot(dataset)
    refused(invoke("train", "--data", dataset, "--out", checkpoint, *TRAIN), 2, "--overwrite")
    refused(invoke("train", "--data", dataset, "--out", dataset, *TRAIN), 2)
    assert snapshot(checkpoint) == before and snapshot(dataset) == data


# ---------------------------------------------------------------- links are never written through
@pytest.mark.parametrize("command", ["report", "experts", "export", "train"])
def test_a_symlinked_output_is_refused_and_its_target_unchanged(run, dataset, checkpoint, tmp_path, command, no_work):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("precious\n")
    link = tmp_path / "link"
    if command in ("report", "experts"):
        link.symlink_to(victim / "keep.txt")
        args = (
            report(run, link, "--overwrite")
            if command == "report"
            else ["report", "experts", dataset, "--out", link, "--overwrite"]
        )
    else:  # a checkpoint directory whose config.json is a link to someone else's file
        link.mkdir()
        (link / "config.json").symlink_to(victim / "keep.txt")
        args = (
            export(checkpoint, link, "--overwrite")
            if command == "export"
            else ["train", "--data", dataset, "--out", link, "--overwrite", *TRAIN]
        )
    refused(invoke(*args), 2, "symbolic link")
    assert snapshot(victim) == {"keep.txt": b"precious\n"} and not leftovers(tmp_path)
    assert not list(tmp_path.glob("*.png")) and not (link.is_dir() and (link / "model.safetensors").exists())


def test_a_symlinked_checkpoint_directory_is_refused(checkpoint, tmp_path, no_work):
    victim = tmp_path / "victim"
    victim.mkdir()
    (tmp_path / "link").symlink_to(victim)
    refused(invoke(*export(checkpoint, tmp_path / "link")), 2, "symbolic link")
    assert not list(victim.iterdir())


# ---------------------------------------------------------------- file systems that cannot take the output
def _every_command(run, dataset, checkpoint, out_dir: Path) -> dict[str, list]:
    return {
        "report": report(run, out_dir / "r.md"),
        "experts": ["report", "experts", dataset, "--out", out_dir / "experts.md"],
        "export": export(checkpoint, out_dir / "ckpt"),
        "train": ["train", "--data", dataset, "--out", out_dir / "ckpt", *TRAIN],
    }


@pytest.mark.parametrize("command", ["report", "experts", "export", "train"])
def test_a_read_only_output_is_refused_before_the_work(run, dataset, checkpoint, tmp_path, command, no_work):
    with mounted(tmp_path / "ro", "size=1m,ro") as ro:
        for out_dir in (ro, ro / "missing" / "parent"):
            args = _every_command(run, dataset, checkpoint, out_dir)[command]
            refused(invoke(*args), 2, "read-only")
            assert not list(ro.iterdir())


@pytest.mark.parametrize("command", ["report", "experts", "export", "train"])
def test_a_file_in_the_way_is_refused_before_the_work_and_a_missing_parent_is_made(
    run, dataset, checkpoint, tmp_path, command, monkeypatch
):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a directory\n")
    before = snapshot(tmp_path)
    with monkeypatch.context() as patched:
        forbid_work(patched)
        for out_dir in (blocker, blocker / "deeper"):
            refused(invoke(*_every_command(run, dataset, checkpoint, out_dir)[command]), 2, "blocker")
            assert snapshot(tmp_path) == before
    res = invoke(*_every_command(run, dataset, checkpoint, tmp_path / "new" / "deeper")[command])
    assert res.exit_code == 0, res.output
    assert list((tmp_path / "new" / "deeper").iterdir()) and not leftovers(tmp_path)


def test_report_onto_a_directory_is_refused_before_any_figure(run, tmp_path, no_work):
    (tmp_path / "r.md").mkdir()
    refused(invoke(*report(run, tmp_path / "r.md", "--overwrite")), 2, "directory")
    assert not list(tmp_path.glob("*.png"))


#: Free bytes left on the full disk: none, or room for the first file only (the sizes of this module's toy
#: outputs: report figures ~32, 30, 24 KB; exported float16 weights ~13 KB; trained float32 weights ~23 KB),
#: so the write fails half-way, where a file-by-file writer would leave the first file behind.
ROOM = {"report": 40_960, "export": 16_384, "train": 24_576}


@pytest.mark.parametrize("half", [False, True], ids=["nothing-fits", "first-file-fits"])
@pytest.mark.parametrize("command", ["report", "export", "train"])
def test_a_full_disk_is_one_line_exit_1_no_temporary_file_and_older_files_kept(
    run, dataset, checkpoint, tmp_path, command, half
):
    with mounted(tmp_path / "full", "size=128k") as full:
        (full / "older.txt").write_text("kept\n")
        stat = os.statvfs(full)
        filler = stat.f_bavail * stat.f_frsize - (ROOM[command] if half else 0)
        (full / "filler").write_bytes(b"\0" * filler)
        res = invoke(*_every_command(run, dataset, checkpoint, full)[command])
        refused(res, 1, "No space left on device")
        assert (full / "older.txt").read_text() == "kept\n" and not leftovers(full)
        assert sorted(p.name for p in full.rglob("*") if p.is_file()) == ["filler", "older.txt"]


# ---------------------------------------------------------------- episode videos (written by `run --videos`)
def test_a_video_never_goes_through_a_link_and_a_full_disk_leaves_no_temporary_file(tmp_path):
    from probeflow_eval.core._io import OutputError
    from probeflow_eval.run.video import write_video

    frames = [np.full((32, 32, 3), i * 40, np.uint8) for i in range(6)]
    victim, link = tmp_path / "victim.txt", tmp_path / "episode.gif"
    victim.write_text("precious\n")
    link.symlink_to(victim)
    with pytest.raises(OutputError, match="symbolic link"):
        write_video(link, frames)
    assert victim.read_text() == "precious\n" and link.is_symlink()
    with mounted(tmp_path / "full", "size=64k") as full:
        stat = os.statvfs(full)
        (full / "filler").write_bytes(b"\0" * (stat.f_bavail * stat.f_frsize))
        with pytest.raises(OSError, match="No space left"):
            write_video(full / "videos" / "episode.gif", frames)
        assert not leftovers(full) and not list(full.rglob("*.gif"))
    assert write_video(tmp_path / "new" / "episode.gif", frames).read_bytes().startswith(b"GIF89a")
