"""The LIBERO suites and robosuite_tasks: task lists, the LIBERO protocol, init states, fixtures, pixels, errors.

What every suite promises (env checker, seeding, clipping, truncation, option errors) is in test_env_contract.py.
Each simulator env is built once per module (a LIBERO build takes 1-4 s on a 2-core CPU).
"""

from __future__ import annotations

import contextlib
import io
import sys

import numpy as np
import pytest

from probeflow_eval.envs import MissingDependencyError, get_suite, list_suites, list_tasks, make_env

LIBERO = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
SUITES = (*LIBERO, "robosuite_tasks")
SIZES = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
ACTIONS = np.random.default_rng(0).uniform(-1.5, 1.5, size=(30, 7)).astype(np.float32)  # some out of the box
DRAWER = "open_the_middle_drawer_of_the_cabinet"  # libero_goal; LIBERO calls it open below -0.14 m


def _sim_module(suite: str) -> str:
    return "robosuite" if suite == "robosuite_tasks" else "libero"


def rollout(env, seed: int | None, actions=ACTIONS) -> np.ndarray:
    """States from reset(seed) through a fixed action sequence, stacked."""
    obs, _ = env.reset(seed=seed)
    states = [obs["state"]]
    for action in actions:
        obs, *_ = env.step(action)
        states.append(obs["state"])
    return np.stack(states)


# ---- suite layer (no simulator needed beyond gymnasium) -------------------------------------------------------


def test_registry_lists_the_suites():
    assert set(SUITES) <= set(list_suites())


def test_list_tasks_sizes():
    pytest.importorskip("gymnasium")
    assert {s: len(list_tasks(s)) for s in LIBERO} == SIZES
    assert list_tasks("robosuite_tasks") == ["Lift", "Stack", "PickPlaceCan", "NutAssemblySquare", "Door"]
    for suite in SUITES:
        assert len(set(list_tasks(suite))) == len(list_tasks(suite))


def test_task_names_and_instructions_match_installed_libero():
    pytest.importorskip("libero")
    from libero.libero import benchmark

    for suite in LIBERO:
        with contextlib.redirect_stdout(io.StringIO()):
            tasks = benchmark.get_benchmark_dict()[suite]().tasks
        assert list_tasks(suite) == [t.name for t in tasks]
        assert [get_suite(suite).instruction(t.name) for t in tasks] == [t.language for t in tasks]


def test_robosuite_task_names_are_robosuite_envs():
    robosuite = pytest.importorskip("robosuite")
    assert set(list_tasks("robosuite_tasks")) <= set(robosuite.ALL_ENVIRONMENTS)


def test_unknown_task_suggests_the_close_one():
    pytest.importorskip("gymnasium")
    with pytest.raises(ValueError, match=r"did you mean 'put_the_bowl_on_the_stove'"):
        make_env("libero_goal", "put_the_bowl_on_the_stov")
    with pytest.raises(ValueError, match=r"did you mean 'Lift'"):
        make_env("robosuite_tasks", "lift")


@pytest.mark.parametrize("suite, task", [("libero_goal", DRAWER), ("robosuite_tasks", "Lift")])
@pytest.mark.parametrize(
    "options, match",
    [
        ({"camera": "agentview"}, "unknown option"),
        ({"settle_steps": -1}, "settle_steps"),
        ({"pixels_wrist": 1}, "pixels_wrist"),
    ],
)
def test_bad_robosuite_options_are_errors(suite, task, options, match):
    pytest.importorskip("gymnasium")  # options are checked before any simulator is imported
    with pytest.raises(ValueError, match=match):
        make_env(suite, task, **options)


@pytest.mark.parametrize("suite, task", [("libero_goal", DRAWER), ("robosuite_tasks", "Lift")])
def test_missing_simulator_names_the_extra(monkeypatch, suite, task):
    pytest.importorskip("gymnasium")
    monkeypatch.setitem(sys.modules, _sim_module(suite), None)  # makes the import fail
    with pytest.raises(MissingDependencyError, match=r"pip install 'probeflow-eval\[libero\]'"):
        make_env(suite, task)


def test_libero_and_robosuite_options_differ_only_in_their_settle_steps():
    pytest.importorskip("gymnasium")
    from probeflow_eval.envs._robosuite import RobosuiteOptions
    from probeflow_eval.envs.libero import LiberoOptions

    assert get_suite("libero_goal").Options is LiberoOptions
    assert get_suite("robosuite_tasks").Options is RobosuiteOptions
    assert list(LiberoOptions.docs()) == list(RobosuiteOptions.docs())
    assert (LiberoOptions().settle_steps, RobosuiteOptions().settle_steps) == (10, 0)
    assert {s: get_suite(s).parse_options().max_episode_steps for s in SUITES} == {
        "libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400,
        "robosuite_tasks": 400,
    }  # fmt: skip


