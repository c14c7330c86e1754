"""fidelity and calibrate on damaged or hostile inputs: every bad chunk file is named in one line (exit 2),
outputs never replace the run they read, and cheap checks refuse a bad request before any replay."""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from probeflow_eval.cli import app

pytestmark = pytest.mark.sim

FAST = ["--reference", "euler:n=4"]  # a cheap reference: these tests are about inputs, not accuracy


@pytest.fixture(scope="module")
def recorded_run(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("integrity") / "run"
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
            "16",
            "--record-chunks",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture
def run(recorded_run, tmp_path):
    """A private copy of the recorded run, free to damage."""
    return shutil.copytree(recorded_run, tmp_path / "run")


def chunk_files(run):
    return sorted((run / "chunks").rglob("*.safetensors"))


def snapshot(run):
    return {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def refused(res, *needles):
    """Exit 2 with one 'error:' line on stderr holding every needle, and no traceback."""
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    assert "Traceback" not in res.output and isinstance(res.exception, SystemExit)  # not a crash
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


COMMANDS = {
    "fidelity": ["fidelity", "--solver", "euler:n=1", *FAST],
    "calibrate": ["calibrate", "--family", "euler", "--tolerance", "0.5", *FAST],
}


def _rewrite(path, change):
    """Save ``path`` again with its tensors changed by ``change`` (its metadata kept)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
    tensors = load_file(str(path))
    change(tensors)
    save_file(tensors, str(path), metadata=meta)


def _set(name, make):
    return lambda path: _rewrite(path, lambda t: t.__setitem__(name, make(t[name])))


def _nan(x0):
    x0 = x0.clone()
    x0[0, 0, 0] = float("nan")
    return x0


# kind -> (damage the last chunk file, what the error line must say)
DAMAGE = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:-7]), "unreadable"),
    "empty": (lambda p: p.write_bytes(b""), "unreadable"),
    "random": (lambda p: p.write_bytes(os.urandom(4096)), "unreadable"),
    "wrong_shape": (_set("x0", lambda x: x[:-1]), "the record's count"),
    "wrong_horizon": (_set("x0", lambda x: x[:, :-1].contiguous()), "per-chunk shapes"),
    "nan": (_set("x0", _nan), "NaN"),
    "int64": (_set("x0", lambda x: x.to(torch.int64)), "floating dtype"),
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("kind", list(DAMAGE))
def test_a_bad_chunk_file_is_named_in_one_line(run, command, kind):
    damage, says = DAMAGE[kind]
    bad = chunk_files(run)[-1]
    damage(bad)
    line = refused(invoke(COMMANDS[command][0], run, *COMMANDS[command][1:]), says)
    assert bad.name in line and "expected" in line


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_chunk_file_holding_another_records_chunks_is_named(run, command):
    first, last = chunk_files(run)[0], chunk_files(run)[-1]
    shutil.copyfile(first, last)  # right format, wrong episode: replaying it would pair chunks with another record
    line = refused(invoke(COMMANDS[command][0], run, *COMMANDS[command][1:]), "the key of its record")
    assert str(last) in line


def test_a_chunk_file_without_its_format_tag_is_named(run):
    bad = chunk_files(run)[-1]
    tensors = load_file(str(bad))
    save_file(tensors, str(bad), metadata={"key": "[]"})
    refused(invoke("fidelity", run, *COMMANDS["fidelity"][1:]), str(bad), "probeflow-chunks/1")


def test_missing_chunk_files_are_counted_and_the_first_named(run):
    gone = chunk_files(run)[-1]
    gone.unlink()
    res = invoke("fidelity", run, "--solver", "euler:n=1", *FAST, "--max-chunks", "4")
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "1 of 4 episode records have no chunk file" in warnings[0], res.stderr
    assert str(gone) in warnings[0]


# ------------------------------------------------------------------ outputs never clobber inputs
@pytest.mark.parametrize("name,replaced", [("manifest.md", "manifest.json"), ("summary.md", "summary.json")])
def test_out_beside_the_run_never_replaces_its_files(run, name, replaced):
    before = snapshot(run)
    line = refused(invoke("fidelity", run, *COMMANDS["fidelity"][1:], "--out", run / name), "would replace")
    assert replaced in line
    assert snapshot(run) == before


def test_out_must_be_markdown(run, tmp_path):
    refused(invoke("fidelity", run, *COMMANDS["fidelity"][1:], "--out", tmp_path / "f.json"), ".md")
    assert not (tmp_path / "f.json").exists()


def test_an_existing_out_needs_overwrite(run, tmp_path):
    out = tmp_path / "f.md"
    out.write_text("keep me")
    refused(invoke("fidelity", run, *COMMANDS["fidelity"][1:], "--max-chunks", "4", "--out", out), "--overwrite")
    assert out.read_text() == "keep me" and not out.with_suffix(".json").exists()
    res = invoke("fidelity", run, *COMMANDS["fidelity"][1:], "--max-chunks", "4", "--out", out, "--overwrite")
    assert res.exit_code == 0, res.output
    assert out.read_text().startswith("# Offline fidelity") and "--max-chunks 4" in out.read_text()
    assert json.loads(out.with_suffix(".json").read_text())["chunks"] == 4


def test_write_chunks_goes_through_the_safe_writer(tmp_path):
    from probeflow_eval.core._io import OutputError
    from probeflow_eval.results.records import EpisodeRecord
    from probeflow_eval.run.chunks import chunk_file, read_chunks, write_chunks

    inputs = [{"obs": {"state": torch.zeros(1, 3)}, "x0": torch.zeros(1, 2, 2)}]
    linked = ("s", "t", 0, 1, "euler:n=2")
    path = chunk_file(tmp_path, linked)
    path.parent.mkdir(parents=True)
    victim = tmp_path / "victim"
    victim.write_text("untouched")
    path.symlink_to(victim)  # a link planted where a chunk file goes is refused, not silently replaced
    with pytest.raises(OutputError, match="symbolic link"):
        write_chunks(tmp_path, linked, inputs)
    assert path.is_symlink() and victim.read_text() == "untouched"
    write_chunks(tmp_path, ("s", "t", 0, 0, "euler:n=2"), inputs)
    rec = EpisodeRecord(
        suite="s",
        task="t",
        seed=0,
        episode=0,
        solver="euler:n=2",
        success=True,
        env_steps=1,
        chunks=1,
        **dict.fromkeys(
            ["nfe", "steps", "calls", "similarity", "encoder_ms", "solver_ms", "total_ms", "env_ms", "wall_s"], 1.0
        ),
    )
    assert len(read_chunks(tmp_path, [rec])) == 1  # what it wrote reads back
    assert not list(path.parent.glob("*.tmp"))


# ------------------------------------------------------------------ cheap checks come before any replay
@pytest.fixture
def no_replay(monkeypatch):
    """Any chunk file opened or policy loaded fails the test: a refusal must come before both."""
    import safetensors
    import safetensors.torch

    import probeflow_eval.policies

    def forbidden(*args, **kwargs):
        raise AssertionError("the replay started before the request was checked")

    monkeypatch.setattr(safetensors, "safe_open", forbidden)
    monkeypatch.setattr(safetensors.torch, "load_file", forbidden)
    monkeypatch.setattr(probeflow_eval.policies, "load_policy", forbidden)


@pytest.mark.parametrize(
    "args,says",
    [
        (["--family", "bogus", "--tolerance", "0.1"], "unknown calibration family 'bogus'"),
        (["--family", "probeflow", "--base", "bogus", "--tolerance", "0.1"], "bogus"),
        (["--family", "probeflow", "--base", "euler:n=3", "--tolerance", "0.1"], "--base must be a probeflow spec"),
        (["--family", "probeflow", "--base", "probeflow:epsilon=0.1", "--tolerance", "0.1"], "must not set epsilon"),
        (["--family", "probeflow", "--base", "probeflow:n_max=zero", "--tolerance", "0.1"], "n_max"),
        (["--family", "euler", "--base", "probeflow", "--tolerance", "0.1"], "--base applies to the probeflow family"),
        (["--family", "euler", "--tolerance", "0.1", "--reference", "nope"], "nope"),
        (
            ["--family", "euler", "--tolerance", "0.1", "--fit-seeds", "0,0"],
            "--fit-seeds names seed(s) 0 more than once",
        ),
        (["--family", "euler", "--tolerance", "0.1", "--test-seeds", "7"], "no recorded chunks for seed(s) 7"),
    ],
)
def test_calibrate_refuses_a_bad_request_before_the_replay(run, no_replay, args, says):
    before = snapshot(run)
    refused(invoke("calibrate", run, *args), says)
    assert snapshot(run) == before


@pytest.mark.parametrize(
    "args,says",
    [
        (["--max-chunks", "0"], "--max-chunks must be >= 1, got 0"),
        (["--solver", "euler:n=10", "--solver", "euler: n = 010"], "are the same solver (euler:n=10)"),
        (
            ["--solver", "probeflow", "--solver", "probeflow:epsilon=8e-3"],
            "are the same solver (probeflow:epsilon=0.008",
        ),
        (["--seeds", "1,1"], "--seeds names seed(s) 1 more than once"),
        (["--seeds", "0,7"], "no recorded chunks for seed(s) 7; "),
        (["--reference", "nope"], "nope"),
        (["--recorded-under", "euler:n=3"], "recorded chunks under: euler:n=2"),
    ],
)
def test_fidelity_refuses_a_bad_request_before_the_replay(run, tmp_path, no_replay, args, says):
    line = refused(invoke("fidelity", run, *args, "--out", tmp_path / "f.md"), says)
    if "seed(s) 7" in says:
        assert "has chunks for seeds 0, 1" in line
    assert not list(tmp_path.glob("f.*"))


def test_replays_feed_the_policy_the_runs_suite(run, monkeypatch):
    """A LeRobot policy maps the suite's observations onto its inputs, so it cannot load without the suite."""
    import probeflow_eval.policies

    seen = {}

    def load(spec, *args, suite=None, **kwargs):
        seen["suite"] = suite
        raise ValueError("stopped after the load")

    monkeypatch.setattr(probeflow_eval.policies, "load_policy", load)
    for command in COMMANDS.values():
        refused(invoke(command[0], run, *command[1:]), "stopped after the load")
        assert seen.pop("suite") == "metaworld_mt50"
