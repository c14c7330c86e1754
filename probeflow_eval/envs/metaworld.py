"""MetaWorld MT50 (metaworld 3.x, the ``-v3`` tasks) behind the shared env interface.

Each ``MetaWorldEnv`` builds its MetaWorld env once and reuses it across resets. Scenes are sampled from the
wrapper's own RNG: metaworld ignores ``reset(seed=...)`` and, by default, draws object and goal positions
from numpy's global RNG (Metaworld issues #350 and #555), so we switch on its ``seeded_rand_vec`` path and hand
it our generator on every reset.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from probeflow_eval.envs._options import EnvOptions, check_seed, option
from probeflow_eval.envs._suite import BaseExpert, Suite, import_optional

EXTRA = "metaworld"

#: task -> instruction, in metaworld's own task order (its MT50 one-hot task ids follow this order).
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "put the nut onto the peg",
    "basketball-v3": "dunk the ball into the basket",
    "bin-picking-v3": "move the puck from one bin into the other bin",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "take the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door",
    "hand-insert-v3": "put the gripper into the hole",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "open the faucet",
    "faucet-close-v3": "close the faucet",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate into the cabinet from the side",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate out of the cabinet from the side",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position over the wall",
    "shelf-place-v3": "place the puck on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "open the window",
    "window-close-v3": "close the window",
}

#: metaworld's MT10 (``metaworld.env_dict.MT10_V3``).
MT10 = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
    "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
]  # fmt: skip

#: The MT50 difficulty split of Seo et al. (APV, 2022; reused in Masked World Models and LeRobot's
#: MetaWorld config): 28 easy, 11 medium, 6 hard, 5 very hard.
DIFFICULTY: dict[str, list[str]] = {
    "easy": [
        "button-press-v3", "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-wall-v3",
        "coffee-button-v3", "dial-turn-v3", "door-close-v3", "door-lock-v3", "door-open-v3", "door-unlock-v3",
        "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3", "handle-press-v3",
        "handle-press-side-v3", "handle-pull-v3", "handle-pull-side-v3", "lever-pull-v3", "plate-slide-v3",
        "plate-slide-back-v3", "plate-slide-back-side-v3", "plate-slide-side-v3", "reach-v3", "reach-wall-v3",
        "window-close-v3", "window-open-v3", "peg-unplug-side-v3",
    ],
    "medium": [
        "basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-pull-v3", "coffee-push-v3", "hammer-v3",
        "peg-insert-side-v3", "push-wall-v3", "soccer-v3", "sweep-v3", "sweep-into-v3",
    ],
    "hard": ["assembly-v3", "hand-insert-v3", "pick-out-of-hole-v3", "pick-place-v3", "push-v3", "push-back-v3"],
    "very_hard": ["shelf-place-v3", "disassemble-v3", "stick-pull-v3", "stick-push-v3", "pick-place-wall-v3"],
}  # fmt: skip

CAMERAS = ("corner2", "corner", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
#: The corner cameras are mounted so MuJoCo renders them rotated by 180 degrees; we turn them upright.
_UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})
#: Where LeRobot's MetaWorld datasets (and Seo et al.) put corner2, so images match policies trained on them.
_CORNER2_POS = (0.75, 0.075, 0.7)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MetaWorldOptions(EnvOptions):
    """``make_env("metaworld_mt50", task, **options)``."""

    pixels: bool = option(False, "add a camera image under obs['pixels'] (off by default: ~80-90 ms a frame, 2 cores)")
    camera: str = option("corner2", f"camera for pixels and render(); one of {', '.join(CAMERAS)}")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {self.camera!r}")


class MetaWorldSuite(Suite):
    """The 50 MetaWorld v3 tasks, goal observable (the MT setting), a fresh scene every reset."""

    name = "metaworld_mt50"
    Options = MetaWorldOptions
    #: metaworld 3.1.1's SawyerXYZEnv steps ``frame_skip = 5`` MuJoCo substeps of ``model.opt.timestep = 2.5 ms``
    #: per action (``MetaWorldEnv.control_period_s`` reads both from the sim): 12.5 ms, 80 Hz
    control_period_s = 0.0125
    instructions = INSTRUCTIONS

    def groups(self) -> dict[str, list[str]]:
        return {"mt10": list(MT10), "mt50": self.tasks(), **{k: list(v) for k, v in DIFFICULTY.items()}}

    def partition(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in DIFFICULTY.items()}

    def _make(self, task: str, seed: int | None, options: MetaWorldOptions) -> MetaWorldEnv:
        return MetaWorldEnv(task, options, seed=seed)


def expert_policy(task: str) -> BaseExpert:
    """MetaWorld's scripted policy for ``task``; it acts on ``obs["state"]`` (the raw 39-dim observation)."""
    MetaWorldSuite().check_task(task)
    import_optional("metaworld", extra=EXTRA)
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def _build_sim(task: str, camera: str | None, size: tuple[int, int]) -> Any:
    """One MetaWorld env set up for seeded, goal-observable, ever-changing scenes and no horizon of its own."""
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; read when mujoco is imported
    import_optional("metaworld", extra=EXTRA)
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    height, width = size
    render_mode = "rgb_array" if camera is not None else None
    sim = ALL_V3_ENVIRONMENTS[task](render_mode=render_mode, camera_name=camera, width=width, height=height)
    # Goal observable, as in MetaWorld's MT benchmarks. The observation space was cached with the goal zeroed
    # and metaworld clips every step's observation to it, so drop the cache to recompute it with the goal.
    sim._partially_observable = False
    del sim.sawyer_observation_space
    # set_task() would freeze one of 50 precomputed scenes; instead sample a new scene at every reset from
    # sim.np_random (seeded_rand_vec) rather than from numpy's global RNG.
    sim._set_task_called = True
    sim._freeze_rand_vec = False
    sim.seeded_rand_vec = True
    # metaworld refuses to step past its own horizon (it reads max_path_length for nothing else); episodes are
    # truncated by the TimeLimit wrapper instead
    sim.max_path_length = sys.maxsize
    if camera == "corner2":
        sim.model.camera("corner2").pos[:] = _CORNER2_POS
    return sim


class MetaWorldEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """The simulator adapter of one MetaWorld task: reset, step, observe (``make_env`` adds the wrappers).

    Observations are ``{"state": float32 (39,)}`` plus ``"pixels": uint8 (H, W, 3)`` when ``options.pixels``;
    actions are ``Box(-1, 1, (4,))``. ``info`` carries ``is_success`` and ``instruction``. It never ends an
    episode itself. ``reset(seed=s)`` fixes the scene; seedless resets continue this env's own RNG, never numpy's
    global one; ``seed`` is the seed of the first reset that is given none.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}
    suite = MetaWorldSuite.name

    def __init__(self, task: str, options: MetaWorldOptions | None = None, *, seed: int | None = None) -> None:
        MetaWorldSuite().check_task(task)
        options = MetaWorldOptions() if options is None else options
        check_seed(seed)
        self.task = task
        self.instruction = options.instruction or INSTRUCTIONS[task]
        self.options = options
        self.render_mode = options.render_mode
        renders = options.pixels or options.render_mode is not None
        self._sim = _build_sim(task, options.camera if renders else None, options.image_size)
        self._default_seed = None if seed is None else int(seed)
        self._reset_once = False
        self._frame: np.ndarray | None = None
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = self._observation_space()

    @property
    def control_period_s(self) -> float:
        """Simulated seconds per step, from the sim: ``frame_skip * model.opt.timestep``."""
        return float(self._sim.frame_skip * self._sim.model.opt.timestep)

    def _observation_space(self) -> spaces.Dict:
        bounds = self._sim.sawyer_observation_space
        entries: dict[str, spaces.Space] = {
            "state": spaces.Box(bounds.low.astype(np.float32), bounds.high.astype(np.float32), dtype=np.float32)
        }
        if self.options.pixels:
            entries["pixels"] = spaces.Box(0, 255, (*self.options.image_size, 3), np.uint8)
        return spaces.Dict(entries)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if options:
            raise ValueError(f"MetaWorldEnv.reset takes no options, got {options!r}")
        if seed is None and not self._reset_once:
            seed = self._default_seed
        super().reset(seed=seed)
        self._sim.np_random = self.np_random  # the scene sampler reads sim.np_random; metaworld drops `seed`
        state, _ = self._sim.reset()
        self._reset_once = True
        return self._observe(state), {"is_success": False, "instruction": self.instruction}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        state, reward, _, _, info = self._sim.step(action)
        info = {**info, "is_success": bool(info["success"]), "instruction": self.instruction}
        return self._observe(state), float(reward), False, False, info

    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        obs = {"state": state.astype(np.float32)}
        self._frame = None
        if self.options.pixels:
            self._frame = obs["pixels"] = self._render_frame()
        return obs

    def _render_frame(self) -> np.ndarray:
        frame = self._sim.render()
        if self.options.camera in _UPSIDE_DOWN:
            frame = frame[::-1, ::-1]
        return np.ascontiguousarray(frame)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        # With pixels on, the observation already holds this frame; rendering again would cost a frame.
        return self._frame if self._frame is not None else self._render_frame()

    def close(self) -> None:
        self._sim.close()  # frees the GL context now rather than at interpreter exit
        super().close()
