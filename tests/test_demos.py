"""Demonstration format, experts and collection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probeflow_eval.demos.data import TaskDemos, load_dataset, write_meta, write_task_demos


def small_demos(task="toy") -> TaskDemos:
    return TaskDemos(
        task=task,
        state=np.arange(12, dtype=np.float32).reshape(6, 2),
        action=np.ones((6, 1), np.float32),
        episode_ends=np.array([2, 6]),
        success=np.array([True, False]),
        mode=np.array([0, 1]),
        seed=np.array([5, 6]),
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
    from probeflow_eval.demos.collect import CollectConfig, collect

    config = CollectConfig("metaworld_mt50", ("reach-v3", "push-v3"), episodes=4, style="via_point")
    rates = collect(config, tmp_path, progress=False)
    assert rates == {"reach-v3": 1.0, "push-v3": 1.0}
    demos = load_dataset(tmp_path).tasks["push-v3"]
    assert demos.mode.tolist() == [0, 1, 0, 1]
    # the lateral offset 15 steps in, relative to the straight hand -> puck line, has opposite signs per mode
    sides = []
    for start in demos.episode_starts:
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
    from probeflow_eval.demos.collect import CollectConfig

    with pytest.raises(ValueError, match=r"episodes must be an int in 1..1000, got 0"):
        CollectConfig("metaworld_mt50", ("reach-v3",), episodes=0)
    with pytest.raises(ValueError, match=r"unknown expert style 'viapoint'.*did you mean 'via_point'"):
        CollectConfig("metaworld_mt50", ("reach-v3",), style="viapoint")


@pytest.mark.sim
@pytest.mark.parametrize("task", ["reach-wall-v3", "pick-place-wall-v3"])
def test_wall_detour_modes_succeed_and_their_average_hits_the_wall(task):
    """The benchmark's multimodality: both routes work, the mean of the two experts' actions never does."""
    pytest.importorskip("metaworld")
    from probeflow_eval.demos.experts import make_expert
    from probeflow_eval.envs import make_env

    env = make_env("metaworld_mt50", task, max_episode_steps=300)

    def rollout(experts):
        obs, _ = env.reset(seed=7)
        for i, expert in enumerate(experts):
            expert.reset(obs["state"], episode=i)
        while True:
            action = np.mean([e.get_action(obs["state"]) for e in experts], axis=0)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                return bool(info["is_success"]), obs["state"]

    left, right = (make_expert("wall_detour", env) for _ in range(2))
    assert rollout([left])[0] and rollout([right])[0]
    success, state = rollout([make_expert("wall_detour", env) for _ in range(2)])
    assert not success
    assert state[1] < 0.75  # stuck in front of the wall (y = 0.75)
    env.close()


def test_wall_detour_rejects_tasks_without_the_wall():
    from types import SimpleNamespace

    from probeflow_eval.demos.experts import make_expert

    env = SimpleNamespace(unwrapped=SimpleNamespace(suite="metaworld_mt50", task="reach-v3"))  # what it reads
    with pytest.raises(ValueError, match="supports the tasks reach-wall-v3, pick-place-wall-v3, got 'reach-v3'"):
        make_expert("wall_detour", env)


def test_experts_take_keyword_settings():
    from types import SimpleNamespace

    from probeflow_eval.demos.experts import make_expert

    env = SimpleNamespace(unwrapped=SimpleNamespace(suite="metaworld_mt50", task="reach-wall-v3"))
    expert = make_expert("wall_detour", env, margin=0.2, height=0.05)
    expert.reset(np.zeros(39), episode=1)
    np.testing.assert_allclose(expert.route[0], [0.22 + 0.2, 0.68, 0.05])
    with pytest.raises(TypeError, match="margn"):
        make_expert("wall_detour", env, margn=0.2)
    with pytest.raises(ValueError, match="MetaWorld's scripted experts take no settings, got gain"):
        from probeflow_eval.demos.experts import base_expert

        base_expert(env, gain=2.0)


def test_multimodal_experts_show_every_scene_in_every_mode():
    from probeflow_eval.demos.collect import CollectConfig, env_seed

    config = CollectConfig("metaworld_mt50", ("reach-wall-v3",), episodes=6, style="wall_detour")
    assert [env_seed(config, e, n_modes=2) for e in range(6)] == [100_000, 100_000, 100_001, 100_001, 100_002, 100_002]
    assert len({env_seed(config, e) for e in range(6)}) == 6  # one mode: every episode a new scene


def test_first_scene_moves_demos_off_the_evaluation_scenes():
    from probeflow_eval.demos.collect import CollectConfig, env_seed

    config = CollectConfig("libero_object", ("t",), episodes=4, style="scripted", first_scene=10)
    assert [env_seed(config, e) % 50 for e in range(4)] == [10, 11, 12, 13]  # LIBERO: init state = seed % 50
    with pytest.raises(ValueError, match=r"first_scene must be an int in 0..9000, got -1"):
        CollectConfig("metaworld_mt50", ("reach-v3",), first_scene=-1)


def test_expert_table_counts_success_per_task_and_mode(tmp_path):
    from typer.testing import CliRunner

    from probeflow_eval.cli import app

    write_task_demos(tmp_path / "d", small_demos())
    write_meta(
        tmp_path / "d", {"suite": "toy", "tasks": ["toy"], "state_dim": 2, "action_dim": 1, "expert_style": "two"}
    )
    res = CliRunner().invoke(app, ["report", "experts", str(tmp_path / "d"), "--out", str(tmp_path / "e.md")])
    assert res.exit_code == 0, res.output
    text = (tmp_path / "e.md").read_text()
    assert "| `d` | `two` | toy | 2 | 1/2 (50%) | mode 0: 1/1, mode 1: 0/1 |" in text
    assert "**1/2 (50.0%)**" in text and "probeflow-eval report experts" in text
    res = CliRunner().invoke(app, ["report", "experts", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "no meta.json" in res.stderr


@pytest.mark.sim
def test_parallel_collection_gives_the_same_dataset(tmp_path):
    pytest.importorskip("metaworld")
    from probeflow_eval.demos.collect import CollectConfig, collect

    config = CollectConfig(
        "metaworld_mt50", ("reach-v3", "push-v3"), episodes=2, style="scripted", max_episode_steps=60
    )
    one = collect(config, tmp_path / "one", progress=False)
    two = collect(config, tmp_path / "two", progress=False, workers=2)
    assert one == two and list(one) == ["reach-v3", "push-v3"]
    a, b = load_dataset(tmp_path / "one"), load_dataset(tmp_path / "two")
    for task in config.tasks:
        assert np.array_equal(a.tasks[task].state, b.tasks[task].state)
        assert np.array_equal(a.tasks[task].action, b.tasks[task].action)
    with pytest.raises(ValueError, match=r"workers must be an int in 1..256, got 0"):
        collect(config, tmp_path / "zero", workers=0)
    assert not (tmp_path / "zero").exists()


@pytest.mark.sim
@pytest.mark.slow  # a LIBERO build: 4.5-5.3 s on 2 CPU cores
def test_collection_records_the_state_layout_where_the_env_names_it(tmp_path):
    pytest.importorskip("libero")
    from probeflow_eval.demos.collect import CollectConfig, collect
    from probeflow_eval.envs.libero import TASKS

    task = TASKS["libero_object"][0]
    collect(
        CollectConfig("libero_object", (task,), episodes=1, style="scripted", max_episode_steps=3),
        tmp_path,
        progress=False,
    )
    meta = load_dataset(tmp_path).meta
    layout = meta["state_layout"][task]
    assert layout[0] == ["robot0_eef_pos", 3] and sum(w for _, w in layout) == meta["state_dim"]
