"""``probeflow-eval recommend``: the decision rule on synthetic evidence (every branch), the closed-loop search for
the cheapest sufficient Euler, the request's checks, and a real run on one MetaWorld task that is interrupted in
every stage and resumed to the uninterrupted run's decision."""

from __future__ import annotations

import json
import os
import re
import signal

import pytest

from probeflow_eval.recommend import Objective, Recommendation, RecommendConfig, StageInterrupted, decide, ladder_search
from probeflow_eval.recommend.decide import LADDER
from probeflow_eval.results.aggregate import summarize
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.run import RunInterrupted
from probeflow_eval.solvers import make_solver


def records_of(spec: str, outcomes: list[bool], nfe: float, total_ms: float | None = None) -> list[EpisodeRecord]:
    """One solver's records over episodes 0..len-1 of one task and seed (the same episodes for every solver)."""
    spec = make_solver(spec).spec  # records hold canonical specs
    return [
        EpisodeRecord(
            suite="s",
            task="t",
            seed=0,
            episode=e,
            solver=spec,
            success=ok,
            env_steps=10,
            chunks=4,
            nfe=nfe,
            steps=nfe,
            calls=nfe,
            similarity=float("nan"),
            encoder_ms=0.5,
            solver_ms=(total_ms if total_ms is not None else nfe) - 0.5,
            total_ms=total_ms if total_ms is not None else nfe,
            env_ms=0.1,
            wall_s=0.1,
        )
        for e, ok in enumerate(outcomes)
    ]


def outcomes(n: int, fails: set[int]) -> list[bool]:
    return [e not in fails for e in range(n)]


def evidence(*solvers: tuple[str, list[bool], float]) -> tuple[list, list[EpisodeRecord]]:
    records = [r for spec, out, nfe in solvers for r in records_of(spec, out, nfe)]
    return summarize(records), records


N = 100
REFERENCE = ("euler:n=50", outcomes(N, set(range(10))), 50.0)  # 90 %, Wilson interval 82.6-94.5


def test_match_takes_the_cheapest_fixed_euler_when_no_schedule_is_cheaper():
    summaries, records = evidence(
        REFERENCE,
        ("euler:n=1", outcomes(N, set(range(30))), 1.0),  # 70 %: below the interval
        ("euler:n=2", outcomes(N, set(range(12))), 2.0),  # 88 %: reaches it
        ("probeflow", outcomes(N, set(range(9))), 3.4),  # 91 %, but 3.4 NFE
    )
    d = decide(Objective("match"), summaries, records, "euler:n=50")
    assert (d.spec, d.comparator.solver, d.branch) == ("euler:n=2", "euler:n=2", "match")
    why = {r.summary.solver: (r.eligible, r.why) for r in d.rows}
    assert why["euler:n=1"][0] is False and "below the reference's interval" in why["euler:n=1"][1]
    assert why["probeflow:epsilon=0.008,probe_dt=0.5,n_min=2,n_max=10,n_step=2"][0] is True
    assert "a fixed Euler" in d.reason and "reaches euler:n=50's interval" in d.reason


def test_match_takes_a_schedule_that_is_cheaper_than_the_euler_and_not_worse():
    summaries, records = evidence(
        REFERENCE,
        ("euler:n=2", outcomes(N, set(range(25))), 2.0),  # 75 %: below
        ("euler:n=4", outcomes(N, set(range(11))), 4.0),  # 89 %: E*
        ("probeflow", outcomes(N, set(range(1, 12))), 2.6),  # 89 %, other episodes failed: not significantly below
    )
    d = decide(Objective("match"), summaries, records, "euler:n=50")
    assert d.comparator.solver == "euler:n=4"
    assert d.spec.startswith("probeflow:") and "an adaptive schedule" in d.reason
    row = next(r for r in d.rows if r.summary.solver == d.spec)
    assert row.versus_comparator.episodes == N and row.versus_comparator.a_only == 1 == row.versus_comparator.b_only


