"""What ``recommend`` trusts, and what it refuses: every stage directory is checked like a run on every resume
(config, protocol, the checkpoint's pin), finished or not; each JSON stage file has one reader that names the
file, what it should hold and what to do; an output directory of another kind is refused with nothing written
(and ``run --out`` refuses a recommend directory); evidence that cannot separate candidates gives no spec.

One tiny real recommendation (one MetaWorld task, one episode per seed, 20 steps, an untrained policy) is made
once per module and copied for each case; the decision rule's new branch is tested on synthetic summaries.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_recommend import evidence, outcomes
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.recommend import Objective, decide

TINY = ["--tasks", "reach-v3", "--episodes", "1", "--max-steps", "20", "--calibration-seeds", "10"]
TINY += ["--confirm-seeds", "0", "--max-candidates", "1"]


def recommend_args(policy: Path, out: Path) -> list[str]:
    return ["recommend", "--policy", str(policy), *TINY, "--out", str(out)]


@pytest.fixture(scope="module")
def made(checkpoint, tmp_path_factory):
    """(policy folder, finished recommend directory, the command's result): the policy is this module's own copy,
    so a case may change it in place (and restore it)."""
    root = tmp_path_factory.mktemp("recommend_integrity")
    policy = Path(shutil.copytree(checkpoint, root / "policy"))
    res = CliRunner().invoke(app, recommend_args(policy, root / "rec"))
    assert res.exit_code in (0, 3), res.output
    assert (root / "rec" / "decision.json").is_file()
    return policy, root / "rec", res


@pytest.fixture
def rec(made, tmp_path) -> Path:
    """A copy of the finished recommendation, free to damage."""
    return Path(shutil.copytree(made[1], tmp_path / "rec"))


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def rerun(policy: Path, out: Path):
    return CliRunner().invoke(app, recommend_args(policy, out))


def one_error_line(res) -> str:
    """The refusal: exit 2 and one `error:` line (no traceback)."""
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, res.output
    return errors[0]


def edit_json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data, indent=2))


# ------------------------------------------------------------------ 1. every stage is checked like a run
MANIFEST_EDITS = {
    "max_steps": (
        lambda m: m["config"].update(max_steps=21),
        "holds a run with a different config (differs in: max_steps)",
    ),
    "protocol": (lambda m: m["config"].update(protocol="lerobot"), "differs in: protocol"),
    "seeds": (lambda m: m["config"].update(seeds=[0, 1]), "differs in: seeds"),
    "pin sha256": (lambda m: m["policy_pin"].update(sha256="0" * 64), "changed since the run in"),
    "pin location": (lambda m: m["policy_pin"].update(location="/nowhere/policy"), "which cannot be read now"),
}


@pytest.mark.parametrize("stage", ["timing", "confirm/reference"])
@pytest.mark.parametrize("edit", list(MANIFEST_EDITS))
def test_a_finished_stage_is_checked_like_a_run_on_resume(made, rec, stage, edit):
    """main read a finished stage back unchecked: an edited manifest (config, protocol or pin) gave a decision."""
    policy, _, _ = made
    change, said = MANIFEST_EDITS[edit]
    edit_json(rec / stage / "manifest.json", change)
    before = tree(rec)
    line = one_error_line(rerun(policy, rec))
    assert said in line and str(rec / stage) in line, line
    assert tree(rec) == before, "a refused resume writes nothing"


def test_a_checkpoint_retrained_in_place_is_refused_before_a_stage_reads_it_back(made, rec):
    """The issue's case: some stages finished, the checkpoint changed, the rest would run on the new weights. main
    exited 0 with a decision whose stages carried two weight hashes."""
    policy, _, _ = made
    shutil.rmtree(rec / "confirm" / "screened", ignore_errors=True)
    shutil.rmtree(rec / "confirm" / "euler_1")
    (rec / "decision.json").unlink()
    weights = policy / "model.safetensors"
    kept = weights.read_bytes()
    try:
        weights.write_bytes(kept[:-1] + bytes([kept[-1] ^ 0xFF]))  # retrained in place: other bytes, same files
        before = tree(rec)
        line = one_error_line(rerun(policy, rec))
        assert "changed since the run in" in line and str(rec / "timing") in line, line
        assert tree(rec) == before and not (rec / "confirm" / "euler_1").exists()
    finally:
        weights.write_bytes(kept)


PIN_MIXES = {
    "another sha256": lambda m: m["policy_pin"].update(sha256="f" * 64),
    "no pin": lambda m: m.pop("policy_pin"),
}


@pytest.mark.parametrize("mix", list(PIN_MIXES))
def test_the_report_refuses_stages_made_with_different_checkpoints(rec, tmp_path, mix):
    """main rendered (and resumed to) a decision from stages whose manifests pin different weights."""
    edit_json(rec / "confirm" / "reference" / "manifest.json", PIN_MIXES[mix])
    res = CliRunner().invoke(app, ["report", "markdown", str(rec), "--out", str(tmp_path / "r.md")])
    line = one_error_line(res)
    assert "stages were made with different checkpoints" in line and "confirm/reference" in line, line
    assert not (tmp_path / "r.md").exists()


# ------------------------------------------------------------------ 2. the stage files: one reader each
def cut(path: Path, name: str) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def as_list(path: Path, name: str) -> None:
    path.write_text("[]\n")


WRONG_FIELD = {
    "recommend.json": lambda d: d["config"].update(episodes="1"),
    "stages.json": lambda d: d.update(timing="slow"),
    "screen.json": lambda d: d.update(euler_fit="none"),
    "shortlist.json": lambda d: d.update(euler_steps="two"),
    "timing/summary.json": lambda d: d.update(throughput=[1]),
}


def wrong_field(path: Path, name: str) -> None:
    edit_json(path, WRONG_FIELD[name])


DAMAGE = {"cut": cut, "a list": as_list, "a wrong field": wrong_field}
REMEDY = {
    "recommend.json": "cannot be recomputed: restore it",
    "stages.json": "delete it to start the count again",
    "screen.json": "delete it and rerun the same command",
    "shortlist.json": "delete it and rerun the same command",
    "timing/summary.json": "delete it",
}


@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("name", list(REMEDY))
def test_a_damaged_stage_file_is_named_on_resume_and_nothing_is_lost(made, rec, name, damage):
    """main: a bare JSON parser message naming no file, or an AttributeError / TypeError traceback."""
    policy, _, _ = made
    DAMAGE[damage](rec / name, name)
    before = tree(rec)
    line = one_error_line(rerun(policy, rec))
    assert f"{rec / name} is damaged" in line and "expected" in line and REMEDY[name] in line, line
    assert tree(rec) == before, "the damaged file and every result stay as they were"


@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("name", ["recommend.json", "stages.json", "screen.json", "shortlist.json"])
def test_a_damaged_stage_file_is_named_by_the_report(rec, tmp_path, name, damage):
    DAMAGE[damage](rec / name, name)
    res = CliRunner().invoke(app, ["report", "markdown", str(rec), "--out", str(tmp_path / "r.md")])
    line = one_error_line(res)
    assert f"{rec / name} is damaged" in line and REMEDY[name] in line, line
    assert not (tmp_path / "r.md").exists()


@pytest.mark.parametrize("name", ["stages.json", "screen.json", "shortlist.json", "timing/summary.json"])
def test_deleting_a_damaged_stage_file_as_told_recomputes_it_to_the_same_decision(made, rec, name):
    policy, original, _ = made
    cut(rec / name, name)
    assert "delete it" in one_error_line(rerun(policy, rec))
    (rec / name).unlink()
    res = rerun(policy, rec)
    assert res.exit_code in (0, 3), res.output
    keep = lambda d: {k: v for k, v in d.items() if k != "reason"}  # noqa: E731
    assert keep(json.loads((rec / "decision.json").read_text())) == keep(
        json.loads((original / "decision.json").read_text())
    )
    if name in ("screen.json", "shortlist.json"):
        assert json.loads((rec / name).read_text()) == json.loads((original / name).read_text())


# ------------------------------------------------------------------ 3. an output directory of another kind
def run_dir(made, at: Path) -> None:
    shutil.copytree(made[1] / "confirm" / "reference", at)


def archived_run(made, at: Path) -> None:
    import gzip

    at.mkdir()
    (at / "episodes.jsonl.gz").write_bytes(gzip.compress((made[1] / "record" / "episodes.jsonl").read_bytes()))


def other_files(made, at: Path) -> None:
    (at / "notes").mkdir(parents=True)
    (at / "plan.txt").write_text("mine\n")


KINDS = {
    "a run directory": (run_dir, "is a run directory (it holds manifest.json, episodes.jsonl"),
    "an archived run": (archived_run, "is a run directory (it holds episodes.jsonl.gz)"),
    "other files": (
        other_files,
        "is not empty and is not a recommend output directory (no recommend.json; it holds notes/, plan.txt)",
    ),
}


@pytest.mark.parametrize("kind", list(KINDS))
def test_recommend_refuses_an_output_directory_of_another_kind(made, tmp_path, kind):
    """main wrote its stages among the run's (or anyone's) files without a word."""
    make, said = KINDS[kind]
    out = tmp_path / "out"
    make(made, out)
    before = tree(out)
    line = one_error_line(rerun(made[0], out))
    assert said in line and "--out" in line, line
    assert tree(out) == before


def test_run_refuses_a_recommend_directory(made, rec):
    """main accepted `run --out` a recommend directory and wrote a manifest and episodes among its stages."""
    before = tree(rec)
    args = ["run", "--policy", str(made[0]), "--tasks", "reach-v3", "--solver", "euler:n=1", "--episodes", "1"]
    res = CliRunner().invoke(app, [*args, "--max-steps", "20", "--seeds", "0", "--out", str(rec)])
    line = one_error_line(res)
    assert "is a recommend output directory (recommend.json); pass another --out" in line, line
    assert tree(rec) == before


# ------------------------------------------------------------------ 4. evidence that cannot separate candidates
def undecided(reference: list[bool], *others: tuple[str, list[bool], float], objective=Objective("match")):
    summaries, records = evidence(("euler:n=50", reference, 50.0), *others)
    return decide(objective, summaries, records, "euler:n=50")


UNINFORMATIVE = {
    # the case: a reference that solved 0 of 6, so euler:n=1 "reaches its interval (>= 0.0%)"
    "floor": (outcomes(6, set(range(6))), "solved none of its 6 episodes", None),
    "ceiling": (outcomes(6, set()), "solved all 6 of its episodes, a ceiling", 12),
    "wide": (outcomes(6, {0, 1, 2}), "is 62 points wide, over the 50", 12),
    "wide, 8 episodes at 50 %": (outcomes(8, {0, 1, 2, 3}), "is 57 points wide", 12),
}


@pytest.mark.parametrize("case", list(UNINFORMATIVE))
def test_evidence_that_cannot_separate_candidates_gives_no_spec(case):
    reference, said, needed = UNINFORMATIVE[case]
    n = len(reference)
    d = undecided(reference, ("euler:n=1", outcomes(n, set(range(n))), 1.0), ("euler:n=2", reference, 2.0))
    assert (d.branch, d.spec, d.chosen, d.episodes_needed) == ("uninformative", None, None, needed)
    assert said in d.reason and not any(r.eligible for r in d.rows), d.reason
    if needed:
        assert f"at least {needed} episodes per solver" in d.reason


def test_the_width_bound_applies_to_budgets_but_the_ceiling_only_to_match():
    wide = undecided(outcomes(6, {0, 1, 2}), ("euler:n=2", outcomes(6, {0, 1, 2}), 2.0), objective=Objective("nfe", 4))
    assert wide.branch == "uninformative" and wide.spec is None
    full = [("euler:n=2", outcomes(100, set()), 2.0)]
    assert undecided(outcomes(100, set()), *full).branch == "uninformative"
    assert undecided(outcomes(100, set()), *full, objective=Objective("nfe", 4)).spec == "euler:n=2"
    narrow = undecided(outcomes(13, {0, 1, 2, 3, 4, 5}), ("euler:n=2", outcomes(13, {0, 1, 2, 3, 4, 5}), 2.0))
    assert narrow.spec == "euler:n=2", "7 of 13: a 49-point interval is within the bound"


def test_the_command_and_the_report_say_there_is_no_spec(made, tmp_path):
    """The tiny run (1 episode per solver) cannot be evidence: exit 3, a last line that is no spec, the branch in
    decision.json and the report. main printed `euler:n=1` as the spec and exited 0."""
    from probeflow_eval.solvers import make_solver

    _, out, res = made
    last = res.output.strip().splitlines()[-1]
    assert res.exit_code == 3 and last.startswith("no spec: the evidence cannot separate candidates"), res.output
    with pytest.raises(ValueError):
        make_solver(last)
    decision = json.loads((out / "decision.json").read_text())
    assert (decision["branch"], decision["chosen"], decision["chosen_label"]) == ("uninformative", None, None)
    report = CliRunner().invoke(app, ["report", "markdown", str(out), "--out", str(tmp_path / "r.md")])
    assert report.exit_code == 0, report.output
    text = (tmp_path / "r.md").read_text()
    assert text.rstrip().splitlines()[-1].startswith("**no spec: the evidence cannot separate candidates")
    assert "Rule (uninformative)" in text and "**chosen**" not in text
