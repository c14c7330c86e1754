"""The positive control: a point robot that must thread one of two narrow slots in a wall (numpy, no simulator).

Every bundled MetaWorld and LIBERO policy is solved by a fixed Euler of a few steps, so nothing there shows that
the tool would pick an adaptive schedule where one is better. This suite is built so that one is: its
demonstrations (``demos.experts`` style ``slot_choice``) drive straight up an approach lane, branch left or right
at ``DECISION_Y`` to one of two slots ``SLOT_GAP`` apart, pass it and re-centre. Most action chunks are therefore
unimodal (a straight flow, one or two Euler steps suffice), and the chunks around the branch are bimodal with
modes close enough, in the policy's normalised action space, that the flow commits to one of them late in its
time (about t = 0.3-0.6): a few Euler steps decode a blend of the two lateral moves, which lands on the wall
between the slots. A contact with the wall stops the point for the rest of the episode (a collision stop), so
the few chunks that branch decide the episode. ``reports/solvers/`` measures what this does to each solver.

Geometry (metres of a 1 x 6 m arena, y up): start at ``x ~ U(-START_X, START_X)``, ``y ~ U(START_Y)``; the wall
is the band ``WALL_Y`` with slots of half-width ``SLOT_HALF_WIDTH`` centred at ``x = +-SLOT_GAP / 2``; success is
``y >= GOAL_Y``. An action ``(ax, ay)`` in ``Box(-1, 1)`` moves the point by ``STEP * (ax, ay)``, clipped to the
arena. A step whose path crosses the wall band outside a slot ends at the contact and freezes the point
(``info["crashed"]``). Observations are ``{"state": float32 [x, y]}``; with ``pixels=True`` a top-down image.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from probeflow_eval.envs._options import EnvOptions, check_seed
from probeflow_eval.envs._suite import Suite

#: metres moved per unit action per step
STEP = 0.05
ARENA_X = (-0.5, 0.5)
ARENA_Y = (-3.0, 3.0)
#: starts: x uniform in +-START_X (nearly on the lane, so the lateral position reveals the branch taken)
START_X = 0.01
START_Y = (-2.9, -2.65)
#: where the demonstrations branch towards a slot
DECISION_Y = -0.25
#: the wall band (bottom, top)
WALL_Y = (-0.02, 0.02)
#: slot centres at +-SLOT_GAP / 2
SLOT_GAP = 0.24
SLOT_HALF_WIDTH = 0.03
GOAL_Y = 2.7
#: steps per episode (the demonstrations take about 110)
MAX_EPISODE_STEPS = 160

INSTRUCTIONS = {"two-slots": "pass through either slot in the wall and reach the far side"}

SLOT_CENTRES = (-SLOT_GAP / 2, SLOT_GAP / 2)


def in_slot(x: float) -> bool:
    return any(abs(x - c) <= SLOT_HALF_WIDTH for c in SLOT_CENTRES)


def move(position: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, bool]:
    """One step of the kinematics: ``(new position, crashed)``; a crash ends at the wall's face."""
    target = position + STEP * np.clip(action, -1.0, 1.0)
    target = np.array([np.clip(target[0], *ARENA_X), np.clip(target[1], *ARENA_Y)])
    (x0, y0), (x1, y1) = position, target
    lo, hi = WALL_Y
    # The path meets the band where its y range overlaps [lo, hi]; it is clear only if x is in a slot
    # throughout that overlap (x is linear in y along the step, so its two ends decide).
    ya, yb = max(min(y0, y1), lo), min(max(y0, y1), hi)
    if ya > yb:
        return target, False
    if abs(y1 - y0) < 1e-12:
        xs = (x0, x1)
    else:
        xs = tuple(x0 + (x1 - x0) * (y - y0) / (y1 - y0) for y in (ya, yb))
    if all(in_slot(x) for x in xs) and _same_slot(*xs):
        return target, False
    face = lo if y0 < lo else hi if y0 > hi else y0
    fraction = 0.0 if abs(y1 - y0) < 1e-12 else (face - y0) / (y1 - y0)
    return np.array([x0 + (x1 - x0) * fraction, face]), True


