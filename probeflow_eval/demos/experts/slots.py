"""The ``slots`` suite's scripted expert (:mod:`probeflow_eval.envs.slots`): up the lane, into a slot, re-centre.

Up the approach lane at full speed to ``DECISION_Y``; then, still at full speed up, sideways at ``LATERAL``
(0.6 of full speed) to the chosen slot's centre, which it reaches before the wall; straight through the slot;
then back to the lane's centre line at full lateral speed and on to the goal. The re-centring is the largest
lateral action in the data, so the branch's lateral moves are +-0.6 in the policy's [-1, 1] action scale over
four steps: modes close enough in the normalised chunk that the flow commits late (see the suite's docstring).
The lateral position reveals the branch after its first step (starts are within 1 cm of the lane), so only the
chunks that reach across the branch are bimodal.
"""

from __future__ import annotations

import numpy as np

from probeflow_eval.envs.slots import DECISION_Y, SLOT_CENTRES, STEP, WALL_Y

#: lateral speed of the branch, as a fraction of full speed
LATERAL = 0.6


class SlotExpert:
    """Thread slot ``slot`` (0: left, 1: right; None: the slot on the side the point is on, right at x = 0)."""

    def __init__(self, slot: int | None = None) -> None:
        if slot not in (None, 0, 1):
            raise ValueError(f"slot must be None, 0 (left) or 1 (right), got {slot!r}")
        self.slot = slot

    def target(self, x: float) -> float:
        slot = self.slot if self.slot is not None else int(x >= 0.0)
        return SLOT_CENTRES[slot]

    def get_action(self, state: np.ndarray) -> np.ndarray:
        x, y = float(state[0]), float(state[1])
        if y < DECISION_Y:
            ax = 0.0
        elif y < WALL_Y[1] + STEP:  # the branch, and straight through the slot
            ax = float(np.clip((self.target(x) - x) / STEP, -LATERAL, LATERAL))
        else:  # back to the lane's centre line
            ax = float(np.clip(-x / STEP, -1.0, 1.0))
        return np.array([ax, 1.0], dtype=np.float32)