def test_match_refuses_a_cheaper_schedule_significantly_below_the_comparator():
    reference = ("euler:n=50", outcomes(N, set(range(20))), 50.0)  # 80 %: interval from 71 %
    summaries, records = evidence(
        reference,
        ("euler:n=3", outcomes(N, set(range(3))), 3.0),  # 97 %: E*
        ("probeflow", outcomes(N, set(range(3, 24))), 2.2),  # 79 %: reaches the reference, but loses 21 episodes to E*
    )
    d = decide(Objective("match"), summaries, records, "euler:n=50")
    row = next(r for r in d.rows if r.summary.solver.startswith("probeflow"))
    assert not row.eligible and row.why == "significantly below euler:n=3"
    assert row.versus_comparator.p_value < 0.05 and d.spec == "euler:n=3"


def test_match_refuses_a_schedule_significantly_below_the_reference():
    summaries, records = evidence(
        ("euler:n=50", outcomes(400, set(range(40))), 50.0),  # 90 % of 400: interval from 86.7 %
        ("euler:n=8", outcomes(400, set(range(40, 92))), 8.0),  # 87 %: reaches, E*, loses 52 / wins 40: not significant
        ("probeflow", outcomes(400, set(range(53))), 3.0),  # 86.75 %: reaches, but loses 13 to the reference, wins 0
    )
    d = decide(Objective("match"), summaries, records, "euler:n=50")
    row = next(r for r in d.rows if r.summary.solver.startswith("probeflow"))
    assert row.why == "significantly below the reference" and not row.eligible
    assert d.spec == "euler:n=8"


def test_the_reference_is_the_answer_when_nothing_cheaper_reaches_it():
    summaries, records = evidence(
        REFERENCE, ("euler:n=10", outcomes(N, set(range(30))), 10.0), ("probeflow", outcomes(N, set(range(40))), 4.0)
    )
    d = decide(Objective("match"), summaries, records, "euler:n=50")
    assert d.spec == d.comparator.solver == "euler:n=50"


def test_nfe_budget_takes_the_cheapest_not_significantly_below_the_best_within_it():
    summaries, records = evidence(
        REFERENCE,
        ("euler:n=2", outcomes(N, set(range(30))), 2.0),  # 70 %: significantly below the best within 5
        ("euler:n=4", outcomes(N, set(range(10))), 4.0),  # 90 %
        ("probeflow", outcomes(N, set(range(1, 10))), 4.5),  # 91 %: the best within 5
        ("euler:n=10", outcomes(N, set(range(5))), 10.0),  # 95 %, over the budget
    )
    d = decide(Objective("nfe", 5.0), summaries, records, "euler:n=50")
    assert d.branch == "nfe" and d.spec == "euler:n=4"
    why = {r.summary.solver: r.why for r in d.rows}
    assert why["euler:n=10"] == "over the budget of 5"
    assert why["euler:n=2"].startswith("significantly below probeflow")


def test_ms_budget_compares_total_ms_not_nfe():
    records = [
        *records_of("euler:n=50", outcomes(N, set(range(10))), 50.0, total_ms=30.0),
        *records_of("euler:n=4", outcomes(N, set(range(10))), 4.0, total_ms=6.0),
        *records_of("probeflow", outcomes(N, set(range(10))), 3.0, total_ms=7.0),  # fewer NFE, more ms
    ]
    d = decide(Objective("ms", 8.0), summarize(records), records, "euler:n=50")
    assert d.branch == "ms" and d.spec == "euler:n=4"
    assert decide(Objective("nfe", 8.0), summarize(records), records, "euler:n=50").spec.startswith("probeflow")