def _same_slot(xa: float, xb: float) -> bool:
    return any(abs(xa - c) <= SLOT_HALF_WIDTH and abs(xb - c) <= SLOT_HALF_WIDTH for c in SLOT_CENTRES)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SlotsOptions(EnvOptions):
    """The shared options only (``pixels`` renders a top-down image of the arena)."""


class SlotsSuite(Suite):
    """``slots``: one task, ``two-slots``, the positive control for adaptive step counts."""

    name = "slots"
    Options = SlotsOptions
    #: a 20 Hz controller (LIBERO's rate): 1 m/s at full action
    control_period_s = 0.05
    instructions = INSTRUCTIONS
    max_episode_steps = MAX_EPISODE_STEPS

    def _make(self, task: str, seed: int | None, options: SlotsOptions) -> SlotsEnv:
        return SlotsEnv(task, options, seed=seed)


class SlotsEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """The ``two-slots`` arena. ``reset(seed=s)`` fixes the start; seedless resets continue the env's own RNG."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    suite = SlotsSuite.name
    state_layout = (("position", 2),)

    def __init__(self, task: str, options: SlotsOptions | None = None, *, seed: int | None = None) -> None:
        SlotsSuite().check_task(task)
        options = SlotsOptions() if options is None else options
        check_seed(seed)
        self.task, self.options = task, options
        self.instruction = options.instruction or INSTRUCTIONS[task]
        self.render_mode = options.render_mode
        self.control_period_s = SlotsSuite.control_period_s
        self._default_seed = None if seed is None else int(seed)
        self._reset_once = False
        self.position = np.zeros(2)
        self.crashed = False
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        low = np.array([ARENA_X[0], ARENA_Y[0]], np.float32)
        high = np.array([ARENA_X[1], ARENA_Y[1]], np.float32)
        entries: dict[str, spaces.Space] = {"state": spaces.Box(low, high, dtype=np.float32)}
        if options.pixels:
            entries["pixels"] = spaces.Box(0, 255, (*options.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict(entries)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if options:
            raise ValueError(f"SlotsEnv.reset takes no options, got {options!r}")
        if seed is None and not self._reset_once:
            seed = self._default_seed
        super().reset(seed=seed)
        self._reset_once = True
        self.position = np.array([self.np_random.uniform(-START_X, START_X), self.np_random.uniform(*START_Y)])
        self.crashed = False
        return self._observe(), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if not self.crashed:
            self.position, self.crashed = move(self.position, np.asarray(action, dtype=np.float64))
        info = self._info()
        return self._observe(), float(info["is_success"]), False, False, info

    def _info(self) -> dict[str, Any]:
        success = bool(self.position[1] >= GOAL_Y and not self.crashed)
        return {"is_success": success, "crashed": self.crashed, "instruction": self.instruction}

    def _observe(self) -> dict[str, np.ndarray]:
        obs = {"state": self.position.astype(np.float32)}
        if self.options.pixels:
            obs["pixels"] = self._draw()
        return obs

    def _draw(self) -> np.ndarray:
        """A top-down image: white floor, grey wall with its two slots, green goal line, the point in blue
        (red once crashed)."""
        height, width = self.options.image_size
        image = np.full((height, width, 3), 255, np.uint8)
        xs = np.linspace(*ARENA_X, width)
        ys = np.linspace(ARENA_Y[1], ARENA_Y[0], height)  # row 0 is the top of the arena

        half_pixel = (ARENA_Y[1] - ARENA_Y[0]) / (2 * height)

        def rows(y0: float, y1: float) -> np.ndarray:  # at least one pixel row, however small the image
            return (ys >= y0 - half_pixel) & (ys <= y1 + half_pixel)

        wall_rows = rows(WALL_Y[0] - 0.01, WALL_Y[1] + 0.01)
        wall_cols = ~np.array([in_slot(x) for x in xs])
        image[np.ix_(wall_rows, wall_cols)] = (90, 90, 90)
        image[rows(GOAL_Y - 0.01, GOAL_Y + 0.01)] = (60, 170, 60)
        dx, dy = xs[:, None] - self.position[0], ys[None, :] - self.position[1]
        disk = ((dx**2 + dy**2) <= max(0.03, 2 * half_pixel) ** 2).T
        image[disk] = (200, 40, 40) if self.crashed else (40, 80, 200)
        return image

    def render(self) -> np.ndarray | None:
        return None if self.render_mode is None else self._draw()
