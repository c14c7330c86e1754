"""Scripted experts, plain and deliberately multimodal, for collecting demonstrations.

On clean, unimodal scripted demonstrations a flow policy learns a nearly straight flow and every solver ties,
so a benchmark built on them cannot tell solvers apart. The ``via_point`` style makes the demonstrations
multimodal by design: each episode first detours through a via-point on the LEFT or the RIGHT of the straight
line from the hand to its first target (the object, or the goal for reach-style tasks), then finishes with the
suite's scripted expert. Both modes succeed; their average, the straight line, is never demonstrated. A
policy that averages the modes (what one Euler step from noise does: x1 = E[x1 | obs]) heads for the middle,
where both detours still look equally likely, and is left in states no demonstration visits; a policy that
integrates the flow properly commits to one side, and its own motion then tells later chunks which side it
chose. Episodes alternate the modes, so the data are exactly balanced.

>>> expert = make_expert("via_point", "metaworld_mt50", "push-v3")
>>> expert.reset(obs["state"], episode=3)          # mode = 3 % 2
>>> action = expert.get_action(obs["state"])
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from probeflow_eval.registry import Registry


class BaseExpert(Protocol):
    def get_action(self, state: np.ndarray) -> np.ndarray: ...


class Expert(Protocol):
    n_modes: int
    mode: int

    def reset(self, state: np.ndarray, episode: int) -> None: ...

    def get_action(self, state: np.ndarray) -> np.ndarray: ...


#: suite -> (task -> the suite's own scripted expert)
BASE_EXPERTS: Registry[Callable[[str], BaseExpert]] = Registry("expert suite")
#: style name -> class taking (base expert, task)
EXPERT_STYLES: Registry[type] = Registry("expert style")


@BASE_EXPERTS.register("metaworld_mt50")
def _metaworld_expert(task: str) -> BaseExpert:
    from probeflow_eval.envs.metaworld import expert_policy

    return expert_policy(task)


def _metaworld_first_target(task: str, state: np.ndarray) -> np.ndarray:
    """Where the scripted expert heads first: the goal for reach tasks, else the object (obs[4:7])."""
    return state[-3:] if task.startswith("reach") else state[4:7]


@EXPERT_STYLES.register("scripted")
class ScriptedExpert:
    """The suite's scripted expert as it is: one mode."""

    n_modes = 1

    def __init__(self, base: BaseExpert, task: str) -> None:
        self.base, self.task, self.mode = base, task, 0

    def reset(self, state: np.ndarray, episode: int) -> None:
        self.mode = 0

    def get_action(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(self.base.get_action(state), dtype=np.float32)


@EXPERT_STYLES.register("via_point")
class ViaPointExpert:
    """Detour through a via-point left (mode 0) or right (mode 1) of the direct path, then the scripted expert.

    The via-point sits at the midpoint of hand -> first target, ``offset`` metres to the side (perpendicular
    in the table plane) and ``lift`` metres up. The detour ends within ``reach_tol`` of it or after
    ``max_detour_steps``.
    """

    n_modes = 2

    def __init__(self, base: BaseExpert, task: str, offset: float = 0.12, lift: float = 0.05,
                 reach_tol: float = 0.03, max_detour_steps: int = 80, gain: float = 10.0) -> None:
        self.base, self.task = base, task
        self.offset, self.lift, self.reach_tol, self.max_detour_steps, self.gain = offset, lift, reach_tol, max_detour_steps, gain
        self.mode, self.via, self._detour_steps = 0, None, 0

    def reset(self, state: np.ndarray, episode: int) -> None:
        self.mode = episode % self.n_modes
        hand, target = state[:3], _metaworld_first_target(self.task, state)
        direction = (target - hand)[:2]
        direction = direction / max(float(np.linalg.norm(direction)), 1e-6)
        side = np.array([-direction[1], direction[0], 0.0]) * (1.0 if self.mode == 0 else -1.0)
        self.via = (hand + target) / 2 + self.offset * side + np.array([0.0, 0.0, self.lift])
        self._detour_steps = 0

    def get_action(self, state: np.ndarray) -> np.ndarray:
        if self.via is not None:
            self._detour_steps += 1
            error = self.via - state[:3]
            if np.linalg.norm(error) < self.reach_tol or self._detour_steps > self.max_detour_steps:
                self.via = None  # detour done: the scripted expert takes over
            else:
                action = np.zeros(4, dtype=np.float32)
                action[:3] = np.clip(self.gain * error, -1.0, 1.0)
                return action
        return np.asarray(self.base.get_action(state), dtype=np.float32)


def list_styles() -> list[str]:
    return EXPERT_STYLES.names()


def make_expert(style: str, suite: str, task: str) -> Expert:
    cls = EXPERT_STYLES.get(style)
    return cls(BASE_EXPERTS.get(suite)(task), task)