def test_a_budget_nothing_fits_names_the_cheapest_and_says_so():
    summaries, records = evidence(REFERENCE, ("euler:n=4", outcomes(N, set()), 4.0))
    d = decide(Objective("nfe", 2.0), summaries, records, "euler:n=50")
    assert d.branch == "over_budget" and d.spec == "euler:n=4"
    assert "no candidate fits the budget of 2" in d.reason and not any(r.eligible for r in d.rows)


def test_decide_needs_the_reference_in_the_evidence():
    summaries, records = evidence(("euler:n=4", outcomes(N, set()), 4.0))
    with pytest.raises(ValueError, match="no closed-loop result for the reference euler:n=50"):
        decide(Objective("match"), summaries, records, "euler:n=50")


# ------------------------------------------------------------------ the closed-loop search for E*
@pytest.mark.parametrize("threshold", [1, 2, 3, 5, 6, 7, 13, 33, 49, 50])
def test_ladder_search_finds_the_fewest_steps_that_reach_and_tries_few_rungs(threshold):
    tried = []

    def reaches_at(n):
        tried.append(n)
        return n >= threshold

    found = ladder_search(reaches_at, top=50)
    assert found == min([r for r in LADDER if r >= threshold and r < 50] or [50])
    assert len(tried) == len(set(tried)) <= 8
    assert ladder_search(lambda n: pytest.fail("no rung below 1"), top=1) == 1


def test_ladder_search_tries_the_cheap_rungs_first():
    tried = []
    assert ladder_search(lambda n: tried.append(n) or n >= 2, top=50) == 2
    assert tried == [1, 2]


# ------------------------------------------------------------------ the request
def test_the_request_refuses_overlapping_seeds_two_objectives_and_bad_budgets(checkpoint):
    policy = str(checkpoint)
    with pytest.raises(ValueError, match="overlap: the closed loop must run on seeds the screen did not see"):
        RecommendConfig.resolve(policy=policy, calibration_seeds="1,2", confirm_seeds="2,3")
    with pytest.raises(ValueError, match="give one of --match REF, --nfe-budget B and --ms-budget M"):
        RecommendConfig.resolve(policy=policy, match="euler:n=50", nfe_budget=4)
    with pytest.raises(ValueError, match="--nfe-budget must be >= 1"):
        RecommendConfig.resolve(policy=policy, nfe_budget=0.5)
    with pytest.raises(ValueError, match="--match REF names the reference"):
        RecommendConfig.resolve(policy=policy, match="euler:n=50", reference="euler:n=20")
    with pytest.raises(ValueError, match="euler"):
        RecommendConfig.resolve(policy=policy, match="euler:n=0")
    quick = RecommendConfig.resolve(policy=policy, quick=True)
    assert (quick.episodes, quick.calibration_seeds, quick.confirm_seeds, quick.reference) == (
        3,
        (10,),
        (0,),
        "euler:n=50",
    )
    assert "QUICK" in quick.label() and "--quick" in quick.command("out")


def tiny(checkpoint, **given) -> RecommendConfig:
    settings = dict(policy=str(checkpoint), tasks="reach-v3", episodes=3, max_steps=40, calibration_seeds="10,11")
    settings.update(confirm_seeds="0", nfe_budget=4)
    settings.update(given)
    return RecommendConfig.resolve(**settings)


def test_another_request_in_the_same_directory_is_refused(checkpoint, tmp_path):
    Recommendation(tiny(checkpoint), tmp_path / "rec", progress=False, say=lambda _: None).open()
    other = Recommendation(tiny(checkpoint, episodes=4), tmp_path / "rec", progress=False, say=lambda _: None)
    with pytest.raises(ValueError, match=r"holds a recommendation with other settings \(episodes differ\)"):
        other.open()


