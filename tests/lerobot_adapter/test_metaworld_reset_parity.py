"""lerobot-eval's second MetaWorld episode is our ``--seeds 1`` episode 1, on an env that ran an episode before.

lerobot-eval at batch 1 resets one ``MetaworldEnv`` with seed ``1000 + e`` for episode ``e``; our worker reuses
one env per task and resets it with ``episode_seed(1, e)``. ``test_protocol_parity.py`` checks the first reset of
a fresh env (and LIBERO's second episode); this checks MetaWorld's second, after four steps of a first episode on
both sides, where the scene comes from the seed and nothing may carry over from the episode before.
"""

from __future__ import annotations

import numpy as np
import pytest
from lerobot_envs import METAWORLD, lerobot_env

from probeflow_eval.envs import make_env
from probeflow_eval.envs.protocols import get_protocol
from probeflow_eval.run.episode import episode_seed

pytestmark = pytest.mark.sim
TASK = "push-v3"


def _sim_state(sim) -> np.ndarray:
    """Everything MetaWorld's next step depends on: joints, velocities and the mocap target of the hand."""
    return np.concatenate([sim.data.qpos, sim.data.qvel, sim.data.mocap_pos.ravel()])


def test_lerobot_evals_second_metaworld_episode_is_our_seed_1_episode_1():
    from lerobot.sim.integrations.metaworld import canonical_observation

    actions = np.random.default_rng(0).uniform(-1, 1, (5, 4)).astype(np.float32)
    theirs = lerobot_env(METAWORLD, TASK)
    options = get_protocol("lerobot").env_options(METAWORLD, TASK, {"pixels": True, "camera": "corner2"},
                                                  any_image_size=True)  # fmt: skip
    ours = make_env(METAWORLD, TASK, **options)
    try:
        theirs.reset(seed=1000)
        ours.reset(seed=episode_seed(1, 0))
        for action in actions[:4]:  # the first episode, cut short
            theirs.step(action)
            ours.step(action)
        end_of_first = _sim_state(ours.unwrapped._sim).copy()
        t_obs = canonical_observation(theirs.reset(seed=1001)[0])  # lerobot-eval's episode 1
        o_obs, _ = ours.reset(seed=episode_seed(1, 1))
        o_state = _sim_state(ours.unwrapped._sim)
        np.testing.assert_allclose(o_state, _sim_state(theirs._env), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(t_obs["observation.state"], o_obs["state"][:4])
        assert np.abs(o_state - end_of_first).max() > 1e-3  # the reset put the scene back
        t_obs = canonical_observation(theirs.step(actions[4])[0])
        o_obs, *_ = ours.step(actions[4])
        np.testing.assert_array_equal(t_obs["observation.image"], o_obs["pixels"])  # after a step: every pixel
        np.testing.assert_array_equal(t_obs["observation.state"], o_obs["state"][:4])
    finally:
        theirs.close()
        ours.close()
