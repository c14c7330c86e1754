"""No writer follows a link at any depth below the output the user named.

A run directory with ``chunks/<task>`` or ``videos`` a link, a recommendation with ``timing``, ``confirm`` or
``confirm/screened`` a link, an ``--out`` that is itself a link: each is refused (exit 2, one line naming the link
and its target) before anything is written, the link's target is left as it was, and what the output already
held is kept. The safe writers (``probeflow_eval.core._io``) are checked the same way, link by link and depth by
depth, without a simulator; the commands reuse one tiny run and one tiny recommendation made per module.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from test_outputs_integrity import invoke, refused

from probeflow_eval.cli import EXIT_UNDECIDED
from probeflow_eval.core import _io
from probeflow_eval.core._io import OutputError
from probeflow_eval.results.records import EpisodeRecord

TASK = "reach-v3"


# ---------------------------------------------------------------- helpers
def tree(directory: Path) -> dict[str, object]:
    """Everything under ``directory``, without following a link: files by content, links by target."""
    found: dict[str, object] = {}
    for base, dirs, files in os.walk(directory):
        for name in dirs + files:
            path = Path(base) / name
            key = path.relative_to(directory).as_posix()
            if path.is_symlink():
                found[key] = ("link", os.readlink(path))
            elif path.is_file():
                found[key] = path.read_bytes()
            else:
                found[key] = "dir"
    return found


def victim(tmp_path: Path) -> Path:
    """A directory of someone else's, holding one file a planted link could redirect a write into or over."""
    path = tmp_path / "victim"
    path.mkdir()
    (path / "keep.txt").write_text("precious\n")
    return path


def plant(root: Path, relative: str, kind: str, target: Path) -> Path:
    """``root / relative`` replaced by a link: to the directory ``target`` (``dir``), or to a file in it (``file``)."""
    link = root / relative
    if link.is_dir() and not link.is_symlink():
        shutil.rmtree(link)
    else:
        link.unlink(missing_ok=True)
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(target if kind == "dir" else target / "keep.txt")
    return link


def named(message: str, link: Path) -> None:
    """The refusal names the link and where it points."""
    assert f"{link} is a symbolic link (to {os.readlink(link)})" in message, message


# ---------------------------------------------------------------- the safe writers, without a simulator
#: each writer, writing ``path`` (made as needed) with ``root`` as its output
WRITERS = {
    "make_dir": lambda root, path: _io.make_dir(path, root=root),
    "write_bytes": lambda root, path: _io.write_bytes(path, b"new", root=root),
    "write_text": lambda root, path: _io.write_text(path, "new", root=root),
    "write_together": lambda root, path: _io.write_together({root / "top": b"t", path: b"new"}, root=root),
    "open_append": lambda root, path: os.close(_io.open_append(path, root=root)),
    "open_lock": lambda root, path: os.close(_io.open_lock(path, root=root)),
}
#: (where the link is, what it links to, what the writer writes): a directory link at depth 1 and 2 below the
#: root, and a link where the file (or, for make_dir, the directory) itself goes, at depth 1 and 2
LINKS = [("a", "dir", "a/b/f"), ("a/b", "dir", "a/b/f"), ("f", "file", "f"), ("a/f", "file", "a/f")]


@pytest.mark.parametrize(("relative", "kind", "written"), LINKS, ids=[f"{k}-link-{r}" for r, k, _ in LINKS])
@pytest.mark.parametrize("writer", list(WRITERS))
def test_the_safe_writers_refuse_a_link_at_any_depth_below_the_root(tmp_path, writer, relative, kind, written):
    root, target = tmp_path / "out", victim(tmp_path)
    (root / "a" / "b").mkdir(parents=True)
    (root / "a" / "older.txt").write_text("kept\n")
    link = plant(root, relative, kind, target)
    before = tree(root)
    with pytest.raises(OutputError) as refusal:
        WRITERS[writer](root, root / written)
    named(str(refusal.value), link)
    assert tree(target) == {"keep.txt": b"precious\n"}  # nothing made in it, nothing replaced
    assert tree(root) == before  # nothing else written either (write_together: not even its first file)


def test_a_dangling_link_below_the_root_is_refused_and_its_target_not_made(tmp_path):
    root = tmp_path / "out"
    root.mkdir()
    link = root / "a"
    link.symlink_to(tmp_path / "nowhere")
    writes = (lambda: _io.make_dir(root / "a" / "b", root=root), lambda: _io.write_text(link / "f", "x", root=root))
    for write in writes:
        with pytest.raises(OutputError) as refusal:
            write()
        named(str(refusal.value), link)
    with pytest.raises(OutputError):
        _io.check_dir(root / "a" / "b", root=root)
    assert not (tmp_path / "nowhere").exists()


