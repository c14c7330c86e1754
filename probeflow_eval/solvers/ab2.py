from __future__ import annotations

import dataclasses
from typing import Any

import torch

from probeflow_eval.solvers._base import Solver, SolverOutput, Velocity, option, require_steps
from probeflow_eval.solvers._registry import register_solver


@register_solver("ab2")
@dataclasses.dataclass(frozen=True, kw_only=True)
class AB2Solver(Solver):
    """Two-step Adams-Bashforth on a uniform grid: order 2 at one NFE per step (n NFE).

    ``x_{k+1} = x_k + dt * (3/2 v_k - 1/2 v_{k-1})``. The first step has no ``v_{-1}``, so it is bootstrapped
    with one forward-Euler step; its local error is O(dt^2), which keeps the global order at 2 without
    spending an extra evaluation. (torchdiffeq's fixed Adams needs order >= 4, hence hand-written.)
    """

    order = 2

    n: int = option(10, "number of uniform steps")

    def __post_init__(self) -> None:
        require_steps(self.n, self.name)

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        dt = 1.0 / self.n
        x, v_prev = x0, None
        for step in range(self.n):
            v = self._eval(velocity, x, self._time(step * dt, x), cond)
            if v_prev is None:
                x = torch.add(x, v, alpha=dt)
            else:
                x = torch.add(torch.add(x, v, alpha=1.5 * dt), v_prev, alpha=-0.5 * dt)
            v_prev = v
        return self._fixed(x, nfe=self.n, steps=self.n, calls=self.n)
