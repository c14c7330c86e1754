"""Analytic ODEs with exact solutions (velocity convention of the solvers: v(x, t, cond), t in [0, 1])."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch


@dataclasses.dataclass(frozen=True)
class Problem:
    name: str
    velocity: Callable
    exact: Callable  # (x0, cond) -> x1
    make: Callable  # (batch, generator) -> (x0, cond)


def _rotate(x: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate the last dim's (x, y) pairs by a per-sample angle [b]."""
    c, s = torch.cos(angle).view(-1, *([1] * (x.ndim - 1))), torch.sin(angle).view(-1, *([1] * (x.ndim - 1)))
    px, py = x[..., 0:1], x[..., 1:2]
    return torch.cat([c * px - s * py, s * px + c * py], dim=-1)


def _j(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([-x[..., 1:2], x[..., 0:1]], dim=-1)


def _tshape(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return t.view(-1, *([1] * (x.ndim - 1))).to(x.dtype)


# dx/dt = (1 + t) * omega * J x: rotation at a time-varying, per-sample rate; the angle at t = 1 is 1.5 omega.
# The rate comes through a nested condition, so the problem also checks that rows of cond follow rows of x.
def _rot_velocity(x, t, cond):
    return (1 + _tshape(t, x)) * cond["rate"]["omega"].view(-1, *([1] * (x.ndim - 1))) * _j(x)


def _rot_make(batch, gen):
    x0 = torch.randn(batch, 3, 2, generator=gen, dtype=torch.float64)
    omega = 0.5 + torch.rand(batch, generator=gen, dtype=torch.float64)
    return x0, {"rate": {"omega": omega}, "unused": (torch.zeros(batch, 1, dtype=torch.float64),)}


ROTATION = Problem(
    "rotation", velocity=_rot_velocity, exact=lambda x0, cond: _rotate(x0, 1.5 * cond["rate"]["omega"]), make=_rot_make
)


# dx/dt = -x^2: nonlinear, x(1) = x0 / (1 + x0).
def _riccati_make(batch, gen):
    return 0.2 + 1.3 * torch.rand(batch, 4, generator=gen, dtype=torch.float64), None


RICCATI = Problem(
    "riccati", velocity=lambda x, t, cond: -(x**2), exact=lambda x0, cond: x0 / (1 + x0), make=_riccati_make
)

PROBLEMS = [ROTATION, RICCATI]


class CountingVelocity:
    """Records how many rows each call evaluated, and the times it saw."""

    def __init__(self, velocity):
        self.velocity = velocity
        self.rows: list[int] = []
        self.times: list[torch.Tensor] = []

    def __call__(self, x, t, cond):
        assert t.shape == (x.shape[0],), (t.shape, x.shape)
        self.rows.append(x.shape[0])
        self.times.append(t.detach().clone())
        return self.velocity(x, t, cond)