def test_the_root_and_its_ancestors_are_the_users_and_what_is_below_is_made(tmp_path):
    """A link above the output (the user's own path) is taken as it is; below it, the writers make what is missing."""
    (tmp_path / "real").mkdir()
    (tmp_path / "mine").symlink_to(tmp_path / "real")
    root = tmp_path / "mine" / "out"
    _io.make_dir(root / "chunks" / TASK, root=root)
    _io.write_text(root / "chunks" / TASK / "f", "x", root=root)
    assert (tmp_path / "real" / "out" / "chunks" / TASK / "f").read_text() == "x"
    _io.check_dir(root / "chunks" / TASK / "missing" / "deeper", root=root)  # nothing there yet: nothing to refuse


CHUNK_LINKS = [("chunks", "dir"), (f"chunks/{TASK}", "dir"), ("file", "file")]


@pytest.mark.parametrize(("relative", "kind"), CHUNK_LINKS, ids=[r for r, _ in CHUNK_LINKS])
def test_write_chunks_refuses_a_link_at_any_depth_of_the_run_directory(tmp_path, relative, kind):
    from probeflow_eval.run.chunks import chunk_file, write_chunks

    run, target = tmp_path / "run", victim(tmp_path)
    kept, key = ("metaworld_mt50", "push-v3", 0, 0, "euler:n=2"), ("metaworld_mt50", TASK, 0, 1, "euler:n=2")
    inputs = [{"obs": {"state": torch.zeros(1, 3)}, "x0": torch.zeros(1, 2, 2)}]
    write_chunks(run, kept, inputs)  # another task's chunk file, already written: it stays (unless chunks/ goes)
    if relative == "file":
        relative = chunk_file(run, key).relative_to(run).as_posix()
    link = plant(run, relative, kind, target)
    before = tree(run)
    with pytest.raises(OutputError) as refusal:
        write_chunks(run, key, inputs)
    named(str(refusal.value), link)
    assert tree(target) == {"keep.txt": b"precious\n"} and tree(run) == before


@pytest.mark.parametrize(("relative", "kind"), [("videos", "dir"), ("videos/e.gif", "file")], ids=["dir", "file"])
def test_write_video_refuses_a_link_in_the_run_directory(tmp_path, relative, kind):
    pytest.importorskip("PIL")
    from probeflow_eval.run.video import write_video

    run, target = tmp_path / "run", victim(tmp_path)
    frames = [np.full((8, 8, 3), 40 * i, np.uint8) for i in range(3)]
    write_video(run / "videos" / "older.gif", frames, root=run)
    link = plant(run, relative, kind, target)
    before = tree(run)
    with pytest.raises(OutputError) as refusal:
        write_video(run / "videos" / "e.gif", frames, root=run)
    named(str(refusal.value), link)
    assert tree(target) == {"keep.txt": b"precious\n"} and tree(run) == before


# ---------------------------------------------------------------- `run`: chunks/ and videos/ of a run directory
def run_args(checkpoint: Path, out: Path) -> list:
    return [
        "run",
        "--policy",
        checkpoint,
        "--tasks",
        TASK,
        "--solver",
        "euler:n=2",
        "--solver",
        "probeflow",
        "--episodes",
        "1",
        "--seeds",
        "0",
        "--max-steps",
        "20",
        "--record-chunks",
        "--videos",
        "1",
        "--out",
        out,
    ]


@pytest.fixture(scope="module")
def recorded(checkpoint, tmp_path_factory) -> Path:
    """A finished run of two solvers, one episode each, with their chunks and videos (made once per module)."""
    pytest.importorskip("av")
    out = tmp_path_factory.mktemp("links") / "run"
    res = invoke(*run_args(checkpoint, out))
    assert res.exit_code == 0, res.output
    assert len(list((out / "videos").iterdir())) == 2 and len(list((out / "chunks" / TASK).iterdir())) == 2
    return out


def resumable(recorded: Path, tmp_path: Path) -> tuple[Path, Path, Path]:
    """A copy of ``recorded`` with probeflow's episode undone (its record, video and chunk file): a rerun writes
    them again. Returns the run, and where the video and the chunk file go."""
    from probeflow_eval.run.chunks import chunk_file

    run = tmp_path / "run"
    shutil.copytree(recorded, run, symlinks=True)
    path = run / "episodes.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    undone = next(r for r in records if r["solver"].startswith("probeflow"))
    path.write_text("".join(json.dumps(r) + "\n" for r in records if r is not undone))
    gif, chunks = run / undone["video"], chunk_file(run, EpisodeRecord.from_json(undone).key())
    gif.unlink()
    chunks.unlink()
    return run, gif, chunks


