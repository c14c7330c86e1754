"""Demonstration format, experts and collection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probeflow_eval.data import TaskDemos, load_dataset, write_meta, write_task_demos


def small_demos(task="toy") -> TaskDemos:
    return TaskDemos(
        task=task, state=np.arange(12, dtype=np.float32).reshape(6, 2), action=np.ones((6, 1), np.float32),
        episode_ends=np.array([2, 6]), success=np.array([True, False]), mode=np.array([0, 1]), seed=np.array([5, 6]),
    )


def test_format_round_trip_and_episode_split(tmp_path):
    write_task_demos(tmp_path, small_demos())
    write_meta(tmp_path, {"suite": "toy", "tasks": ["toy"], "state_dim": 2, "action_dim": 1})
    ds = load_dataset(tmp_path)
    demos = ds.tasks["toy"]
    assert ds.state_dim == 2 and ds.action_dim == 1
    assert demos.episode_starts.tolist() == [0, 2]
    assert [len(s) for s, _, _ in demos.episodes()] == [2]  # the failed episode is filtered
    assert [m for _, _, m in demos.episodes(only_success=False)] == [0, 1]
    assert not list(tmp_path.glob("*.tmp"))


def test_load_rejects_what_is_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="no meta.json"):
        load_dataset(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"format": "other/9"}))
    with pytest.raises(ValueError, match="expected format 'probeflow-demos/1'"):
        load_dataset(tmp_path)
    write_meta(tmp_path, {"tasks": ["gone"], "state_dim": 1, "action_dim": 1})
    with pytest.raises(FileNotFoundError, match="lists task 'gone' but gone.npz is missing"):
        load_dataset(tmp_path)


@pytest.mark.sim
def test_via_point_modes_detour_to_opposite_sides_and_succeed(tmp_path):
    pytest.importorskip("metaworld")
    from probeflow_eval.collect import CollectConfig, collect

    config = CollectConfig("metaworld_mt50", ("reach-v3", "push-v3"), episodes=4, style="via_point")
    rates = collect(config, tmp_path, progress=False)
    assert rates == {"reach-v3": 1.0, "push-v3": 1.0}
    demos = load_dataset(tmp_path).tasks["push-v3"]
    assert demos.mode.tolist() == [0, 1, 0, 1]
    # the lateral offset 15 steps in, relative to the straight hand -> puck line, has opposite signs per mode
    sides = []
    for start, end in zip(demos.episode_starts, demos.episode_ends):
        s0, s = demos.state[start], demos.state[start + 15]
        d = (s0[4:6] - s0[0:2]) / np.linalg.norm(s0[4:6] - s0[0:2])
        moved = s[0:2] - s0[0:2]
        sides.append(np.sign(d[0] * moved[1] - d[1] * moved[0]))  # z of the 2-D cross product
    assert sides == [1, -1, 1, -1]
    # collection is deterministic
    again = tmp_path / "again"
    collect(config, again, progress=False)
    assert np.array_equal(load_dataset(again).tasks["push-v3"].state, demos.state)


def test_collect_config_checks_input():
    from probeflow_eval.collect import CollectConfig

    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        CollectConfig("metaworld_mt50", ("reach-v3",), episodes=0)
    with pytest.raises(ValueError, match=r"unknown expert style 'viapoint'.*did you mean 'via_point'"):
        CollectConfig("metaworld_mt50", ("reach-v3",), style="viapoint")
