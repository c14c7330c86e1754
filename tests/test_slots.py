"""The positive-control suite ``slots``: its kinematics, its experts, and the property it exists for."""

from __future__ import annotations

import numpy as np
import pytest

from probeflow_eval.demos.experts import make_expert
from probeflow_eval.envs import make_env, slots


def episode(env, act, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(act(obs["state"]))
        steps += 1
        if terminated or truncated:
            return {**info, "steps": steps, "position": obs["state"]}


@pytest.mark.parametrize(
    ("x", "clear"),
    [(slots.SLOT_CENTRES[0], True), (slots.SLOT_CENTRES[1], True), (0.0, False), (0.2, False), (-0.2, False)],
)
def test_a_step_through_the_wall_is_clear_only_inside_a_slot(x, clear):
    position, crashed = slots.move(np.array([x, -0.04]), np.array([0.0, 1.0]))
    assert crashed is not clear
    expected_y = 0.01 if clear else slots.WALL_Y[0]  # a crash stops at the wall's face
    assert position[1] == pytest.approx(expected_y)


def test_a_diagonal_step_that_leaves_the_slot_inside_the_band_crashes():
    start = np.array([slots.SLOT_CENTRES[1], -0.03])
    # 0.05 m sideways while crossing the band: enters inside the slot, leaves it outside
    _, crashed = slots.move(start, np.array([1.0, 1.0]))
    assert crashed
    _, crashed = slots.move(start, np.array([0.2, 1.0]))  # 1 cm sideways: stays inside
    assert not crashed


def test_a_crash_freezes_the_point_and_the_episode_fails():
    env = make_env("slots", "two-slots", seed=0)
    result = episode(env, lambda s: np.array([0.0, 1.0], np.float32), seed=3)  # straight up the lane
    assert result["crashed"] and not result["is_success"]
    assert result["position"][1] == pytest.approx(slots.WALL_Y[0])
    assert result["steps"] == slots.MAX_EPISODE_STEPS  # truncated, never terminated by the crash


@pytest.mark.parametrize("mode", [0, 1])
def test_the_expert_succeeds_through_either_slot(mode):
    env = make_env("slots", "two-slots", seed=0)
    expert = make_expert("slot_choice", env)
    sides = set()
    for seed in range(mode, 12, 2):
        obs, _ = env.reset(seed=seed)
        expert.reset(obs["state"], episode=seed)
        crossings: list[float] = []

        def act(state, crossings=crossings):
            if abs(state[1]) < 0.03:
                crossings.append(float(state[0]))
            return expert.get_action(state)

        result = episode(env, act, seed)
        assert result["is_success"] and not result["crashed"]
        assert result["steps"] < 130
        sides.update(np.sign(crossings))
    assert sides == {-1.0 if mode == 0 else 1.0}  # the mode picks the slot


def test_the_average_of_the_two_modes_hits_the_wall_between_the_slots():
    env = make_env("slots", "two-slots", seed=0)
    expert = make_expert("slot_choice", env)
    left, right = expert.bases
    for seed in range(10):
        result = episode(env, lambda s: (left.get_action(s) + right.get_action(s)) / 2, seed)
        assert result["crashed"] and not result["is_success"]
        assert abs(result["position"][0]) < slots.SLOT_GAP / 2 - slots.SLOT_HALF_WIDTH


def test_the_scripted_expert_takes_the_slot_on_its_side():
    env = make_env("slots", "two-slots", seed=0)
    expert = make_expert("scripted", env)
    assert expert.base.target(-0.005) == slots.SLOT_CENTRES[0]
    assert expert.base.target(0.005) == slots.SLOT_CENTRES[1]


def test_slot_choice_is_refused_on_another_suite():
    class Other:
        class unwrapped:  # noqa: N801 - stands in for env.unwrapped
            suite, task = "metaworld_mt50", "reach-v3"

    with pytest.raises(ValueError, match="'slots' suite"):
        make_expert("slot_choice", Other())


def test_pixels_draw_the_wall_with_its_slots_and_the_point():
    env = make_env("slots", "two-slots", seed=0, pixels=True, image_size=(96, 64), render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    image = obs["pixels"]
    assert image.shape == (96, 64, 3) and image.dtype == np.uint8
    wall_row = image[int((slots.ARENA_Y[1] - 0.0) / (slots.ARENA_Y[1] - slots.ARENA_Y[0]) * 95)]
    grey = (wall_row == 90).all(axis=1)
    assert 0 < grey.sum() < 64  # the wall, with gaps
    assert not grey[int((slots.SLOT_CENTRES[1] + 0.5) * 63)]  # a slot is open
    assert (image == (40, 80, 200)).all(axis=2).any()  # the point
    assert np.array_equal(env.render(), image)