def test_instruction_drops_the_scene_prefix():
    pytest.importorskip("gymnasium")
    from probeflow_eval.envs.libero import instruction_of

    assert instruction_of("KITCHEN_SCENE10_close_the_top_drawer") == "close the top drawer"
    assert instruction_of("LIVING_ROOM_SCENE2_put_both_x_in_y") == "put both x in y"
    assert instruction_of("put_the_bowl_on_the_stove") == "put the bowl on the stove"


# ---- the simulators ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def envs():
    """suite -> its first task's env with default options, built on first use (``env_of``), closed at the end."""
    built: dict[str, object] = {}
    yield built
    for env in built.values():
        env.close()


def env_of(envs, suite: str):
    pytest.importorskip(_sim_module(suite))
    if suite not in envs:
        envs[suite] = make_env(suite, list_tasks(suite)[0])
    return envs[suite]


#: One LIBERO suite of each kind of scene used below, and robosuite's own tasks (the layout code is shared).
_LAYOUT_SUITES = ("libero_spatial", "libero_goal", "libero_10", "robosuite_tasks")


@pytest.mark.sim
@pytest.mark.parametrize("suite", _LAYOUT_SUITES)
def test_state_layout_names_the_state(envs, suite):
    env = env_of(envs, suite)
    obs, _ = env.reset(seed=1)
    layout = env.unwrapped.state_layout
    assert obs["state"].shape == (sum(n for _, n in layout),)
    assert [k for k, _ in layout[:3]] == ["robot0_eef_pos", "robot0_eef_axis_angle", "robot0_gripper_qpos"]
    assert env.action_space.shape == (7,)
    assert len(env.unwrapped._robosuite.step(np.zeros(7))) == 4  # robosuite's own 4-tuple, made Gymnasium's 5


@pytest.mark.sim
@pytest.mark.parametrize("suite", ["libero_spatial", "libero_goal", "robosuite_tasks"])
def test_same_seed_same_fixture_placement(envs, suite):
    """Fixtures are placed through the model's body_pos, not the state (that the states repeat is the contract's)."""
    env = env_of(envs, suite)
    model = env.unwrapped._robosuite.sim.model
    np.random.seed(1)
    env.reset(seed=3)
    layout = model.body_pos.copy()
    rollout(env, seed=4, actions=-ACTIONS[:10])  # an episode in between must leave no trace
    np.random.seed(2)  # nor may numpy's global RNG matter
    env.reset(seed=3)
    np.testing.assert_array_equal(layout, model.body_pos)


@pytest.mark.sim
@pytest.mark.parametrize("suite", ["libero_spatial", "libero_10"])
def test_seed_picks_the_init_state(envs, suite):
    env = env_of(envs, suite)
    (a, info_a), (b, info_b) = env.reset(seed=10), env.reset(seed=11)
    assert not np.array_equal(a["state"][8:], b["state"][8:]), "object poses"
    assert (info_a["init_state"], info_b["init_state"]) == (10, 11)
    assert env.reset(seed=61)[1]["init_state"] == 11  # seed s uses init state s % 50


@pytest.mark.sim
def test_seedless_resets_walk_through_the_init_states(envs):
    env = env_of(envs, "libero_spatial")
    starts = [env.reset(seed=48)] + [env.reset() for _ in range(2)]
    assert [info["init_state"] for _, info in starts] == [48, 49, 0]


@pytest.mark.sim
def test_bad_reset_seed_is_a_value_error(envs):
    """robosuite-based envs check reset's seed themselves (MetaWorld's leaves it to Gymnasium, another error)."""
    env = env_of(envs, "robosuite_tasks")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)


@pytest.fixture(scope="module")
def drawer():
    """libero_goal's drawer task, 10 policy steps, no settling."""
    pytest.importorskip("libero")
    env = make_env("libero_goal", DRAWER, max_episode_steps=10, settle_steps=0)
    yield env
    env.close()


@pytest.mark.sim
def test_settle_steps_are_no_op_steps_before_the_episode(drawer, envs):
    settled = env_of(envs, "libero_goal")  # the same task, with the default 10 settle steps
    assert settled.unwrapped.task == drawer.unwrapped.task and settled.unwrapped.options.settle_steps == 10
    obs, _ = drawer.reset(seed=0)
    for _ in range(10):
        moved, *_ = drawer.step(np.array([0, 0, 0, 0, 0, 0, -1], np.float32))
    assert not np.array_equal(obs["state"], moved["state"]), "objects settle"
    np.testing.assert_array_equal(moved["state"], settled.reset(seed=0)[0]["state"])


