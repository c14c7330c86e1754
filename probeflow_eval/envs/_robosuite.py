"""The simulator adapter and options every robosuite-based suite shares (LIBERO's suites, ``robosuite_tasks``).

robosuite 1.4 samples object placements, fixture jitter and joint noise from numpy's *global* RNG at every reset,
and its soft reset keeps the gripper command of the previous episode. ``RobosuiteEnv`` owns what follows from
that for every suite: each reset runs under the episode's seed with the global RNG restored afterwards, and the
gripper command is zeroed, so episode ``s`` is the same scene every time. A suite's subclass only says how to
build its sim (``_build``) and how to put it into an episode's first scene (``_start``).
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from probeflow_eval.envs._options import EnvOptions, check_bool, check_seed, is_int, option

#: The pip extra that installs robosuite (and LIBERO, built on it).
EXTRA = "libero"

#: The no-op action of the settle steps: no end-effector motion, gripper open.
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)
AGENT_CAMERA, WRIST_CAMERA = "agentview", "robot0_eye_in_hand"
#: The proprioceptive head of ``obs["state"]``; the eef quaternion (x, y, z, w) becomes an axis-angle vector.
PROPRIO = (("robot0_eef_pos", 3), ("robot0_eef_axis_angle", 3), ("robot0_gripper_qpos", 2))


@dataclasses.dataclass(frozen=True, kw_only=True)
class RobosuiteOptions(EnvOptions):
    """``make_env(suite, task, **options)`` for every robosuite-based suite (``robosuite_tasks``; LIBERO's
    ``LiberoOptions`` changes only the default settle steps)."""

    pixels: bool = option(False, "add the agentview camera under obs['pixels'] (off by default: a render per step)")
    pixels_wrist: bool = option(False, "add the wrist camera (robot0_eye_in_hand) under obs['pixels_wrist']")
    settle_steps: int = option(0, "no-op steps after each reset, not counted as episode steps (0, as robomimic)")
    camera_observables: bool = option(
        False,
        "take images from robosuite's camera observables (sampled inside the step's physics substeps, what "
        "LIBERO's OffScreenRenderEnv returns and LeRobot, OpenVLA, openpi feed) rather than rendering after the step",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (is_int(self.settle_steps) and self.settle_steps >= 0):
            raise ValueError(f"settle_steps must be an int >= 0, got {self.settle_steps!r}")
        check_bool(self, "pixels_wrist", "camera_observables")


@contextlib.contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed numpy's global RNG (robosuite 1.4 samples placements and joint noise from it), then restore it."""
    saved = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _axis_angle(quat: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2axisangle`` for an (x, y, z, w) quaternion, as the LIBERO datasets' 8-dim state uses."""
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):  # no rotation
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(w) / den


