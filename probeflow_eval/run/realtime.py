"""The real-time closed loop (``run --latency MODEL --execution STRATEGY``): the world keeps moving while the
policy thinks.

Each chunk's inference takes ``d = delay_steps(latency_ms, period)`` control steps, ``latency_ms`` from the
declared latency model and the chunk's own stats (``probeflow_eval.run.latency``), never from the clock (except
the labelled ``measured`` model). During those d steps the env is stepped with what the execution strategy says
(``probeflow_eval.run.execution``), and they count toward the episode's step budget, as on a robot. The first
chunk of an episode is computed before the world starts moving (a robot is started on its first plan), under
every strategy; its delay is recorded but not paid. ``d = 0`` is today's synchronous loop under every strategy.

RTC (Black et al. 2025, arXiv 2506.07339, Algorithm 1 and eq. 5) is :func:`rtc_velocity`: the solver's velocity
is replaced by the guided one, so it works with every solver in the registry. The formulas follow LeRobot 0.7.1's
``lerobot/policies/rtc/modeling_rtc.py`` (``RTCProcessor.denoise_step``: the vector-Jacobian product of the
one-step estimate ``x1 = x + (1 - t) v`` through the velocity network, and the clipped weight
``min(beta, (1 - t) / t * ((1 - t)^2 + t^2) / (1 - t)^2)``) with its ``EXP`` prefix schedule (``get_prefix_weights``:
1 over the d frozen actions, ``c (e^c - 1) / (e - 1)`` with c falling linearly from 1 to 0 over the rest of the
overlap, 0 beyond), in our time convention (t = 0 noise, t = 1 action; LeRobot's runs the other way and flips it).
With no frozen action (d = 0) no guidance is applied: the switch is then synchronous and the chunk is the plain one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from probeflow_eval.run.execution import Execution
from probeflow_eval.run.latency import LatencyModel, delay_steps

Velocity = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]


@dataclasses.dataclass(frozen=True)
class RealTime:
    """A real-time loop's settings, resolved: the latency model, the strategy and the control period (s)."""

    latency: LatencyModel
    execution: Execution
    period_s: float

    def delay(self, stats: Any) -> int:
        return delay_steps(self.latency.ms(stats), self.period_s)


# ------------------------------------------------------------------ RTC
def prefix_weights(frozen: int, overlap: int, total: int) -> torch.Tensor:
    """RTC's soft mask over a new chunk of ``total`` actions (LeRobot's ``get_prefix_weights``, ``EXP``): 1 for the
    ``frozen`` actions executed during inference, exponentially decaying over the rest of the ``overlap`` with the
    previous chunk, 0 beyond it."""
    overlap = min(overlap, total)
    frozen = min(frozen, overlap)
    n = overlap - frozen
    lin = torch.linspace(1, 0, n + 2)[1:-1] if n > 0 else torch.zeros(0)
    soft = lin * torch.expm1(lin) / (math.e - 1)
    return torch.cat([torch.ones(frozen), soft, torch.zeros(total - overlap)])


def guidance_weight(t: torch.Tensor, beta: float) -> torch.Tensor:
    """``min(beta, (1 - t) / t / r^2)``, ``r^2 = (1 - t)^2 / (t^2 + (1 - t)^2)``; beta where it is infinite (t = 0),
    0 where it is undefined (t = 1), as LeRobot's ``nan_to_num``."""
    t = t.double()
    c = torch.nan_to_num((1 - t) / t, posinf=beta)
    inv_r2 = ((1 - t) ** 2 + t**2) / (1 - t) ** 2
    return torch.clamp(torch.nan_to_num(c * inv_r2, nan=0.0, posinf=beta), max=beta)


