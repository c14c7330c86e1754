"""``eval_info/<solver>.json`` in lerobot-eval 0.7.1's schema (``report eval-info``), on the ``slots`` suite; its
numbers against LeRobot's own evaluator are checked in ``tests/lerobot_adapter/test_eval_info_parity.py``."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.envs.libero import TASKS
from probeflow_eval.results.eval_info import lerobot_tasks

TOP = {"per_task", "per_group", "overall"}
GROUP = {"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "n_success", "pc_success_ci95",
         "video_paths", "predicted_video_paths"}  # fmt: skip
EPISODE = {"episode_ix", "sum_reward", "max_reward", "success", "seed"}


@pytest.fixture(scope="module")
def run_dir(slots_policy, tmp_path_factory):
    out = tmp_path_factory.mktemp("info") / "run"
    args = ["run", "--suite", "slots", "--policy", str(slots_policy), "--solver", "euler:n=2", "--solver", "euler:n=1",
            "--episodes", "3", "--seeds", "0,1", "--videos", "failures", "--video-format", "gif",
            "--out", str(out)]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert not (out / "eval_info").exists()  # written by the run only under --protocol lerobot
    return out


def test_one_file_per_solver_in_lerobots_schema_with_the_runs_numbers(run_dir, tmp_path):
    res = CliRunner().invoke(app, ["report", "eval-info", str(run_dir), "--out", str(tmp_path / "info")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "info").iterdir()) == ["euler-n-1.json", "euler-n-2.json"]
    records = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    summary = {s["solver"]: s for s in json.loads((run_dir / "summary.json").read_text())["solvers"]}
    for spec, name in (("euler:n=2", "euler-n-2.json"), ("euler:n=1", "euler-n-1.json")):
        info = json.loads((tmp_path / "info" / name).read_text())
        mine = sorted((r for r in records if r["solver"] == spec), key=lambda r: (r["seed"], r["episode"]))
        assert set(info) == TOP and set(info["overall"]) == GROUP | {"eval_s", "eval_ep_s"}
        [task] = info["per_task"]
        assert (task["task_group"], task["task_id"]) == ("two-slots", 0) and set(info["per_group"]) == {"two-slots"}
        assert set(info["per_group"]["two-slots"]) == GROUP
        episodes = task["metrics"]["per_episode"]
        assert [set(e) for e in episodes] == [EPISODE] * 6
        assert [e["seed"] for e in episodes] == [0, 1, 2, 1000, 1001, 1002]  # scene seeds, as lerobot's --seed
        assert [e["success"] for e in episodes] == [r["success"] for r in mine]
        assert [e["sum_reward"] for e in episodes] == [r["sum_reward"] for r in mine]
        assert task["metrics"]["video_paths"] == [r["video"] for r in mine if "video" in r]
        overall = info["overall"]
        assert overall["n_episodes"] == 6 and overall["n_success"] == sum(r["success"] for r in mine)
        assert overall["pc_success"] == pytest.approx(100 * overall["n_success"] / 6)
        assert overall["pc_success"] == pytest.approx(100 * summary[spec]["success_mean"])  # the run's own rate
        low, high = overall["pc_success_ci95"]
        assert low <= overall["pc_success"] <= high and 0 <= low and high <= 100
        assert overall["eval_s"] == pytest.approx(sum(r["wall_s"] for r in mine))
        assert overall["avg_max_reward"] == pytest.approx(sum(r["max_reward"] for r in mine) / 6)


def test_eval_info_goes_nowhere_inside_the_run_and_never_over_a_file_without_overwrite(run_dir, tmp_path):
    before = sorted(p.name for p in run_dir.iterdir())
    res = CliRunner().invoke(app, ["report", "eval-info", str(run_dir), "--out", str(run_dir / "eval_info")])
    assert res.exit_code == 2 and "inside" in res.stderr and sorted(p.name for p in run_dir.iterdir()) == before
    out = tmp_path / "info"
    assert CliRunner().invoke(app, ["report", "eval-info", str(run_dir), "--out", str(out)]).exit_code == 0
    res = CliRunner().invoke(app, ["report", "eval-info", str(run_dir), "--out", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.stderr
    assert (
        CliRunner().invoke(app, ["report", "eval-info", str(run_dir), "--out", str(out), "--overwrite"]).exit_code == 0
    )


def test_tasks_are_named_as_lerobot_evals_env_factories_name_them():
    spatial = TASKS["libero_spatial"]
    assert lerobot_tasks("libero_spatial", [spatial[3], spatial[1]]) == [
        ("libero_spatial", 1, spatial[1]),
        ("libero_spatial", 3, spatial[3]),
    ]
    from probeflow_eval.envs import get_suite

    hard = get_suite("metaworld_mt50").groups()["hard"]
    named = lerobot_tasks("metaworld_mt50", [*hard, "reach-v3"])  # a whole group, and one task of another
    assert named == [*(("hard", i, t) for i, t in enumerate(hard)), ("reach-v3", 0, "reach-v3")]
