"""Recorded chunks replay exactly; fidelity and calibration on them; the paired statistics of the report."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.offline.calibrate import fit_table
from probeflow_eval.results.aggregate import baselines, mcnemar_exact, paired, summarize, verdict
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.results.tables import verdict_text
from probeflow_eval.solvers import make_solver


@pytest.fixture(scope="module")
def recorded(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("recorded") / "run"
    res = CliRunner().invoke(
        app,
        [
            "run",
            "--policy",
            str(checkpoint),
            "--solver",
            "probeflow:epsilon=1e-06,n_max=20",
            "--solver",
            "euler:n=2",
            "--episodes",
            "3",
            "--seeds",
            "0,1",
            "--max-steps",
            "40",
            "--record-chunks",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.sim
def test_recorded_chunks_replay_the_run_exactly(recorded, checkpoint):
    from probeflow_eval.core import _tree
    from probeflow_eval.offline.fidelity import load_replay

    spec = "probeflow:epsilon=1e-06,n_max=20"
    replay, _ = load_replay(recorded, source_solver=spec)
    # at this epsilon ProbeFlow's N hangs on the last bits of the inputs: replayed alone (batch 1, as in the run)
    # every chunk gets the N the run recorded; batched, float32 sums in another order may move a few
    with torch.inference_mode():
        steps = torch.cat(
            [
                make_solver(spec)
                .solve(replay.model.velocity, replay.x0[[i]], _tree.take(replay.cond, torch.tensor([i])))
                .steps
                for i in range(len(replay.chunks))
            ]
        )
    recorded_steps = [rec.chunk_steps[i] for rec, i in zip(replay.chunks.source, replay.chunks.index)]
    assert len(recorded_steps) == len(replay.chunks) > 10 and len(set(recorded_steps)) > 1
    assert steps.tolist() == recorded_steps


@pytest.mark.sim
def test_fidelity_and_calibrate_commands(recorded, tmp_path):
    res = CliRunner().invoke(
        app,
        [
            "fidelity",
            str(recorded),
            "--solver",
            "euler:n=1",
            "--solver",
            "euler:n=8",
            "--solver",
            "probeflow",
            "--reference",
            "euler:n=64",
            "--out",
            str(tmp_path / "f.md"),
        ],
    )
    assert res.exit_code == 0, res.output
    text = (tmp_path / "f.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| `")}
    err = {k: float(v.split("|")[3]) for k, v in rows.items()}
    assert err["`euler:n=1`"] > err["`probeflow`"] > err["`euler:n=8`"] > 0  # more steps, closer to the reference
    assert "oracle" in text and "probeflow-eval fidelity" in text
    res = CliRunner().invoke(
        app, ["calibrate", str(recorded), "--family", "probeflow", "--tolerance", "0.05", "--reference", "euler:n=64"]
    )
    assert res.exit_code == 0, res.output
    spec = res.output.strip().splitlines()[-1]
    assert make_solver(spec).name == "probeflow" and "tested on seeds [1]" in res.output
    res = CliRunner().invoke(
        app, ["calibrate", str(recorded), "--family", "probe_table", "--nfe-budget", "4", "--reference", "euler:n=64"]
    )
    assert res.exit_code == 0, res.output
    assert make_solver(res.output.strip().splitlines()[-1]).name == "probe_table"


@pytest.mark.sim
@pytest.mark.parametrize(
    "args,message",
    [
        (["--family", "rk45", "--tolerance", "0.1"], "unknown calibration family 'rk45'"),
        (["--family", "euler"], "give exactly one of --tolerance E and --nfe-budget B"),
        (["--family", "euler", "--tolerance", "1e-12"], "no euler setting meets mean error <= 1e-12"),
        (["--family", "euler", "--tolerance", "0.1", "--fit-seeds", "0", "--test-seeds", "0"], "overlap"),
    ],
)
def test_calibrate_refuses_bad_requests(recorded, args, message):
    res = CliRunner().invoke(app, ["calibrate", str(recorded), *args, "--reference", "euler:n=100"])
    assert res.exit_code == 2 and message in res.stderr, res.output


@pytest.mark.sim
def test_fidelity_needs_recorded_chunks(checkpoint, tmp_path):
    out = tmp_path / "run"
    assert (
        CliRunner()
        .invoke(
            app,
            [
                "run",
                "--policy",
                str(checkpoint),
                "--solver",
                "euler:n=2",
                "--episodes",
                "1",
                "--seeds",
                "0",
                "--max-steps",
                "8",
                "--out",
                str(out),
            ],
        )
        .exit_code
        == 0
    )
    res = CliRunner().invoke(app, ["fidelity", str(out)])
    assert res.exit_code == 2 and "record them with `probeflow-eval run --record-chunks`" in res.stderr


def test_fit_table_gives_low_similarity_more_steps():
    rng = np.random.default_rng(0)
    s = rng.uniform(0.9, 1.0, 2000)
    c = (1 - s) * 40 + 0.05  # chunk difficulty grows as S falls; Euler-N error ~ c / N
    euler = np.stack([c / n for n in range(1, 51)])
    spec = fit_table(s, euler, tolerance=0.2)
    solver = make_solver(spec)
    assert solver.steps_for(0.905) > solver.steps_for(0.95) > solver.steps_for(0.999)
    n = np.array([solver.steps_for(x) for x in s])
    err = euler[n - 1, np.arange(len(s))]
    assert (err <= 0.2).mean() >= 0.9  # each band meets the tolerance for 95% of its fit chunks


def _rec(solver, episode, success, seed=0):
    return EpisodeRecord(
        suite="s",
        task="t",
        seed=seed,
        episode=episode,
        solver=solver,
        success=success,
        env_steps=1,
        chunks=1,
        nfe=float(make_solver(solver).n) if solver.startswith("euler") else 3.0,
        steps=1.0,
        calls=1.0,
        similarity=float("nan"),
        encoder_ms=1.0,
        solver_ms=1.0,
        total_ms=1.0,
        env_ms=1.0,
        wall_s=1.0,
    )


def test_mcnemar_and_paired_counts():
    assert mcnemar_exact(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(3, 3) == 1.0
    a = [_rec("probeflow", e, e % 4 != 0) for e in range(40)]  # 30 successes
    b = [_rec("euler:n=2", e, e % 2 == 0) for e in range(40)]  # 20 successes
    p = paired(a + b, "probeflow", "euler:n=2")
    assert (p.episodes, p.a_only, p.b_only) == (40, 20, 10) and p.difference == pytest.approx(0.25)


def test_baselines_and_the_verdict():
    spec = make_solver("probeflow").spec
    records = (
        [_rec("euler:n=1", e, e < 20) for e in range(40)]
        + [_rec("euler:n=5", e, e < 34) for e in range(40)]
        + [_rec("euler:n=50", e, e < 36) for e in range(40)]
        + [_rec(spec, e, e < 35) for e in range(40)]
    )
    summaries = summarize(records, labels={spec: "probeflow"})
    rows = {b.summary.label: b for b in baselines(summaries, records)}
    assert rows["probeflow"].cheapest_euler.label == "euler:n=5" and rows["probeflow"].euler_at_nfe.label == "euler:n=1"
    assert rows["euler:n=50"].dominated is False and rows["euler:n=5"].dominated is True  # probeflow: 3 NFE, 87.5%
    v = verdict(summaries, records)
    assert (v.reference.label, v.fixed.label, v.adaptive.label) == ("euler:n=50", "euler:n=5", "probeflow")
    assert (v.versus.episodes, v.versus.a_only, v.versus.b_only) == (40, 1, 0)  # probeflow against euler:n=5
    text = verdict_text(v)
    assert "cheapest fixed step count is `euler:n=5` at 5.0 NFE" in text and "1.67x fewer" in text


def test_the_verdict_when_fixed_euler_wins_or_is_missing():
    spec = make_solver("probeflow").spec
    eulers = [_rec("euler:n=1", e, e < 20) for e in range(40)] + [_rec("euler:n=50", e, e < 36) for e in range(40)]
    costly = [dataclasses.replace(_rec(spec, e, e < 36), nfe=60.0) for e in range(40)]
    v = verdict(summarize(eulers + costly), eulers + costly)
    assert v.adaptive.solver == spec and v.versus is None  # reaches the success, but for more NFE than euler:n=50
    assert verdict_text(v).endswith("takes 60.0 NFE): fixed Euler wins here.")
    v = verdict(summarize(eulers), eulers)
    assert v.adaptive is None and verdict_text(v).endswith("; no other schedule reaches it.")
    v = verdict(summarize(costly), costly)
    assert v.reference is None and verdict_text(v).startswith("No fixed Euler in these runs")


def test_spearman():
    from probeflow_eval.results.aggregate import spearman

    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]) == pytest.approx(0.8)
    assert spearman([1, 1, 2], [1, 2, 3]) == pytest.approx(0.8660254)  # tied ranks share their mean
    assert np.isnan(spearman([1, 2], [1, 2]))


@pytest.mark.sim
def test_report_puts_offline_error_next_to_closed_loop_success(recorded, tmp_path):
    res = CliRunner().invoke(
        app, ["fidelity", str(recorded), "--reference", "euler:n=64", "--out", str(tmp_path / "f.md")]
    )
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "f.json").read_text())  # strict JSON, the rows keyed by canonical spec
    assert {r["spec"] for r in data["rows"]} == {make_solver("probeflow:epsilon=1e-06,n_max=20").spec, "euler:n=2"}
    res = CliRunner().invoke(
        app,
        ["report", "markdown", str(recorded), "--out", str(tmp_path / "r.md"), "--fidelity", str(tmp_path / "f.json")],
    )
    assert res.exit_code == 0, res.output
    text = (tmp_path / "r.md").read_text()
    assert "## Offline chunk error against closed-loop success" in text and "Spearman's rank correlation" in text
    assert "--fidelity" in text.split("## Provenance")[1]


def test_chunk_files_keep_text_entries_per_chunk(tmp_path):
    from probeflow_eval.run.chunks import read_chunks, write_chunks

    rec = dataclasses.replace(_rec("euler:n=2", 0, True), chunks=3)  # the record counts the file's 3 chunks
    inputs = [
        {"obs": {"state": torch.full((1, 3), float(i)), "task": [f"put it there {i}"]}, "x0": torch.zeros(1, 2, 2)}
        for i in range(3)
    ]
    write_chunks(tmp_path, rec.key(), inputs)
    chunks = read_chunks(tmp_path, [rec])
    assert chunks.obs["state"][:, 0].tolist() == [0.0, 1.0, 2.0]
    assert chunks.obs["task"] == [["put it there 0"], ["put it there 1"], ["put it there 2"]]
    assert chunks.subset([2, 0]).obs["task"] == [["put it there 2"], ["put it there 0"]]


def test_the_oracle_states_how_heterogeneous_the_chunks_are():
    from probeflow_eval.offline.fidelity import _heterogeneity, oracle

    # 20 chunks x Euler-1..8 errors: 18 chunks meet 0.1 at 1 step, one at 5, one at 8
    errors = np.full((8, 20), 0.01)
    errors[:4, 18] = 0.5
    errors[:7, 19] = 0.5
    o = oracle(errors, 0.1)
    assert list(o.steps) == [1] * 18 + [5, 8]
    assert o.nfe == pytest.approx((18 + 5 + 8) / 20)
    assert o.median == 1 and o.share_4x_median == pytest.approx(2 / 20)
    assert o.uniform_p95 == 5  # 19 of 20 chunks (95%) are within at 5 steps
    assert o.saving == pytest.approx(5 / 1.55)
    assert "10.0% of chunks need >= 4x the median" in _heterogeneity(o)
    errors[:, 0] = 0.5  # one chunk never within: 19 of 20 only from 8 steps on
    assert oracle(errors, 0.1).uniform_p95 == 8
    errors[:, 1] = 0.5  # two never within: no uniform N reaches 95%
    assert oracle(errors, 0.1).uniform_p95 is None
    assert "no uniform Euler" in _heterogeneity(oracle(errors, 0.1))