def rtc_velocity(velocity: Velocity, target: torch.Tensor, weights: torch.Tensor, beta: float) -> Velocity:
    """The guided velocity: ``v + w(t) * J^T ((target - x1) * W)``, ``x1 = x + (1 - t) v`` and ``J = dx1/dx``
    (a vector-Jacobian product by autograd), pulling the new chunk's overlap toward ``target``."""
    weights = weights.to(target.device, target.dtype).reshape(1, -1, *([1] * (target.dim() - 2)))

    def guided(x: torch.Tensor, t: torch.Tensor, cond: Any) -> torch.Tensor:
        with torch.inference_mode(False), torch.enable_grad():
            xg = x.detach().clone().requires_grad_(True)
            v = velocity(xg, t, cond)
            shape = (-1, *([1] * (x.dim() - 1)))
            x1 = xg + (1 - t).reshape(shape).to(v.dtype) * v
            (correction,) = torch.autograd.grad(x1, xg, ((target - x1) * weights).detach())
        w = guidance_weight(torch.as_tensor(t).reshape(-1), beta).to(v.dtype).reshape(shape)
        return (v + w * correction).detach()

    return guided


def rtc_guide(x1_prev: torch.Tensor, start: int, frozen: int, beta: float) -> Callable[[Velocity], Velocity]:
    """The velocity wrapper of a new chunk whose observation was taken at index ``start`` of the chunk ``x1_prev``
    (``[1, H, A]``, the model's space): its actions ``0..H-start`` overlap the previous chunk's ``start..H``."""
    horizon = x1_prev.shape[1]
    target = torch.zeros_like(x1_prev)
    target[:, : horizon - start] = x1_prev[:, start:]
    weights = prefix_weights(frozen, horizon - start, horizon)
    return lambda velocity: rtc_velocity(velocity, target, weights, beta)


# ------------------------------------------------------------------ the loop
class EpisodeEnded(Exception):
    """The env ended the episode (terminated or truncated) while the loop was stepping it."""


@dataclasses.dataclass
class Loop:
    """One real-time episode in flight: steps the env, plans chunks, records their delays."""

    rt: RealTime
    policy: Any
    see: Callable[[dict[str, Any]], dict[str, Any]]
    step_env: Callable[[np.ndarray], tuple[dict[str, Any], bool]]
    obs: dict[str, Any]
    delays: list[int] = dataclasses.field(default_factory=list)
    last: np.ndarray | None = None

    def step(self, action: np.ndarray) -> None:
        self.obs, done = self.step_env(action)
        self.last = action
        if getattr(self.policy, "n_obs_steps", 1) > 1:
            self.policy.observe(self.see(self.obs))
        if done:
            raise EpisodeEnded

    def plan(self, guide: Callable[[Velocity], Velocity] | None) -> tuple[np.ndarray, torch.Tensor, int]:
        chunk, x1 = self.policy.plan(self.see(self.obs), guide=guide)
        delay = self.rt.delay(self.policy.chunk_stats[-1])
        self.delays.append(delay)
        return chunk, x1, 0 if self.rt.execution.waits else delay

    def run(self) -> None:
        """Until the env ends the episode (``EpisodeEnded``) or raises."""
        ex, k = self.rt.execution, self.policy.n_action_steps
        if getattr(self.policy, "n_obs_steps", 1) > 1:
            self.policy.observe(self.see(self.obs))
        chunk, x1, d_est = self.plan(None)  # the world waits for the first chunk (see the module docstring)
        index, self.last = 0, np.zeros_like(chunk[0])
        while True:
            start = ex.start_index(index, k, d_est)
            for i in range(index, start):
                self.step(chunk[i])
            guide = rtc_guide(x1, start, d_est, ex.beta) if ex.guides and d_est > 0 else None
            new, new_x1, delay = self.plan(guide)
            for j in range(delay):
                self.step(ex.filler(chunk, start + j, self.last))
            chunk, x1, index, d_est = new, new_x1, ex.first_index(delay), delay


def roll_realtime(loop: Loop) -> list[int]:
    """Run ``loop`` to the episode's end; the per-chunk delays (control steps)."""
    try:
        loop.run()
    except EpisodeEnded:
        pass
    return loop.delays
