"""Explicit Runge-Kutta on a uniform grid of ``n`` steps, driven by a Butcher tableau."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch

from probeflow_eval.solvers._base import Solver, SolverOutput, Velocity, option, require_steps


@dataclasses.dataclass(frozen=True)
class Tableau:
    c: tuple[float, ...]  #: stage times, as fractions of the step
    a: tuple[tuple[float, ...], ...]  #: a[i]: weights of the earlier stages in stage i
    b: tuple[float, ...]  #: weights of the stages in the step


def _axpy(x: torch.Tensor, ks: list[torch.Tensor], weights: tuple[float, ...], dt: float) -> torch.Tensor:
    for k, w in zip(ks, weights):
        if w:
            x = torch.add(x, k, alpha=w * dt)
    return x


@dataclasses.dataclass(frozen=True, kw_only=True)
class FixedGridRK(Solver):
    """Base for explicit RK solvers on t = 0, 1/n, ..., 1; NFE = n x stages for every sample."""

    tableau: ClassVar[Tableau]

    n: int = option(10, "number of uniform steps")

    def __post_init__(self) -> None:
        require_steps(self.n, self.name)

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        tab, dt = self.tableau, 1.0 / self.n
        x = x0
        for step in range(self.n):
            t0 = step * dt
            ks: list[torch.Tensor] = []
            for c, a in zip(tab.c, tab.a):
                ks.append(self._eval(velocity, _axpy(x, ks, a, dt), self._time(t0 + c * dt, x), cond))
            x = _axpy(x, ks, tab.b, dt)
        stages = len(tab.c)
        return self._fixed(x, nfe=self.n * stages, steps=self.n, calls=self.n * stages)