def _open_drawer(env) -> None:
    sim = env.unwrapped._robosuite.sim
    sim.data.qpos[sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")] = -0.16
    sim.forward()


@pytest.mark.sim
def test_libero_success_ends_the_episode(drawer):
    _, info = drawer.reset(seed=0)
    assert info["is_success"] is False
    _open_drawer(drawer)
    _, reward, terminated, truncated, info = drawer.step(np.zeros(7, np.float32))
    assert info["is_success"] is True and terminated is True and truncated is False and reward == 1.0


@pytest.mark.sim
def test_without_terminate_on_success_the_episode_goes_on():
    pytest.importorskip("robosuite")
    env = make_env("robosuite_tasks", "Lift", terminate_on_success=False, max_episode_steps=3)
    try:
        env.reset(seed=0)
        sim = env.unwrapped._robosuite.sim
        cube = sim.model.get_joint_qpos_addr("cube_joint0")[0]
        ends = []
        for _ in range(3):
            sim.data.qpos[cube + 2] += 0.3  # lifted (robosuite's check: 4 cm above the table)
            sim.forward()
            _, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
            ends.append((info["is_success"], terminated, truncated, reward))
        assert ends == [(True, False, False, 1.0), (True, False, False, 1.0), (True, False, True, 1.0)]
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("task", ["Stack", "PickPlaceCan", "NutAssemblySquare", "Door"])
def test_every_robosuite_task_builds_seeds_and_steps(task):
    pytest.importorskip("robosuite")
    env = make_env("robosuite_tasks", task)
    try:
        first = rollout(env, seed=0, actions=ACTIONS[:3])
        rollout(env, seed=1, actions=ACTIONS[:3])
        np.testing.assert_array_equal(first, rollout(env, seed=0, actions=ACTIONS[:3]))
        assert env.observation_space.contains(env.reset(seed=2)[0])
        assert not np.array_equal(first[0], env.reset(seed=1)[0]["state"]), "seeds must change the scene"
    finally:
        env.close()


@pytest.fixture(scope="module")
def pixel_env():
    pytest.importorskip("libero")
    try:
        env = make_env(
            "libero_spatial", list_tasks("libero_spatial")[0], seed=3, pixels=True, pixels_wrist=True,
            image_size=(48, 64), render_mode="rgb_array",
        )  # fmt: skip
    except Exception as err:  # no EGL/OSMesa here: the failure types vary by GL backend
        pytest.skip(f"no offscreen rendering: {err!r}")
    yield env
    env.close()


def _colourfulness(rows: np.ndarray) -> float:
    return float(rows.astype(float).std(axis=-1).mean())


@pytest.mark.sim
@pytest.mark.slow  # 4-9 s with its fixture's build of a rendering env, on 2 CPU cores
def test_pixels_are_upright_uint8_images(pixel_env, envs):
    obs, info = pixel_env.reset()
    assert info["init_state"] == 3, "make_env's seed is the first reset's"
    assert set(obs) == {"state", "pixels", "pixels_wrist"} and pixel_env.observation_space.contains(obs)
    for key in ("pixels", "pixels_wrist"):
        assert obs[key].shape == (48, 64, 3) and obs[key].dtype == np.uint8
    np.testing.assert_array_equal(pixel_env.render(), obs["pixels"])
    # agentview faces the robot over the table: grey wall at the top, the wooden table at the bottom.
    image = obs["pixels"]
    assert _colourfulness(image[:6]) < _colourfulness(image[-6:])
    # MuJoCo reads pixels bottom-up; frames are turned by 180 degrees, as LIBERO's policies are trained on.
    raw = pixel_env.unwrapped._robosuite.sim.render(camera_name="agentview", width=64, height=48)
    np.testing.assert_array_equal(image, raw[::-1, ::-1])
    # The wrist camera looks past the (dark) fingers at the table: the fingers are at the bottom.
    wrist = obs["pixels_wrist"].astype(float)
    assert wrist[-4:].mean() < wrist[:4].mean()
    # Rendering changes nothing else: a fresh env with cameras matches the used one without.
    np.testing.assert_array_equal(obs["state"], env_of(envs, "libero_spatial").reset(seed=3)[0]["state"])
    obs, *_ = pixel_env.step(np.zeros(7, np.float32))
    np.testing.assert_array_equal(pixel_env.render(), obs["pixels"])
