"""The env-suite layer, the shared wrappers and the MetaWorld MT50 wrapper: tasks, groups, options, episode ends.

What every suite promises (env checker, seeding, clipping, truncation, option errors) is in test_env_contract.py.
"""

from __future__ import annotations

import os
import sys
import warnings

import numpy as np
import pytest

from probeflow_eval.envs import MissingDependencyError, get_suite, list_suites, list_tasks, make_env, resolve_tasks

SUITE = "metaworld_mt50"
ACTIONS = np.random.default_rng(0).uniform(-1.5, 1.5, size=(40, 4)).astype(np.float32)  # some out of the box


def _mt50_tasks() -> list[str]:
    try:
        return list_tasks(SUITE)
    except MissingDependencyError:  # collected without the [metaworld] extra; the sim tests skip
        return []


def rollout(env, seed: int | None, actions=ACTIONS) -> np.ndarray:
    """States from reset(seed) through a fixed action sequence, stacked."""
    obs, _ = env.reset(seed=seed)
    states = [obs["state"]]
    for action in actions:
        obs, *_ = env.step(action)
        states.append(obs["state"])
    return np.stack(states)


# ---- suite layer (no simulator needed beyond gymnasium) -------------------------------------------------------


def test_registry_lists_metaworld():
    assert "metaworld_mt50" in list_suites()


def test_list_tasks_has_50_unique_v3_names():
    pytest.importorskip("gymnasium")
    tasks = list_tasks(SUITE)
    assert len(tasks) == len(set(tasks)) == 50
    assert all(t.endswith("-v3") for t in tasks)


def test_task_names_and_mt10_match_installed_metaworld():
    pytest.importorskip("metaworld")
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT10_V3
    from metaworld.policies import ENV_POLICY_MAP

    assert list_tasks(SUITE) == list(ALL_V3_ENVIRONMENTS)
    assert resolve_tasks(SUITE, "mt10") == list(MT10_V3)
    assert set(ENV_POLICY_MAP) == set(list_tasks(SUITE))


def test_difficulty_groups_partition_mt50():
    pytest.importorskip("gymnasium")
    groups = get_suite(SUITE).groups()
    levels = [groups[k] for k in ("easy", "medium", "hard", "very_hard")]
    assert [len(g) for g in levels] == [28, 11, 6, 5]
    assert sorted(sum(levels, [])) == sorted(list_tasks(SUITE))


def test_resolve_tasks():
    pytest.importorskip("gymnasium")
    assert resolve_tasks(SUITE, "all") == list_tasks(SUITE)
    assert resolve_tasks(SUITE, "mt50") == list_tasks(SUITE)
    assert resolve_tasks(SUITE, "very_hard") == get_suite(SUITE).groups()["very_hard"]
    assert resolve_tasks(SUITE, " push-v3 , reach-v3,push-v3") == ["push-v3", "reach-v3"]
    mixed = resolve_tasks(SUITE, "reach-v3,hard")
    assert mixed[0] == "reach-v3" and "assembly-v3" in mixed and len(mixed) == 7


@pytest.mark.parametrize("selection", ["", "  ", "reach-v2", "reach-v3,,push-v3", "MT10"])
def test_resolve_tasks_rejects_bad_selections(selection):
    pytest.importorskip("gymnasium")
    with pytest.raises(ValueError, match="expected|selection"):
        resolve_tasks(SUITE, selection)


def test_unknown_suite_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"metaworld_mt50.*did you mean 'metaworld_mt50'"):
        make_env("metaworld_mt5", "reach-v3")


def test_unknown_task_suggests_the_close_one():
    pytest.importorskip("gymnasium")
    with pytest.raises(ValueError, match=r"did you mean 'reach-v3'"):
        make_env(SUITE, "reach-v2")


def test_bad_camera_is_an_error():
    """The options every suite takes are checked in test_env_contract.py; the camera is MetaWorld's own."""
    pytest.importorskip("gymnasium")
    with pytest.raises(ValueError, match="camera must be one of"):
        make_env(SUITE, "reach-v3", camera="front")


def test_missing_gymnasium_names_the_extra(monkeypatch):
    from probeflow_eval.envs import _suite

    monkeypatch.setattr(_suite, "_loaded", {})  # forget the loaded suite so its loader runs again
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # makes `import gymnasium` fail
    assert "metaworld_mt50" in list_suites()  # listing suites imports no simulator
    with pytest.raises(MissingDependencyError, match=r"pip install 'probeflow-eval\[metaworld\]'"):
        list_tasks(SUITE)


