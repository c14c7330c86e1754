"""One short episode through lerobot-eval 0.7.1's own ``eval_policy`` / ``rollout()`` and through ``probeflow-eval
run --protocol lerobot``: the same steps and the same actions, chunk after chunk.

Both sides run the tiny random-weight SmolVLA on the same scene (LeRobot's seed 1000 is our ``--seeds 1``
episode 0) with the same noise (``lerobot_harness.SameNoise``) and its own Euler steps; the episode is cut at
``MAX_STEPS`` (two chunks of ``n_action_steps`` 8): LeRobot's ``max_episode_steps``, our ``--max-steps``. Our run
is the CLI in this process (one worker: the serial backend), with ``lerobot_harness.recording`` in place of
``run_episode``, which the worker imports when each episode starts.

Closed loop, each side steps its env with its own actions; replayed, ours steps with LeRobot's, so from the
second chunk on its policy sees what LeRobot's saw and only the policy's own arithmetic is left to differ.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot_envs import METAWORLD
from lerobot_harness import Episode, read_recorded, recording, run_command, run_lerobot
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.envs.libero import TASKS

pytestmark = [pytest.mark.sim, pytest.mark.slow]
MAX_STEPS = 16
CASES = [("libero_object", TASKS["libero_object"][0]), (METAWORLD, "push-v3")]
IDS = ["libero_object-0", "metaworld-push-v3"]
#: the policy alone (the same observation and noise): float32 rounding between LeRobot's Euler loop and ours.
#: Measured on the first chunk: 1.8e-6 (LIBERO), 1.7e-6 (MetaWorld); replayed, every chunk: <= 1.8e-6
POLICY_TOL = 1e-5
#: later chunks in closed loop: the first chunk's ~2e-6 action differences move the arm by as much, which moves
#: an edge in LIBERO's wrist image by a pixel (step 8: 519 of 388800 values, up to 49/255; agentview 38, 1/255)
#: and the random-weight network answers with actions up to 9.8e-5 apart (MetaWorld, 5 values of 1 to 3/255:
#: 1.8e-6). The feedback of the sim, not either evaluator: replayed, the images are identical and the actions
#: within POLICY_TOL. 10x the largest measured (the amplification depends on the CPU's float rounding).
FEEDBACK_TOL = 1e-3


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def lerobot_episode(request, checkpoints, metaworld_smolvla):
    """(suite, task, checkpoint, chunk length, LeRobot's episode 0 of the task, cut at ``MAX_STEPS``)."""
    suite, task = request.param
    ckpt = metaworld_smolvla if suite == METAWORLD else checkpoints["smolvla"]
    chunk = json.loads((ckpt / "config.json").read_text())["n_action_steps"]
    threads = torch.get_num_threads()
    try:
        [theirs] = run_lerobot(ckpt, suite, [task], episodes=1, max_steps=MAX_STEPS)
    finally:
        torch.set_num_threads(threads)  # run_lerobot, like our workers, sets one thread
    assert theirs.episode == 0 and len(theirs.actions) == MAX_STEPS  # a random policy runs to the cut
    return suite, task, ckpt, chunk, theirs


@pytest.fixture
def restore_threads():
    """Our worker sets torch to one thread (set_single_thread); put it back for the next test."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _ours(ckpt, suite, task, tmp_path, monkeypatch, replay=None) -> Episode:
    """``probeflow-eval run`` of the episode in this process: the actions ``policy.act`` returned."""
    from probeflow_eval.run import episode

    actions = tmp_path / "actions.jsonl"
    monkeypatch.setattr(episode, "run_episode", recording(episode.run_episode, actions, replay))
    argv = run_command(ckpt, suite, [task], episodes=1, max_steps=MAX_STEPS, out=tmp_path / "run")
    result = CliRunner().invoke(app, [*argv, "--workers", "1"])
    assert result.exit_code == 0, result.output
    [recorded] = read_recorded(actions)
    assert (recorded.task, recorded.episode) == (task, 0)
    return recorded


def _per_chunk(mine: np.ndarray, theirs: np.ndarray, chunk: int) -> list[float]:
    """The largest absolute action difference in each chunk of ``chunk`` steps."""
    diff = np.abs(mine - theirs).max(axis=1)
    return [float(diff[i : i + chunk].max()) for i in range(0, len(diff), chunk)]


def test_an_episode_sends_the_env_the_actions_lerobot_eval_sends(
    lerobot_episode, tmp_path, monkeypatch, restore_threads
):
    """Closed loop: as many steps, the first chunk to ``POLICY_TOL``, the second to ``FEEDBACK_TOL``."""
    suite, task, ckpt, chunk, theirs = lerobot_episode
    mine = _ours(ckpt, suite, task, tmp_path, monkeypatch)
    assert mine.actions.shape == theirs.actions.shape
    per_chunk = _per_chunk(mine.actions, theirs.actions, chunk)
    assert len(per_chunk) == 2 and per_chunk[0] <= POLICY_TOL, per_chunk
    assert max(per_chunk) <= FEEDBACK_TOL, per_chunk


def test_on_lerobot_evals_actions_every_chunk_is_lerobot_evals(lerobot_episode, tmp_path, monkeypatch, restore_threads):
    """Our env stepped with LeRobot's actions: every chunk our policy computes, the second included (its
    observations after 8 steps, the chunk boundary, the queue), is LeRobot's to ``POLICY_TOL``."""
    suite, task, ckpt, chunk, theirs = lerobot_episode
    mine = _ours(ckpt, suite, task, tmp_path, monkeypatch, replay=theirs.actions)
    assert mine.actions.shape == theirs.actions.shape
    per_chunk = _per_chunk(mine.actions, theirs.actions, chunk)
    assert len(per_chunk) == 2 and max(per_chunk) <= POLICY_TOL, per_chunk