class RobosuiteEnv(gym.Env[dict[str, np.ndarray], np.ndarray], abc.ABC):
    """The simulator adapter of one robosuite-based task (reset, step, observe); subclasses build the sim and set
    up each episode. It never ends an episode itself (``make_env`` adds the wrappers).

    ``obs["state"]`` is float32: ``PROPRIO`` (eef position, eef axis-angle, the two gripper finger joints), then
    every object observable robosuite exposes, in the sim's own order; ``state_layout`` names each slice.
    Actions are ``Box(-1, 1, (7,))``: OSC_POSE end-effector deltas (xyz, axis-angle) and the gripper (-1 open,
    +1 closed). ``reset(seed=s)`` starts episode ``s`` (then ``options.settle_steps`` no-op steps);
    ``reset()`` continues with episode ``s + 1``; ``seed`` is the seed of the first reset that is given none.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # robosuite's control frequency

    def __init__(self, *, instruction: str, options: RobosuiteOptions, seed: int | None) -> None:
        check_seed(seed)
        self.instruction = options.instruction or instruction
        self.options = options
        self.render_mode = options.render_mode
        self._cameras = {"pixels": AGENT_CAMERA} if options.pixels else {}
        if options.pixels_wrist:
            self._cameras["pixels_wrist"] = WRIST_CAMERA
        if sys.platform.startswith("linux"):
            os.environ.setdefault("MUJOCO_GL", "egl")  # robosuite forces egl anyway unless osmesa/glx is set
        with _global_numpy_seed(0):  # building samples a first scene from numpy's global RNG
            self._robosuite = self._build(offscreen=bool(self._cameras) or options.render_mode is not None)
        self._default_seed = None if seed is None else int(seed)
        self._next_episode: int | None = None
        self.episode: int | None = None  # the current episode's seed; None until the first reset
        self._frame: np.ndarray | None = None
        observables = self._robosuite._observables.items()
        self._objects = [k for k, o in observables if o.modality == "object" and o.is_enabled() and o.is_active()]
        spec = self._robosuite.observation_spec()
        self.state_layout: tuple[tuple[str, int], ...] = PROPRIO + tuple((k, np.size(spec[k])) for k in self._objects)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.observation_space = self._observation_space()

    @property
    def control_period_s(self) -> float:
        """Simulated seconds per step, from the sim: ``1 / control_freq``."""
        return 1.0 / float(self._robosuite.control_freq)

    def _camera_kwargs(self) -> dict[str, Any]:
        """The robosuite constructor's camera arguments: observables for ``options.camera_observables``, else none
        (cameras are then rendered by ``_render_camera``, once per step)."""
        if not (self.options.camera_observables and self._cameras):
            return {"use_camera_obs": False}
        height, width = self.options.image_size
        return {
            "use_camera_obs": True,
            "camera_names": list(self._cameras.values()),
            "camera_heights": height,
            "camera_widths": width,
        }

    @abc.abstractmethod
    def _build(self, offscreen: bool) -> Any:
        """Build the sim once (soft resets only; no done at robosuite's horizon) and return the robosuite env."""

    @abc.abstractmethod
    def _start(self, episode: int) -> dict[str, Any]:
        """Put the sim into episode ``episode``'s first scene; return robosuite's observation dict."""

    def _soft_reset(self, reset: Any, episode: int) -> Any:
        """robosuite's soft reset (``reset()``) under seed ``episode``, plus what only a hard reset would clear."""
        with _global_numpy_seed(episode):
            raw = reset()
        for robot in self._robosuite.robots:
            # robosuite 1.4 zeroes the gripper's command only when it builds the gripper (hard reset); carried
            # over, it makes a gripper action act differently from one episode to the next.
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        return raw

    def _sim_step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """One robosuite step: observation, reward, success (the sim's own check) and info."""
        raw, reward, _, info = self._robosuite.step(action)  # robosuite's 4-tuple; its done is only the horizon
        return raw, reward, bool(self._robosuite._check_success()), info

    def _observation_space(self) -> spaces.Dict:
        width = sum(n for _, n in self.state_layout)
        entries: dict[str, spaces.Space] = {"state": spaces.Box(-np.inf, np.inf, (width,), np.float32)}
        for key in self._cameras:
            entries[key] = spaces.Box(0, 255, (*self.options.image_size, 3), np.uint8)
        return spaces.Dict(entries)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if options:
            raise ValueError(f"{type(self).__name__}.reset takes no options, got {options!r}")
        check_seed(seed)
        if seed is None and self.episode is None:
            seed = self._default_seed
        super().reset(seed=seed)
        if seed is not None:
            self.episode = int(seed)
        elif self._next_episode is None:  # never seeded: a random episode, from Gymnasium's entropy-seeded RNG
            self.episode = int(self.np_random.integers(2**31))
        else:
            self.episode = self._next_episode
        self._next_episode = self.episode + 1
        raw = self._start(self.episode)
        success = bool(self._robosuite._check_success())
        for _ in range(self.options.settle_steps):
            raw, _, success, _ = self._sim_step(SETTLE_ACTION)
        info = {**self._reset_info(self.episode), "is_success": success, "instruction": self.instruction}
        return self._observe(raw), info

    def _reset_info(self, episode: int) -> dict[str, Any]:
        """Extra keys for the reset ``info`` of ``episode``."""
        return {}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        # the checked float32 action, as float64: robosuite's controllers compute in float64
        raw, reward, success, info = self._sim_step(np.asarray(action, dtype=np.float64))
        info = {**info, "is_success": success, "instruction": self.instruction}
        return self._observe(raw), float(reward), False, False, info

    def _observe(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        parts = [raw["robot0_eef_pos"], _axis_angle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]]
        parts += [np.ravel(raw[k]) for k in self._objects]
        obs = {"state": np.concatenate(parts).astype(np.float32)}
        self._frame = None
        for key, camera in self._cameras.items():
            if self.options.camera_observables:  # sampled by robosuite during the step, bottom-up as MuJoCo reads
                obs[key] = np.ascontiguousarray(raw[f"{camera}_image"][::-1, ::-1])
            else:
                obs[key] = self._render_camera(camera)
        if "pixels" in obs:
            self._frame = obs["pixels"]
        return obs

    def _render_camera(self, camera: str) -> np.ndarray:
        # Rendered here rather than through robosuite's camera observables, which would also render during the
        # settle steps. MuJoCo reads pixels bottom-up; we rotate by 180 degrees, as OpenVLA, openpi and LeRobot
        # do for LIBERO (``img[::-1, ::-1]``), so frames match the images LIBERO policies are trained on.
        height, width = self.options.image_size
        frame = self._robosuite.sim.render(camera_name=camera, width=width, height=height)
        return np.ascontiguousarray(frame[::-1, ::-1])

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        # With pixels on, the observation already holds this frame; rendering again would cost a frame.
        return self._frame if self._frame is not None else self._render_camera(AGENT_CAMERA)

    def close(self) -> None:
        if self._robosuite.sim is not None:
            self._robosuite.close()  # frees the GL context now rather than at interpreter exit
        super().close()