def test_missing_metaworld_names_the_extra(monkeypatch):
    pytest.importorskip("gymnasium")
    monkeypatch.setitem(sys.modules, "metaworld", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'probeflow-eval\[metaworld\]'"):
        make_env(SUITE, "reach-v3")


def test_options_are_normalised_and_checked_where_they_are_built():
    pytest.importorskip("gymnasium")
    from probeflow_eval.envs.metaworld import MetaWorldOptions

    assert MetaWorldOptions(image_size=64).image_size == (64, 64)
    assert MetaWorldOptions(image_size=[48, np.int64(64)]).image_size == (48, 64)
    assert MetaWorldOptions(max_episode_steps=np.int32(7)).max_episode_steps == 7
    with pytest.raises(ValueError, match=r"max_episode_steps must be an int >= 1 \(or None: .*\), got 1.5"):
        MetaWorldOptions(max_episode_steps=1.5)
    with pytest.raises(ValueError, match="camera must be one of corner2, .*, got 'front'"):
        MetaWorldOptions(camera="front")


# ---- the shared wrappers, on a toy adapter (no simulator) ------------------------------------------------------


def _toy_adapter(succeed_at: int = 3):
    """A gymnasium.Env like a suite's adapter: never ends an episode, reports success from step ``succeed_at`` on."""
    import gymnasium as gym
    from gymnasium import spaces

    class Toy(gym.Env):
        instruction = "count to three"
        action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        observation_space = spaces.Dict({"state": spaces.Box(-np.inf, np.inf, (2,), np.float32)})

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t, self.actions = 0, []
            return {"state": np.zeros(2, np.float32)}, {"is_success": False}

        def step(self, action):
            self.t += 1
            self.actions.append(action)
            obs = {"state": np.full(2, self.t, np.float32)}
            return obs, 0.0, False, False, {"is_success": self.t >= succeed_at}

    return Toy()


def test_make_env_stacks_one_wrapper_per_concern():
    pytest.importorskip("gymnasium")
    from gymnasium.wrappers import TimeLimit

    from probeflow_eval.envs._options import EnvOptions
    from probeflow_eval.envs.wrappers import ClipActionToBox, RequireReset, TerminateOnSuccess, wrap

    def layers(env):
        names = []
        while env is not env.unwrapped:
            names.append(type(env))
            env = env.env
        return names

    adapter = _toy_adapter()
    env = wrap(adapter, EnvOptions(max_episode_steps=5))
    assert layers(env) == [RequireReset, TimeLimit, TerminateOnSuccess, ClipActionToBox]
    assert env.unwrapped is adapter and env.instruction == "count to three"
    assert layers(wrap(_toy_adapter(), EnvOptions(max_episode_steps=5, terminate_on_success=False))) == [
        RequireReset, TimeLimit, ClipActionToBox,
    ]  # fmt: skip
    with pytest.raises(ValueError, match="max_episode_steps must be resolved"):
        wrap(_toy_adapter(), EnvOptions())  # None: only the suite knows its own limit


def test_clip_action_to_box_keeps_the_box_and_checks_the_action():
    pytest.importorskip("gymnasium")
    from probeflow_eval.envs.wrappers import ClipActionToBox

    adapter = _toy_adapter()
    env = ClipActionToBox(adapter)
    assert env.action_space == adapter.action_space  # Gymnasium's ClipAction would make it Box(-inf, inf)
    env.reset(seed=0)
    env.step([3.0, -0.5])
    assert adapter.actions[-1].dtype == np.float32
    np.testing.assert_array_equal(adapter.actions[-1], np.array([1.0, -0.5], np.float32))
    for bad, match in ((np.zeros(3), r"shape \(2,\), got \(3,\)"), (np.array([0.0, np.inf]), "finite")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    assert len(adapter.actions) == 1  # a refused action never reaches the sim


def test_terminate_on_success_and_time_limit_end_the_episode():
    pytest.importorskip("gymnasium")
    from gymnasium.error import ResetNeeded

    from probeflow_eval.envs._options import EnvOptions
    from probeflow_eval.envs.wrappers import wrap

    env = wrap(_toy_adapter(succeed_at=3), EnvOptions(max_episode_steps=5))
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(2))
    env.reset(seed=0)
    assert [env.step(np.zeros(2))[2:4] for _ in range(3)] == [(False, False), (False, False), (True, False)]
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(2))
    env = wrap(_toy_adapter(succeed_at=3), EnvOptions(max_episode_steps=4, terminate_on_success=False))
    env.reset(seed=0)
    assert [env.step(np.zeros(2))[2:4] for _ in range(4)] == [(False, False)] * 3 + [(False, True)]
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(2))
    env.reset()
    assert env.step(np.zeros(2))[2:4] == (False, False)  # a reset starts the count again


# ---- the simulator ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("metaworld")
    env = make_env(SUITE, "pick-place-v3", seed=0)
    yield env
    env.close()