# ------------------------------------------------------------------ a real run, interrupted in every stage
@pytest.fixture
def tiny_is_evidence(monkeypatch):
    """The tiny runs below (2-3 episodes per solver, an untrained policy) can never be evidence: the rule's
    evidence checks (decide.EVIDENCE_CHECKS) would give no spec. These tests are about the pipeline's mechanics
    (resume, what the command prints), so they run the objective's rule as if the evidence separated candidates;
    tests/test_recommend_integrity.py covers the branch that gives no spec."""
    import importlib

    from probeflow_eval.core.registry import Registry

    rule = importlib.import_module("probeflow_eval.recommend.decide")  # the package exports a function `decide`
    monkeypatch.setattr(rule, "EVIDENCE_CHECKS", Registry("recommend evidence check"))


STAGES = ["timing", "record", "screen", "confirm/reference", "confirm/euler_1", "confirm/screened"]


def interrupt_in(stage: str, monkeypatch) -> None:
    """Send this process SIGINT once, inside ``stage``: after its first episode record, or its third offline
    measurement (the screen)."""
    from probeflow_eval.offline.calibrate import SeedChunks
    from probeflow_eval.run.rundir import RunDir

    fired = []
    if stage == "screen":
        measure = SeedChunks.measure

        def measure_then_stop(self, spec):
            if len(fired) == 2:
                os.kill(os.getpid(), signal.SIGINT)
            fired.append(spec)
            return measure(self, spec)

        monkeypatch.setattr(SeedChunks, "measure", measure_then_stop)
        return
    append = RunDir.append

    def append_then_stop(self, rec):
        append(self, rec)
        if not fired and self.path.as_posix().endswith(stage):
            fired.append(rec)
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(RunDir, "append", append_then_stop)


def test_recommend_resumes_after_ctrl_c_in_every_stage_to_the_uninterrupted_decision(
    checkpoint, tmp_path, monkeypatch, tiny_is_evidence
):
    config = tiny(checkpoint)
    whole = Recommendation(config, tmp_path / "whole", progress=False, say=lambda _: None).run()
    ran = sorted(p.relative_to(tmp_path / "whole").as_posix() for p in (tmp_path / "whole").glob("**/manifest.json"))
    assert {"timing/manifest.json", "record/manifest.json", "confirm/reference/manifest.json"} <= set(ran)
    assert "confirm/screened/manifest.json" in ran, "the budget keeps one setting per family: some must be confirmed"
    out = tmp_path / "stopped"
    for stage in STAGES:
        with monkeypatch.context() as patch:
            interrupt_in(stage, patch)
            with pytest.raises((RunInterrupted, StageInterrupted)) as stop:
                Recommendation(config, out, progress=False, say=lambda _: None).run()
        assert stop.value.exit_code == 130, stage
        if stage != "screen":
            assert (out / stage / "episodes.jsonl").read_text().strip(), f"{stage}: what finished is kept"
        else:
            assert not (out / "screen.json").exists()
    resumed = Recommendation(config, out, progress=False, say=lambda _: None).run()
    assert resumed.spec == whole.spec and resumed.branch == whole.branch
    table = [(r.summary.solver, r.summary.episodes, r.summary.success_mean, r.eligible) for r in resumed.rows]
    assert table == [(r.summary.solver, r.summary.episodes, r.summary.success_mean, r.eligible) for r in whole.rows]
    assert (
        json.loads((out / "screen.json").read_text())["families"]
        == json.loads((tmp_path / "whole" / "screen.json").read_text())["families"]
    )
    report = (out / "report.md").read_text()
    assert report.rstrip().splitlines()[-1] == f"`{whole.spec}`" and "## Closed loop" in report
    stages = set(json.loads((out / "stages.json").read_text()))
    assert stages >= {"timing", "record", "screen", "confirm: reference", "confirm: search", "confirm: shortlist"}


