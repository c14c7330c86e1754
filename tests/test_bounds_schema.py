"""Issue 32, second pass: every count and budget a command takes has a bound, and an empty name is refused, not
replaced by the default; every reader of a run manifest checks it against one schema.

Driven through the real commands (typer's CliRunner) on one tiny real run directory (``reach-v3``, one episode,
20 steps, the bundled default policy), built once per module; each case damages a copy of it. What a user must
see: exit 2, one stderr line naming the file and the field (or the flag and its bound), no traceback, and
nothing written or changed.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app

pytestmark = pytest.mark.sim
PROTOCOLS = "lerobot, openpi, openvla, project"
BASE = ["--tasks", "reach-v3", "--episodes", "1", "--seeds", "0", "--max-steps", "20", "--solver", "euler:n=2"]


def invoke(args: list) -> object:
    return CliRunner().invoke(app, [str(a) for a in args])


def one_error_line(res) -> str:
    assert "Traceback" not in res.stderr and (res.exception is None or isinstance(res.exception, SystemExit))
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, res.stderr
    return errors[0]


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (the run's lock file aside: a resume takes the lock before it reads)."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"
    }


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bounds") / "run"
    res = invoke(["run", *BASE, "--record-chunks", "--out", out])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture
def run_copy(base_run, tmp_path) -> Path:
    shutil.copytree(base_run, tmp_path / "run")
    (tmp_path / "run" / ".lock").unlink(missing_ok=True)
    return tmp_path / "run"


def edit_manifest(run: Path, change: Callable[[dict], None]) -> None:
    path = run / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest, indent=2) + "\n")


# ------------------------------------------------------------------ one schema, every reader
def _set(*keys: str, value: object) -> Callable[[dict], None]:
    def change(m: dict) -> None:
        for k in keys[:-1]:
            m = m[k]
        m[keys[-1]] = value

    return change


def _drop(*keys: str | int) -> Callable[[dict], None]:
    def change(m: dict) -> None:
        for k in keys[:-1]:
            m = m[k]
        del m[keys[-1]]

    return change


#: (damage, the field the refusal names, what it must say the field holds)
DAMAGE = [
    pytest.param(_set("config", "tasks", value=7), "config.tasks", "got 7 (a number)", id="tasks-int"),
    pytest.param(_set("config", "solvers", value="euler:n=2"), "config.solvers", "(a string)", id="solvers-string"),
    pytest.param(_set("config", "solvers", value=[1, 2]), "config.solvers", "got [1, 2]", id="solvers-ints"),
    pytest.param(_set("config", "solvers", value=[]), "config.solvers", "got []", id="solvers-empty"),
    pytest.param(_drop("solvers", 0, "label"), "solvers[0].label", "the field is missing", id="entry-without-label"),
    pytest.param(_set("solvers", value="euler:n=2"), "solvers", "(a string)", id="solvers-entries-string"),
    pytest.param(_drop("command"), "command", "the field is missing", id="no-command"),
    pytest.param(_set("config", "protocol", value="bogus"), "config.protocol", PROTOCOLS, id="bogus-protocol"),
    pytest.param(_set("config", value=["euler:n=2"]), "config", "(a list of string)", id="config-a-list"),
    pytest.param(_set("config", "seeds", value=["0"]), "config.seeds", '["0"]', id="seeds-strings"),
    pytest.param(_set("config", "episodes", value=True), "config.episodes", "(a boolean)", id="episodes-bool"),
    pytest.param(_drop("config", "policy"), "config.policy", "the field is missing", id="no-policy"),
    pytest.param(_set("versions", value="2.13"), "versions", "(a string)", id="versions-string"),
    pytest.param(_set("policy_pin", value="sha"), "policy_pin", "(a string)", id="pin-string"),
]

#: the commands that read a run's manifest: (name, args for the run directory and a scratch directory)
READERS = [
    pytest.param(lambda run, tmp: ["report", "markdown", run, "--out", tmp / "r.md"], id="report"),
    pytest.param(lambda run, tmp: ["run", *BASE, "--record-chunks", "--out", run], id="run-resume"),
    pytest.param(lambda run, tmp: ["run", "--config", run / "manifest.json", "--out", tmp / "again"], id="run-config"),
    pytest.param(lambda run, tmp: ["fidelity", run, "--out", tmp / "f.md"], id="fidelity"),
    pytest.param(lambda run, tmp: ["calibrate", run, "--family", "euler", "--tolerance", "0.1"], id="calibrate"),
]


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("damage, field, held", DAMAGE)
def test_a_damaged_manifest_is_refused_the_same_by_every_reader(run_copy, tmp_path, reader, damage, field, held):
    edit_manifest(run_copy, damage)
    before = snapshot(run_copy)
    res = invoke(reader(run_copy, tmp_path))
    line = one_error_line(res)  # before: KeyError/TypeError tracebacks, "unknown solver 'e'", or exit 0
    assert res.exit_code == 2, res.output
    assert f"{run_copy / 'manifest.json'}: its '{field}' must be" in line and held in line, line
    assert snapshot(run_copy) == before
    assert not [p for p in tmp_path.iterdir() if p.name != "run"], "nothing may be written beside it"


RECOMMEND_TINY = [
    "recommend",
    *BASE[:4],
    *BASE[6:8],
    "--calibration-seeds",
    "10",
    "--confirm-seeds",
    "0",
    "--max-candidates",
    "1",
]


@pytest.fixture(scope="module")
def base_recommendation(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bounds_recommend") / "rec"
    res = invoke([*RECOMMEND_TINY, "--out", out])
    assert res.exit_code in (0, 3), res.output  # 3: no spec from one episode per solver, as it should
    return out


@pytest.mark.parametrize(
    "reader",
    [
        pytest.param(lambda rec, tmp: [*RECOMMEND_TINY, "--out", rec], id="recommend-resume"),
        pytest.param(lambda rec, tmp: ["report", "markdown", rec, "--out", tmp / "r.md"], id="recommend-report"),
    ],
)
@pytest.mark.parametrize("damage, field, held", DAMAGE)
def test_a_damaged_stage_manifest_is_refused_by_recommend(base_recommendation, tmp_path, reader, damage, field, held):
    rec = Path(shutil.copytree(base_recommendation, tmp_path / "rec"))
    manifest = rec / "confirm" / "reference" / "manifest.json"
    edit_manifest(manifest.parent, damage)
    before = snapshot(rec)
    res = invoke(reader(rec, tmp_path))
    line = one_error_line(res)
    assert res.exit_code == 2, res.output
    assert f"{manifest}: its '{field}' must be" in line and held in line, line
    assert snapshot(rec) == before and not (tmp_path / "r.md").exists()


def _as_version_1(m: dict) -> None:
    """What a manifest looked like before the format tag: no format, version, solvers, pin or protocol."""
    for key in ("format", "version", "solvers", "policy_pin"):
        del m[key]
    del m["config"]["protocol"]


def test_a_version_1_manifest_is_upgraded_on_read_and_reports_the_same(base_run, run_copy, tmp_path):
    from probeflow_eval.run.rundir import read_manifest

    edit_manifest(run_copy, _as_version_1)
    manifest = read_manifest(run_copy)  # before: returned as stored, each reader patching it its own way
    assert manifest["solvers"] == [{"spec": "euler:n=2", "label": "euler:n=2"}]
    assert manifest["config"]["protocol"] == "project" and manifest["format"] == "probeflow-run"
    rows = []
    for run, name in ((base_run, "v2.md"), (run_copy, "v1.md")):
        res = invoke(["report", "markdown", run, "--out", tmp_path / name])
        assert res.exit_code == 0, res.output
        rows.append([x for x in (tmp_path / name).read_text().splitlines() if x.startswith(("|", "Policy `"))])
    assert rows[0] == rows[1]
    assert invoke(["run", *BASE, "--record-chunks", "--out", run_copy]).exit_code == 0  # resumes: nothing to run


def test_every_committed_manifest_fits_the_schema():
    from probeflow_eval.run.manifest import read_manifest_file

    root = Path(__file__).resolve().parents[1] / "reports"
    found = sorted(root.rglob("manifest.json"))
    assert found
    for path in found:
        manifest = read_manifest_file(path)  # before: no schema to fit
        assert [s["label"] for s in manifest["solvers"]] == manifest["config"]["solvers"]


# ------------------------------------------------------------------ bounds and empty names, through the CLI
RECOMMEND = ["recommend", "--tasks", "reach-v3", "--max-steps", "20", "--quick"]
RUN = ["run", *BASE]
COLLECT = ["collect", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "20"]
BIG = str(10**12)

#: (command without --out, the message the refusal must hold); --out is added pointing at a fresh path
BOUNDS = [
    pytest.param([*RECOMMEND, "--ms-budget", "inf"], "--ms-budget must be > 0 and <= 60000 ms", id="ms-inf"),
    pytest.param([*RECOMMEND, "--ms-budget", "nan"], "--ms-budget must be > 0 and <= 60000 ms", id="ms-nan"),
    pytest.param([*RECOMMEND, "--nfe-budget", "inf"], "--nfe-budget must be >= 1 and <= 1000 NFE", id="nfe-inf"),
    pytest.param([*RECOMMEND, "--nfe-budget", "nan"], "--nfe-budget must be >= 1 and <= 1000 NFE", id="nfe-nan"),
    pytest.param(
        [*RECOMMEND, "--episodes", "0"], "episodes must be in 1..1000 (per task and seed), got 0", id="quick-episodes-0"
    ),
    pytest.param([*RECOMMEND, "--match", ""], "--match must be a solver spec", id="recommend-match-empty"),
    pytest.param([*RECOMMEND, "--protocol", ""], f"--protocol must be one of {PROTOCOLS}", id="recommend-protocol"),
    pytest.param([*RECOMMEND, "--policy", ""], "--policy must be a bundled policy name", id="recommend-policy"),
    pytest.param([*RUN, "--protocol", ""], f"--protocol must be one of {PROTOCOLS}", id="run-protocol-empty"),
    pytest.param([*RUN, "--protocol", " "], f"--protocol must be one of {PROTOCOLS}", id="run-protocol-blank"),
    pytest.param([*RUN, "--policy", ""], "--policy must be a bundled policy name", id="run-policy-empty"),
    pytest.param([*RUN, "--max-steps", BIG], f"--max-steps must be an int in 1..10000, got {BIG}", id="run-steps"),
    pytest.param([*RUN, "--videos", BIG], "--videos must be a count in 0..1000 (the first N", id="run-videos"),
    pytest.param(
        ["sweep", "epsilon", "--values", "0.01", *BASE[:-2], "--protocol", ""],
        f"--protocol must be one of {PROTOCOLS}",
        id="sweep-protocol-empty",
    ),
    pytest.param(
        ["sweep", "epsilon", "--values", "0.01", *BASE[:-2], "--max-steps", BIG],
        "--max-steps must be an int in 1..10000",
        id="sweep-steps",
    ),
    pytest.param(
        [*COLLECT, "--episodes", BIG], f"episodes must be an int in 1..1000, got {BIG}", id="collect-episodes"
    ),
    pytest.param([*COLLECT, "--seed", "-1"], "seed must be an int in 0..99, got -1", id="collect-seed-negative"),
    pytest.param([*COLLECT, "--seed", BIG], "seed must be an int in 0..99", id="collect-seed-huge"),
    pytest.param([*COLLECT, "--first-scene", BIG], "first_scene must be an int in 0..9000", id="collect-scene"),
    pytest.param([*COLLECT, "--max-steps", BIG], "max_episode_steps must be an int in 1..10000", id="collect-steps"),
    pytest.param([*COLLECT, "--workers", BIG], "workers must be an int in 1..256", id="collect-workers"),
]


@pytest.mark.parametrize("args, message", BOUNDS)
def test_a_value_out_of_bounds_is_refused_with_its_bound_and_nothing_written(tmp_path, args, message):
    res = invoke([*args, "--out", tmp_path / "out"])
    line = one_error_line(res)  # before: ran (inf: OverflowError after the whole pipeline), or took the default
    assert res.exit_code == 2 and message in line, line
    assert not (tmp_path / "out").exists()


REPLAY = [
    pytest.param(["fidelity", "--tolerance", "inf"], "--tolerance must be > 0 (a finite number), got inf", id="f-inf"),
    pytest.param(["fidelity", "--tolerance", "nan"], "--tolerance must be > 0 (a finite number), got nan", id="f-nan"),
    pytest.param(["fidelity", "--recorded-under", ""], "--recorded-under must be a solver spec", id="f-recorded"),
    pytest.param(
        ["calibrate", "--family", "euler", "--tolerance", "inf"], "--tolerance must be > 0 (a finite", id="c-tol-inf"
    ),
    pytest.param(
        ["calibrate", "--family", "euler", "--nfe-budget", "inf"], "--nfe-budget must be >= 1 and <= 1000", id="c-inf"
    ),
    pytest.param(
        ["calibrate", "--family", "euler", "--tolerance", "0.1", "--recorded-under", ""],
        "--recorded-under must be a solver spec",
        id="c-recorded",
    ),
]


@pytest.mark.parametrize("args, message", REPLAY)
def test_a_replay_setting_out_of_bounds_is_refused_with_its_bound(base_run, tmp_path, args, message):
    before = snapshot(base_run)
    out = ["--out", tmp_path / "f.md"] if args[0] == "fidelity" else []
    res = invoke([args[0], base_run, *args[1:], *out])
    line = one_error_line(res)  # before: inf accepted ("error <= inf"), '' taken as "any solver"
    assert res.exit_code == 2 and message in line, line
    assert snapshot(base_run) == before and not list(tmp_path.iterdir())


def test_the_bounds_are_the_run_layers_constants():
    from probeflow_eval.core._checks import check_int, check_number
    from probeflow_eval.demos.collect import SCENES_PER_SEED
    from probeflow_eval.run.config import MAX_EPISODES, MAX_SEED

    assert SCENES_PER_SEED - MAX_EPISODES == 9000 and MAX_SEED == 99
    with pytest.raises(ValueError, match=r"x must be an int in 1\.\.3, got True"):
        check_int(True, "x", 1, 3)
    for bad in (math.inf, -math.inf, math.nan, 10**400, "1", None):
        with pytest.raises(ValueError, match=r"y must be >= 0 and <= 2 \(a finite number\)"):
            check_number(bad, "y", 0, 2)
    assert check_number(2, "y", 0, 2) == 2.0