@pytest.mark.sim
def test_interface(env):
    """MetaWorld's own shapes and info; what every suite shares is in test_env_contract.py."""
    obs, info = env.reset(seed=1)
    assert obs["state"].shape == (39,) and env.action_space.shape == (4,)
    assert info == {"is_success": False, "instruction": env.instruction}
    assert env.instruction == "pick up the puck and place it at the goal"
    obs, *_ = env.step(np.zeros(4, np.float32))
    assert np.any(obs["state"][-3:] != 0), "the goal must be observable (MT setting)"


@pytest.mark.sim
def test_different_seeds_move_object_and_goal(env):
    a, b = env.reset(seed=10)[0]["state"], env.reset(seed=11)[0]["state"]
    assert not np.array_equal(a[4:7], b[4:7]), "object position"
    assert not np.array_equal(a[-3:], b[-3:]), "goal position"


@pytest.mark.sim
@pytest.mark.parametrize("task", _mt50_tasks())
def test_every_task_builds_seeds_and_steps(task):
    pytest.importorskip("metaworld")
    env = make_env(SUITE, task, max_episode_steps=3)
    try:
        first = rollout(env, seed=0, actions=ACTIONS[:3])
        rollout(env, seed=1, actions=ACTIONS[:3])
        np.testing.assert_array_equal(first, rollout(env, seed=0, actions=ACTIONS[:3]))
        assert env.observation_space.contains(env.reset(seed=2)[0])
        assert not np.array_equal(first[0], env.reset(seed=1)[0]["state"]), "seeds must change the scene"
        assert env.instruction == get_suite(SUITE).instruction(task)
    finally:
        env.close()


def _expert_episode(env, seed: int) -> list[tuple[bool, bool, bool]]:
    from probeflow_eval.envs.metaworld import expert_policy

    policy = expert_policy(env.unwrapped.task)
    obs, _ = env.reset(seed=seed)
    ends, done = [], False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # metaworld's policies warn about their own gains
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.get_action(obs["state"]))
            ends.append((info["is_success"], terminated, truncated))
            done = terminated or truncated
    return ends


@pytest.mark.sim
def test_expert_solves_reach_and_episode_ends_at_success():
    pytest.importorskip("metaworld")
    env = make_env(SUITE, "reach-v3", seed=0)
    try:
        ends = _expert_episode(env, seed=0)
        assert ends[-1] == (True, True, False) and len(ends) < 500
        assert not any(success for success, _, _ in ends[:-1])
    finally:
        env.close()


@pytest.mark.sim
def test_the_adapter_alone_never_ends_an_episode():
    """Ends are the wrappers' job: the adapter steps on past success and past MetaWorld's own 500-step horizon."""
    pytest.importorskip("metaworld")
    from probeflow_eval.envs.metaworld import expert_policy

    env = make_env(SUITE, "reach-v3", seed=0)
    try:
        success_step = len(_expert_episode(env, seed=0))
        adapter, policy = env.unwrapped, expert_policy("reach-v3")
        obs, _ = adapter.reset(seed=0)
        successes = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # metaworld's policies warn about their own gains
            for _ in range(510):
                obs, _, terminated, truncated, info = adapter.step(policy.get_action(obs["state"]))
                assert (terminated, truncated) == (False, False)
                successes.append(info["is_success"])
        assert successes.index(True) == success_step - 1
    finally:
        env.close()


@pytest.mark.sim
def test_without_terminate_on_success_runs_to_the_limit():
    pytest.importorskip("metaworld")
    env = make_env(SUITE, "reach-v3", terminate_on_success=False, max_episode_steps=150)
    try:
        ends = _expert_episode(env, seed=0)
        assert len(ends) == 150 and ends[-1][1:] == (False, True)
        assert any(success for success, _, _ in ends) and not any(term for _, term, _ in ends)
    finally:
        env.close()


def _offscreen_gl_works() -> bool:
    """Whether Gymnasium's MuJoCo renderer (the one metaworld uses) can open an offscreen GL context here."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # as the wrapper does; the renderer reads it when it is built
    import mujoco
    from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
    try:
        OffScreenViewer(model, mujoco.MjData(model), 8, 8).close()
    except Exception:  # no EGL/OSMesa on this machine: the failure types vary by GL backend
        return False
    return True


@pytest.mark.sim
def test_pixels_are_upright_uint8_images():
    pytest.importorskip("metaworld")
    if not _offscreen_gl_works():
        pytest.skip(f"no offscreen rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    env = make_env(SUITE, "reach-v3", seed=0, pixels=True, image_size=(48, 64), render_mode="rgb_array")
    try:
        obs, _ = env.reset()
        assert obs["pixels"].shape == (48, 64, 3) and obs["pixels"].dtype == np.uint8
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(env.render(), obs["pixels"])
        # corner2 looks down on the table: the grey floor/wall is at the top, the wooden table below.
        top, bottom = obs["pixels"][:8].astype(float), obs["pixels"][-8:].astype(float)
        assert top.std(axis=-1).mean() < bottom.std(axis=-1).mean()
    finally:
        env.close()
