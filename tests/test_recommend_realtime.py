"""``recommend --latency MODEL --execution STRATEGY`` (issue 27): the reference, the search for E* and every
candidate are confirmed closed loop under the same real-time loop, the decision rule unchanged; the request stores
the setting (absent: the synchronous loop, so requests made before it resume), and the report says it.

The policy is the tiny ``checkpoint`` of tests/conftest.py on reach-v3; MetaWorld's control period is 12.5 ms, so
``fixed:ms=50`` is a delay of 4 control steps per chunk."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.recommend import Recommendation, RecommendConfig

pytestmark = pytest.mark.sim
REALTIME = ["--latency", "fixed:ms=50", "--execution", "hold"]


def args_of(checkpoint, out, *extra):
    args = ["recommend", "--policy", str(checkpoint), "--tasks", "reach-v3", "--episodes", "2", "--max-steps", "30"]
    return [*args, "--calibration-seeds", "10", "--confirm-seeds", "0", "--max-candidates", "1", *extra, "--out", out]


def invoke(args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def finished(checkpoint, tmp_path_factory):
    """A finished tiny recommendation under ``fixed:ms=50`` and ``hold`` (made once): (its directory, the output).
    Tiny runs are never evidence, so, as tests/test_recommend.py's ``tiny_is_evidence`` does, the rule's evidence
    checks are off while it is made; these tests are about where the delay goes."""
    out = tmp_path_factory.mktemp("rt") / "rec"
    with pytest.MonkeyPatch.context() as patch:
        no_evidence_checks(patch)
        res = invoke(args_of(checkpoint, out, *REALTIME))
    assert res.exit_code == 0, res.output
    return out, res.output


def no_evidence_checks(patch):
    import importlib

    from probeflow_eval.core.registry import Registry

    patch.setattr(importlib.import_module("probeflow_eval.recommend.decide"), "EVIDENCE_CHECKS", Registry("check"))


@pytest.fixture
def tiny_is_evidence(monkeypatch):
    no_evidence_checks(monkeypatch)


def manifest(d):
    return json.loads((d / "manifest.json").read_text())["config"]


def test_every_confirmation_runs_under_the_requests_delay_and_the_screens_chunks_do_not(
    checkpoint, finished, tiny_is_evidence
):
    out, output = finished
    confirm = sorted(p.parent for p in (out / "confirm").glob("*/manifest.json"))
    assert {p.name for p in confirm} >= {"reference", "euler_1"}  # the reference and the search's rungs at least
    for d in confirm:
        assert (manifest(d)["latency"], manifest(d)["execution"]) == ("fixed:ms=50", "hold"), d
        delays = {
            x for line in (d / "episodes.jsonl").read_text().splitlines() for x in json.loads(line)["chunk_delay"]
        }
        assert delays == {4}, d
    for stage in ("timing", "record"):  # recorded for the offline screen, which replays them undelayed
        assert "latency" not in manifest(out / stage) and "execution" not in manifest(out / stage)
    request = json.loads((out / "recommend.json").read_text())["config"]
    assert (request["latency"], request["execution"]) == ("fixed:ms=50", "hold") and "control_hz" not in request
    assert "--latency fixed:ms=50 --execution hold" in output.splitlines()[1]  # the resume line
    report = (out / "report.md").read_text()
    assert (
        "Real time: every closed-loop confirmation" in report and "`--latency fixed:ms=50 --execution hold`" in report
    )
    again = invoke(args_of(checkpoint, out, *REALTIME))  # the same request: it resumes (here, only reprints)
    assert again.exit_code == 0 and "[confirm" not in again.output
    sync = invoke(args_of(checkpoint, out))  # another request (the synchronous loop) in the same directory
    assert sync.exit_code == 2 and "latency" in sync.stderr and "execution" in sync.stderr


def tiny(checkpoint, **given):
    settings = dict(policy=str(checkpoint), tasks="reach-v3", episodes=2, max_steps=30, calibration_seeds="10")
    return RecommendConfig.resolve(**{**settings, "confirm_seeds": "0", **given})


def test_a_synchronous_request_is_stored_as_before_and_an_old_request_resumes_as_synchronous(checkpoint, tmp_path):
    from probeflow_eval.recommend.evidence import config_of

    out = tmp_path / "rec"
    Recommendation(tiny(checkpoint), out, progress=False, say=lambda _: None).open()
    stored = json.loads((out / "recommend.json").read_text())
    assert not {"latency", "execution", "control_hz"} & set(stored["config"])  # byte-for-byte a pre-real-time request
    old = config_of(stored)
    assert (old.latency, old.execution, old.control_hz) == ("none", "sync", None)
    stage = old.run_config(["euler:n=2"], (0,))
    assert (stage.latency, stage.execution, stage.realtime) == ("none", "sync", None)
    Recommendation(tiny(checkpoint), out, progress=False, say=lambda _: None).open()  # resumes: the same request
    rt = tiny(checkpoint, latency="fixed:ms=50", execution="async", control_hz=40)
    stage = rt.run_config(["euler:n=2"], (0,))
    assert (stage.latency, stage.execution, stage.control_hz) == ("fixed:ms=50", "async", 40.0)
    assert rt.run_config(["euler:n=2"], (10,), record_chunks=True).realtime is None
    assert "--latency fixed:ms=50 --execution async --control-hz 40" in rt.command("out")
    with pytest.raises(ValueError, match=r"other settings \(control_hz, execution, latency differ\)"):
        Recommendation(rt, out, progress=False, say=lambda _: None).open()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--execution", "rtc"], "--execution rtc needs a latency model"),
        (["--latency", "profile:nope"], "unknown latency profile 'nope'"),
        (["--latency", "fixed:ms=-1"], "must be a finite number of ms >= 0"),
        (["--latency", "fixed:ms=50", "--control-hz", "0"], "--control-hz must be > 0"),
        (["--control-hz", "20"], "--control-hz sets a real-time run's control period; give --latency too"),
        (["--latency", "fixed:ms=500", "--execution", "async"], "cannot cover a delay of 40 control steps"),
    ],
)
def test_bad_real_time_requests_are_refused_in_one_line_with_nothing_written(checkpoint, tmp_path, extra, message):
    res = invoke(args_of(checkpoint, tmp_path / "rec", *extra))
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and message in lines[0], res.stderr
    assert not (tmp_path / "rec").exists()


@pytest.mark.parametrize(
    "damage, message",
    [({"latency": 50}, "latency"), ({"execution": ["hold"]}, "execution"), ({"control_hz": "fast"}, "control_hz")],
)
@pytest.mark.parametrize("reader", ["resume", "report"])
def test_a_damaged_real_time_request_is_refused_by_every_reader(
    checkpoint, finished, tmp_path, damage, message, reader
):
    import shutil

    out = tmp_path / "rec"
    shutil.copytree(finished[0], out)
    path = out / "recommend.json"
    request = json.loads(path.read_text())
    request["config"].update(damage)
    path.write_text(json.dumps(request))
    before = sorted(p.name for p in out.iterdir())
    if reader == "resume":
        res = invoke(args_of(checkpoint, out, *REALTIME))
    else:
        res = invoke(["report", "markdown", out, "--out", tmp_path / "r.md"])
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and "recommend.json" in lines[0] and message in lines[0], res.stderr
    assert sorted(p.name for p in out.iterdir()) == before and not (tmp_path / "r.md").exists()
