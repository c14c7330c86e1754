"""Our ``eval_info/<solver>.json`` is lerobot-eval 0.7.1's ``eval_info.json`` on the same episodes: the same keys
at every level and the same numbers (rewards, successes, seeds, counts, rates, Wilson intervals), the aggregation
on LeRobot's side done by LeRobot's own ``eval_policy_all`` (its per-task, per-group and overall code).

LeRobot's side runs first, closed loop, on its own ``MetaworldEnv`` s (two tasks, two episodes each, cut at
``MAX_STEPS``), grouped as ``probeflow_eval.results.eval_info.lerobot_tasks`` names them; then ``probeflow-eval
run --protocol lerobot`` runs the same episodes with each env stepped by the actions LeRobot's evaluator sent
(``lerobot_harness.recording``'s replay), so both sides see the same trajectories and only the bookkeeping is
left to differ. The run writes ``eval_info/`` itself, as every run under ``--protocol lerobot`` does."""

from __future__ import annotations

import json
import math

import lerobot_envs
import pytest
import torch
from lerobot_envs import METAWORLD
from lerobot_harness import START_SEED, SameNoise, lerobot_policy, recorded_rollouts, recording, run_command
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.results.eval_info import lerobot_tasks

pytestmark = [pytest.mark.sim, pytest.mark.slow]
TASKS = ["push-v3", "reach-v3"]
EPISODES, MAX_STEPS = 2, 16
TIMINGS = ("eval_s", "eval_ep_s")  #: wall clocks: present on both sides, never equal
#: lerobot-eval's vector env hands rewards over as float32 (``LocalVectorEnv``: ``np.array(..., dtype=np.float32)``)
#: and sums them in float32; ours are the simulator's float64. Measured: 6e-8 relative on a 16-step sum.
FLOAT32 = 1e-6


def _lerobot_eval_info(ckpt):
    """``eval_policy_all`` as ``eval_main`` calls it, and the actions each episode sent its env."""
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from lerobot.utils.random_utils import set_seed

    named = lerobot_tasks(METAWORLD, TASKS)
    envs: dict = {}
    for group, task_id, task in named:
        envs.setdefault(group, {})[task_id] = lerobot_envs.vector_env(METAWORLD, task)
    built = lerobot_policy(ckpt, lerobot_envs.env_config(METAWORLD, TASKS[0]), envs[named[0][0]][named[0][1]])
    noise, batches = SameNoise(), []
    built["policy"].model.sample_noise = noise
    set_seed(START_SEED)
    with recorded_rollouts(noise, batches), torch.no_grad():
        info = eval_policy_all(envs=envs, **built, n_episodes=EPISODES, start_seed=START_SEED,
                               max_episode_steps=MAX_STEPS)  # fmt: skip
    actions = {}
    for k, (seeds, ret, _) in enumerate(batches):  # one rollout per episode (batch 1), task by task
        _, _, task = named[k // EPISODES]
        steps = int(torch.argmax(ret["done"][0].to(int))) + 1
        actions[task, seeds[0] - START_SEED] = ret["action"][0, :steps].numpy()
    return json.loads(json.dumps(info)), actions


def _same(mine, theirs, where="eval_info"):
    """Every key of ``theirs`` in ``mine`` and no other, every value equal (floats to rounding)."""
    if isinstance(theirs, dict):
        assert isinstance(mine, dict) and set(mine) == set(theirs), (where, sorted(mine), sorted(theirs))
        for key in theirs:
            if key in TIMINGS:
                assert mine[key] > 0 and theirs[key] > 0, where
            else:
                _same(mine[key], theirs[key], f"{where}.{key}")
    elif isinstance(theirs, list):
        assert isinstance(mine, list) and len(mine) == len(theirs), (where, mine, theirs)
        for i, (a, b) in enumerate(zip(mine, theirs)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(theirs, float) and not isinstance(mine, bool):
        assert math.isclose(mine, theirs, rel_tol=FLOAT32, abs_tol=1e-12), (where, mine, theirs)
    else:
        assert mine == theirs and type(mine) is type(theirs), (where, mine, theirs)


def test_our_eval_info_is_lerobot_evals_on_the_same_episodes(metaworld_smolvla, tmp_path, monkeypatch):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as our workers and run_lerobot
    try:
        theirs, actions = _lerobot_eval_info(metaworld_smolvla)
        from probeflow_eval.run import episode

        original = episode.run_episode

        def replayed(env, policy, **kwargs):
            play = recording(original, tmp_path / "actions.jsonl", actions[kwargs["task"], kwargs["episode"]])
            return play(env, policy, **kwargs)

        monkeypatch.setattr(episode, "run_episode", replayed)
        argv = run_command(metaworld_smolvla, METAWORLD, TASKS, episodes=EPISODES, max_steps=MAX_STEPS,
                           out=tmp_path / "run")  # fmt: skip
        res = CliRunner().invoke(app, [*argv, "--workers", "1"])
    finally:
        torch.set_num_threads(threads)
    assert res.exit_code == 0, res.output
    [path] = (tmp_path / "run" / "eval_info").iterdir()  # one solver, one file
    mine = json.loads(path.read_text())
    assert theirs["overall"]["n_episodes"] == len(TASKS) * EPISODES
    assert all(e["sum_reward"] != 0 for t in theirs["per_task"] for e in t["metrics"]["per_episode"])  # rewards
    _same(mine, theirs)
