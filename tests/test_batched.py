"""`run --batch B`: many episodes behind one batched policy call, with every episode's batch-1 record.

The outcome fields (success, steps, per-chunk NFE, N, S, calls) must be identical whatever shares an episode's
batch: that needs models whose rows do not depend on the batch (``RowLinear``), per-row noise, and solvers
whose rows are independent. Times differ by design and are labelled.
"""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.policies import FlowPolicy
from probeflow_eval.policies.models import DiTConfig, EncoderConfig, FiLMMLPConfig, ModelConfig, RowLinear, build_model

OUTCOME = ("success", "env_steps", "chunks", "nfe", "steps", "calls", "similarity", "chunk_nfe", "chunk_steps",
           "chunk_calls", "chunk_similarity", "error", "failure")  # fmt: skip
PER_SAMPLE = ("euler:n=3", "probeflow:epsilon=0.004", "rk45", "ab2:n=4")


def test_row_linear_gives_each_row_what_it_gets_alone():
    torch.manual_seed(0)
    layer, plain = RowLinear(48, 96), torch.nn.Linear(48, 96)
    plain.load_state_dict(layer.state_dict())  # same parameters, same state dict keys
    x = torch.randn(16, 48)
    alone = torch.cat([plain(x[i : i + 1]) for i in range(16)])
    for b in (2, 5, 16):
        assert torch.equal(layer(x[:b]), alone[:b])
    assert torch.equal(layer(x[:1]), plain(x[:1]))  # batch 1 is nn.Linear's own arithmetic
    assert not all(torch.equal(plain(x[:b]), alone[:b]) for b in (2, 5, 16))  # what RowLinear is for


@pytest.mark.parametrize(
    "arch,head",
    [
        ("film_mlp", FiLMMLPConfig(horizon=8, action_dim=4, cond_dim=64, width=64)),
        ("dit", DiTConfig(horizon=8, action_dim=4, cond_dim=64, width=64, layers=1)),
    ],
)
@pytest.mark.slow
def test_predict_rows_equals_each_episode_alone_for_per_sample_solvers(arch, head):
    torch.manual_seed(0)
    model = build_model(ModelConfig(arch, EncoderConfig(state_dim=6, cond_dim=64, hidden=64), head))
    policy = FlowPolicy(model, n_action_steps=4)
    states = torch.randn(7, 6).numpy()
    for spec in (*PER_SAMPLE, "probeflow:epsilon=0.0005"):  # the last: a mix of N in one batch
        policy.solver = spec
        alone = []
        for i in range(7):
            policy.reset(seed=100 + i)
            alone.append((policy.predict_chunk({"state": states[i]}), policy.chunk_stats[-1]))
        rows = policy.predict_rows([{"state": s} for s in states], [torch.Generator().manual_seed(100 + i)
                                                                    for i in range(7)])  # fmt: skip
        for (chunk, stats), row in zip(alone, rows):
            assert (row.actions == chunk).all(), spec
            assert (row.stats.nfe, row.stats.steps, row.stats.calls) == (stats.nfe, stats.steps, stats.calls), spec
            assert row.stats.similarity == stats.similarity or spec.startswith(("euler", "rk45", "ab2")), spec
            assert row.stats.batch == 7


def _records(out):
    recs = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return {(r["task"], r["seed"], r["episode"], r["solver"]): {k: r.get(k) for k in OUTCOME} for r in recs}


def _run(checkpoint, out, batch, *extra):
    args = ["run", "--policy", str(checkpoint), "--tasks", "reach-v3", "--episodes", "7", "--seeds", "0",
            "--max-steps", "40", "--batch", str(batch), "--out", str(out)]  # fmt: skip
    for spec in (*PER_SAMPLE, "probeflow:epsilon=0.004,batch=min"):
        args += ["--solver", spec]
    res = CliRunner().invoke(app, [*args, *extra])
    assert res.exit_code == 0, res.output
    return res


@pytest.mark.sim
def test_metaworld_records_at_batch_1_4_and_7_are_identical(checkpoint, tmp_path):
    one = _records(_run(checkpoint, tmp_path / "b1", 1) and tmp_path / "b1")
    for batch in (4, 7):
        res = _run(checkpoint, tmp_path / f"b{batch}", batch)
        assert f"ms per batched call, B = {batch}" in res.output and f"(batch {batch}," in res.output
        other = _records(tmp_path / f"b{batch}")
        assert other.keys() == one.keys()
        coupled = {k for k in one if k[3].endswith("batch=min")}
        assert {k for k in one if one[k] != other[k]} <= coupled  # per-sample solvers: the batch-1 records
        manifest = json.loads((tmp_path / f"b{batch}" / "manifest.json").read_text())
        assert manifest["config"]["batch"] == batch
    assert "batch" not in json.loads((tmp_path / "b1" / "manifest.json").read_text())["config"]


@pytest.mark.sim
def test_a_batched_run_resumes_to_the_records_of_an_uninterrupted_one(checkpoint, tmp_path):
    full = tmp_path / "full"
    _run(checkpoint, full, 4)
    cut = tmp_path / "cut"
    cut.mkdir()
    for name in ("manifest.json",):
        (cut / name).write_text((full / name).read_text())
    lines = (full / "episodes.jsonl").read_text().splitlines()
    (cut / "episodes.jsonl").write_text("\n".join(lines[::3]) + "\n")  # two thirds of the episodes lost
    _run(checkpoint, cut, 4)
    assert _records(cut) == _records(full)


@pytest.mark.sim
def test_libero_records_at_batch_1_and_3_are_identical(tmp_path):
    pytest.importorskip("libero")
    args = [
        "run",
        "--suite",
        "libero_object",
        "--tasks",
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "--episodes",
        "3",
        "--seeds",
        "0",
        "--max-steps",
        "24",
        "--solver",
        "euler:n=3",
        "--solver",
        "probeflow",
    ]
    for batch in (1, 3):
        res = CliRunner().invoke(app, [*args, "--batch", str(batch), "--out", str(tmp_path / f"b{batch}")])
        assert res.exit_code == 0, res.output
    assert _records(tmp_path / "b1") == _records(tmp_path / "b3")


def test_a_batch_out_of_range_is_refused(tmp_path):
    res = CliRunner().invoke(app, ["run", "--batch", "0", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--batch must be an int in 1..256, got 0" in res.output
    assert not (tmp_path / "r").exists()


def test_a_report_refuses_to_mix_batch_1_and_batched_latencies():
    from probeflow_eval.results.tables import latency_label

    class S:
        def __init__(self, batch):
            self.batch = batch

    assert latency_label([S(1), S(1)]) == "ms" and latency_label([S(8), S(5)]) == "ms per batched call, B = 8"
    with pytest.raises(ValueError, match="mix chunks solved at batch 1 and in batched calls"):
        latency_label([S(1), S(8)])
