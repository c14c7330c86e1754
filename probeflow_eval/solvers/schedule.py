from __future__ import annotations

import dataclasses
import math

from probeflow_eval.solvers._base import MAX_STEPS, option, require
from probeflow_eval.solvers._registry import register_solver
from probeflow_eval.solvers._time_grid import TimeGridEuler


@register_solver("schedule")
@dataclasses.dataclass(frozen=True, kw_only=True)
class ScheduleSolver(TimeGridEuler):
    """Forward Euler on a fixed time grid you give (order 1, NFE = number of intervals).

    ``schedule:times=0/0.3/0.6/1`` steps from each time to the next with the velocity at the earlier one;
    times are '/'-separated because commas separate options. A uniform grid is ``euler:n`` (bit for bit
    where the times are exact binary fractions, e.g. 0/0.25/0.5/0.75/1).
    """

    order = 1

    times: tuple[float, ...] = option((0.0, 0.3, 0.6, 1.0), "the grid: '/'-separated, from 0 to 1, strictly increasing")

    def __post_init__(self) -> None:
        t = self.times
        require(2 <= len(t) <= MAX_STEPS + 1, self.name, f"times needs 2..{MAX_STEPS + 1} entries (0, ..., 1)", t)
        require(all(math.isfinite(v) for v in t), self.name, "times must be finite", t)
        require(t[0] == 0.0, self.name, "times must start at 0", t)
        require(t[-1] == 1.0, self.name, "times must end at 1", t)
        require(all(a < b for a, b in zip(t, t[1:])), self.name, "times must strictly increase", t)

    @property
    def grid(self) -> tuple[float, ...]:
        return self.times