RUN_LINKS = [("videos", "dir"), ("chunks", "dir"), (f"chunks/{TASK}", "dir"), ("video", "file"), ("chunk", "file")]


@pytest.mark.sim
@pytest.mark.parametrize(("relative", "kind"), RUN_LINKS, ids=[r for r, _ in RUN_LINKS])
def test_run_refuses_a_link_below_its_directory_and_keeps_what_it_holds(checkpoint, recorded, tmp_path, relative, kind):
    run, gif, chunks = resumable(recorded, tmp_path)
    target = victim(tmp_path)
    where = {"video": gif, "chunk": chunks}.get(relative, run / relative)
    link = plant(run, where.relative_to(run).as_posix(), kind, target)
    before = tree(run)
    res = invoke(*run_args(checkpoint, run))
    refused(res, 2, "symbolic link")
    named(res.stderr, link)
    assert tree(target) == {"keep.txt": b"precious\n"}  # before: the episode's GIF or chunk file landed in it
    assert tree(run) == before  # the other solver's record, video and chunks, and the manifest, as they were


# ---------------------------------------------------------------- `run`, `sweep`, `recommend`: --out itself a link
@pytest.mark.sim
@pytest.mark.parametrize("command", ["run", "sweep", "recommend"])
def test_an_output_directory_that_is_a_link_is_refused(checkpoint, tmp_path, command):
    target = victim(tmp_path)
    link = tmp_path / "out"
    link.symlink_to(target)
    common = ["--policy", checkpoint, "--tasks", TASK, "--episodes", "1", "--max-steps", "20", "--out", link]
    args = {
        "run": ["run", "--solver", "euler:n=2", *common],
        "sweep": ["sweep", "epsilon", "--values", "0.01", *common],
        "recommend": ["recommend", "--calibration-seeds", "10", "--confirm-seeds", "0", *common],
    }[command]
    res = invoke(*args)
    refused(res, 2, "symbolic link")
    named(res.stderr, link)
    assert tree(target) == {"keep.txt": b"precious\n"}


# ---------------------------------------------------------------- `recommend`: its stage directories
RECOMMEND = ["--tasks", TASK, "--episodes", "2", "--max-steps", "30", "--calibration-seeds", "10"]
RECOMMEND += ["--confirm-seeds", "0", "--max-candidates", "1", "--nfe-budget", "4"]


@pytest.fixture(scope="module")
def recommended(checkpoint, tmp_path_factory) -> Path:
    """A finished tiny recommendation, every stage on disk (made once per module)."""
    out = tmp_path_factory.mktemp("links") / "rec"
    res = invoke("recommend", "--policy", checkpoint, *RECOMMEND, "--out", out)
    # finished: an untrained policy on 2 episodes is no evidence, so the answer is "no spec" (exit 3)
    assert res.exit_code == EXIT_UNDECIDED and "no spec" in res.output.splitlines()[-1], res.output
    for stage in ("timing", "record", "confirm/reference", "confirm/screened"):
        assert (out / stage / "manifest.json").is_file(), stage
    return out


STAGE_LINKS = [
    ("timing", "dir"),
    ("record", "dir"),
    ("confirm", "dir"),
    ("confirm/screened", "dir"),
    ("confirm/screened/manifest.json", "file"),
]


@pytest.mark.sim
@pytest.mark.parametrize(("relative", "kind"), STAGE_LINKS, ids=[r for r, _ in STAGE_LINKS])
def test_recommend_refuses_a_link_at_a_stage_and_keeps_the_stages_done(
    checkpoint, recommended, tmp_path, relative, kind
):
    """The stage is undone and a link planted in its place; the rerun reads the stages before it back and stops at
    the link, with nothing written (no stage, no stages.json, no decision)."""
    out, target = tmp_path / "rec", victim(tmp_path)
    shutil.copytree(recommended, out, symlinks=True)
    if kind == "file":
        shutil.rmtree(out / Path(relative).parent)
    link = plant(out, relative, kind, target)
    before = tree(out)
    res = invoke("recommend", "--policy", checkpoint, *RECOMMEND, "--out", out)
    refused(res, 2, "symbolic link")
    named(res.stderr, link)
    assert tree(target) == {"keep.txt": b"precious\n"}  # before: a whole run directory was written into it
    after = tree(out)
    if kind == "file":  # refused as the stage's run directory opens, after its preflight: stages.json adds that time
        del before["stages.json"], after["stages.json"]
    assert after == before