def test_the_command_prints_the_evidence_and_ends_with_the_spec(checkpoint, tmp_path, tiny_is_evidence):
    from typer.testing import CliRunner

    from probeflow_eval.cli import app

    cli, out = CliRunner(), tmp_path / "rec"
    args = ["recommend", "--policy", str(checkpoint), "--tasks", "reach-v3", "--episodes", "2", "--max-steps", "30"]
    args += ["--calibration-seeds", "10", "--confirm-seeds", "0", "--max-candidates", "1", "--out", str(out)]
    res = cli.invoke(app, args)
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    decision = json.loads((out / "decision.json").read_text())
    assert lines[-1] == decision["chosen"] and lines[1].startswith("resume with: probeflow-eval recommend")
    assert any(line.startswith("estimate (1 worker(s)): record") for line in lines)
    assert "| Solver | role | NFE |" in res.output
    again = cli.invoke(app, args)  # a finished recommendation only reprints
    assert again.exit_code == 0 and again.output.strip().splitlines()[-1] == lines[-1]
    assert "[record]" not in again.output
    res = cli.invoke(app, ["report", "markdown", str(out), "--out", str(tmp_path / "r.md")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "r.md").read_text().rstrip().endswith(f"`{lines[-1]}`")
    res = cli.invoke(app, [*args[:-2], "--confirm-seeds", "10", "--out", str(tmp_path / "other")])
    assert res.exit_code == 2 and "overlap" in res.output and not (tmp_path / "other").exists()


def test_an_ms_budget_becomes_an_nfe_budget_through_the_timed_episode(checkpoint, tmp_path):
    timing = {"encoder_ms": 1.0, "solver_ms_per_nfe": 0.5}
    ms = Recommendation(tiny(checkpoint, nfe_budget=None, ms_budget=4.0), tmp_path, say=lambda _: None)
    assert ms.nfe_budget(timing) == pytest.approx(6.0)  # (4 ms - 1 ms encoder) / 0.5 ms per NFE
    assert Recommendation(tiny(checkpoint), tmp_path).nfe_budget(timing) == 4.0
    assert Recommendation(tiny(checkpoint, nfe_budget=None), tmp_path).nfe_budget(timing) is None
    assert "--ms-budget 4 --reference euler:n=50" in ms.config.command("out")


def _committed_recommendations():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for md in sorted((root / "reports" / "recommend").glob("*.md")):
        found = re.search(r"this file with `probeflow-eval report markdown (\S+) --out", md.read_text())
        if found:
            yield pytest.param(md, root / found.group(1), id=md.name)


@pytest.mark.system
@pytest.mark.parametrize("report,run", list(_committed_recommendations()))
def test_committed_recommendations_rebuild_to_the_same_evidence_and_spec(report, run, tmp_path):
    """Each committed recommendation, rebuilt from its output directory: the same tables and the same last line
    (the decision is recomputed from the stored records, not copied)."""
    from probeflow_eval.recommend.report import write_report

    rebuilt = write_report(run, tmp_path / "r.md", overwrite=False)
    rows = lambda p: [line for line in p.read_text().splitlines() if line.startswith("|")]
    assert rows(rebuilt) == rows(report)
    assert rebuilt.read_text().rstrip().splitlines()[-1] == report.read_text().rstrip().splitlines()[-1]


def test_a_tie_in_cost_goes_to_fixed_euler_unless_the_other_is_significantly_better():
    noisy = [
        REFERENCE,
        ("euler:n=2", outcomes(N, set(range(12))), 2.0),  # 88 %
        ("ab2:n=2", outcomes(N, set(range(2, 12))), 2.0),  # 90 %: 2 more episodes, p = 0.5
    ]
    d = decide(Objective("match"), *evidence(*noisy), "euler:n=50")
    assert d.spec == "euler:n=2" and "a fixed Euler" in d.reason
    clear = [*noisy[:2], ("ab2:n=2", outcomes(N, {0}), 2.0)]  # 99 %: 11 more episodes, none fewer
    d = decide(Objective("match"), *evidence(*clear), "euler:n=50")
    assert d.spec == "ab2:n=2" and "a fixed ab2 schedule" in d.reason
