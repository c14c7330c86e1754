"""Aggregates over per-episode records: success over seeds, Wilson intervals, per-chunk means, solver families,
expert success; and the tables that word them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from probeflow_eval.demos.data import TaskDemos
from probeflow_eval.results.aggregate import (
    euler_steps,
    expert_success,
    group_summaries,
    solver_family,
    summarize,
    wilson,
)
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.results.tables import expert_success_table, group_table, markdown_table, per_task_table


def record(
    seed: int, episode: int, success: bool, chunks: int = 2, nfe: float = 4.0, solver: str = "euler:n=4"
) -> EpisodeRecord:
    return EpisodeRecord(
        suite="s",
        task="t",
        seed=seed,
        episode=episode,
        solver=solver,
        success=success,
        env_steps=10,
        chunks=chunks,
        nfe=nfe,
        steps=nfe,
        calls=nfe,
        similarity=float("nan"),
        encoder_ms=1.0,
        solver_ms=2.0,
        total_ms=3.0,
        env_ms=0.1,
        wall_s=0.1,
    )


def test_success_is_mean_and_std_over_seeds_and_chunks_weigh_the_means():
    records = [record(0, 0, True), record(0, 1, True), record(1, 0, True), record(1, 1, False, chunks=6, nfe=8.0)]
    (s,) = summarize(records)
    assert s.success_mean == pytest.approx(0.75) and s.success_std == pytest.approx(0.3535534)  # rates 1.0, 0.5
    assert s.nfe == pytest.approx((3 * 2 * 4.0 + 6 * 8.0) / 12)
    assert s.success_ci95 == pytest.approx(wilson(3, 4))
    assert "| 75.0 ± 35.4 |" in markdown_table([s])


def test_one_seed_says_the_spread_is_not_measured():
    (s,) = summarize([record(0, 0, True), record(0, 1, False)])
    assert s.seeds == 1 and "| 50.0 ± n/a (1 seed) |" in markdown_table([s])


def task_record(task: str, seed: int, episode: int, success: bool, solver: str = "euler:n=4") -> EpisodeRecord:
    return dataclasses.replace(record(seed, episode, success, solver=solver), task=task)


PARTITION = {"easy": ["e1", "e2", "e3"], "hard": ["h1"]}


def test_group_averages_weigh_episodes_or_groups_and_say_which():
    # seed 0: easy 3/3 tasks solved, hard 0/1 -> episode-weighted 3/4, mean of groups (1 + 0) / 2
    # seed 1: easy 2/3, hard 1/1 -> 3/4 and (2/3 + 1) / 2
    results = {0: {"e1": 1, "e2": 1, "e3": 1, "h1": 0}, 1: {"e1": 1, "e2": 0, "e3": 1, "h1": 1}}
    records = [task_record(t, seed, 0, bool(ok)) for seed, row in results.items() for t, ok in row.items()]
    summaries = summarize(records)
    (g,) = group_summaries(records, summaries, PARTITION)
    assert g.groups == pytest.approx({"easy": 5 / 6, "hard": 0.5})
    assert g.episode_weighted == pytest.approx((0.75, 0.0))
    assert g.group_mean[0] == pytest.approx((0.5 + 5 / 6) / 2)
    assert g.group_mean[1] == pytest.approx(np.std([0.5, 5 / 6], ddof=1))
    assert g.episode_weighted[0] == pytest.approx(summaries[0].success_mean)  # the main table's number
    table = group_table([g], PARTITION, {r.task for r in records})
    assert "| Method | easy (3) | hard (1) | Average, episode-weighted | Average, mean of groups |" in table
    assert "| `euler:n=4` | 83.3 | 50.0 | 75.0 ± 0.0 | 66.7 ± 23.6 |" in table


def test_no_group_table_for_tasks_of_one_group_and_many_tasks_turn_the_task_table():
    records = [task_record(t, 0, 0, True) for t in ("e1", "e2")]
    assert group_table(group_summaries(records, summarize(records), PARTITION), PARTITION, ["e1", "e2"]) == ""
    one_each = [task_record(t, 0, 0, True) for t in ("e1", "h1")]  # a group per task: nothing to pool
    assert group_table(group_summaries(one_each, summarize(one_each), PARTITION), PARTITION, ["e1", "h1"]) == ""
    tasks = [f"t{i:02d}" for i in range(12)]
    many = [task_record(t, 0, 0, i % 2 == 0, solver=s) for i, t in enumerate(tasks) for s in ("euler:n=1", "euler:n=2")]
    table = per_task_table(summarize(many), {"even": tasks[::2], "odd": tasks[1::2]})
    lines = table.splitlines()
    assert lines[0] == "| Task | Group | `euler:n=1` | `euler:n=2` |" and len(lines) == 2 + 12
    assert lines[2] == "| t00 | even | 100 | 100 |" and lines[-1] == "| t11 | odd | 0 | 0 |"  # grouped, in order


@pytest.mark.parametrize(
    "spec,name,n",
    [
        ("euler", "euler", 10),  # the registry's default n, not a copy of it
        ("euler:n=4", "euler", 4),
        ("rk4:n=4", "rk4", None),
        ("probe_table:s=0.99,n=5/3,probe_dt=0.5", "probe_table", None),  # an ``n`` of another solver is no Euler N
        ("probeflow:epsilon=0.002", "probeflow", None),
        ("nosuch:n=3", "nosuch:n=3", None),  # a solver this install cannot build: a family of its own, no Euler
    ],
)
def test_families_and_euler_steps_come_from_the_solver_registry(spec, name, n):
    assert (solver_family(spec), euler_steps(spec)) == (name, n)


def demos(task: str, success: list[bool], mode: list[int], seed: list[int]) -> TaskDemos:
    e = len(success)
    return TaskDemos(
        task=task,
        state=np.zeros((e, 1), np.float32),
        action=np.zeros((e, 1), np.float32),
        episode_ends=np.arange(1, e + 1),
        success=np.array(success),
        mode=np.array(mode),
        seed=np.array(seed),
    )


def test_expert_success_per_task_mode_and_group_and_its_table():
    tasks = {"e1": demos("e1", [True, False, True], [0, 1, 0], [0, 0, 1]), "h1": demos("h1", [False], [0], [3])}
    e = expert_success(tasks, PARTITION)
    assert [(t.task, t.successes, t.episodes, t.scenes) for t in e.tasks] == [("e1", 2, 3, 2), ("h1", 0, 1, 1)]
    assert e.tasks[0].modes == {0: (2, 2), 1: (0, 1)} and (e.successes, e.episodes) == (2, 4)
    assert [(g.group, g.tasks, g.successes, g.episodes) for g in e.groups] == [("easy", 1, 2, 3), ("hard", 1, 0, 1)]
    lines = expert_success_table([("d", "two", e)]).splitlines()
    assert lines[2:] == [
        "| `d` | `two` | e1 | 2 | 2/3 (67%) | mode 0: 2/2, mode 1: 0/1 |",
        "| `d` | `two` | h1 | 1 | 0/1 (0%) | - |",
        "| `d` | `two` | **easy** (1 tasks) | | 2/3 (66.7%) | |",
        "| `d` | `two` | **hard** (1 tasks) | | 0/1 (0.0%) | |",
        "| `d` | `two` | **all** | | **2/4 (50.0%)** | |",
    ]
