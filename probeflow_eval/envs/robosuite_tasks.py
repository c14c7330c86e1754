"""robosuite 1.4.0's own single-arm tasks (Panda, OSC_POSE) behind the shared env interface.

A lighter, LIBERO-style suite: the same robot, controller, observation layout and action space as LIBERO, in
scenes that build in about a second. Scenes come from robosuite's own placement samplers (and its joint
initialisation noise), which draw from numpy's *global* RNG in robosuite 1.4; ``reset(seed=s)`` seeds that RNG
with ``s`` for the reset only and restores it afterwards, so episode ``s`` is the same scene every time.
"""

from __future__ import annotations

from typing import Any

from probeflow_eval.envs._robosuite import EXTRA, RobosuiteEnv, RobosuiteOptions
from probeflow_eval.envs._suite import Suite, import_optional

#: robosuite env name -> instruction. Three of robomimic's tasks (Lift, Can, Square), plus Stack and Door.
INSTRUCTIONS: dict[str, str] = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on top of the green cube",
    "PickPlaceCan": "pick up the can and put it into its compartment of the bin",
    "NutAssemblySquare": "fit the square nut onto the square peg",
    "Door": "open the door",
}

#: diffusion_policy's rollout horizon for robomimic's proficient-human Lift, Can and Square; used for all five.
MAX_EPISODE_STEPS = 400


class RobosuiteSuite(Suite):
    """robosuite's Lift, Stack, PickPlaceCan, NutAssemblySquare and Door with a Panda arm."""

    name = "robosuite_tasks"
    Options = RobosuiteOptions
    control_period_s = 0.05  #: ``control_freq=20`` below, LIBERO's rate
    instructions = INSTRUCTIONS
    max_episode_steps = MAX_EPISODE_STEPS

    def _make(self, task: str, seed: int | None, options: RobosuiteOptions) -> RobosuiteTaskEnv:
        return RobosuiteTaskEnv(task, options, seed=seed)


class RobosuiteTaskEnv(RobosuiteEnv):
    """One robosuite task; ``reset(seed=s)`` draws the scene of episode ``s`` from robosuite's samplers."""

    suite = RobosuiteSuite.name

    def __init__(self, task: str, options: RobosuiteOptions | None = None, *, seed: int | None = None) -> None:
        RobosuiteSuite().check_task(task)
        self.task = task
        options = RobosuiteOptions() if options is None else options
        super().__init__(instruction=INSTRUCTIONS[task], options=options, seed=seed)

    def _build(self, offscreen: bool) -> Any:
        robosuite = import_optional("robosuite", extra=EXTRA)

        return robosuite.make(
            self.task,
            robots="Panda",
            controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=offscreen,
            **self._camera_kwargs(),
            reward_shaping=False,  # sparse: 1 at success, as LIBERO
            control_freq=20,
            hard_reset=False,
            ignore_done=True,  # episode ends are ours; robosuite would refuse to step past its horizon
        )

    def _start(self, episode: int) -> dict[str, Any]:
        return self._soft_reset(self._robosuite.reset, episode)  # resamples placements and joint noise
