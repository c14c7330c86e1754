from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torchdiffeq import odeint  # imported here, not lazily: a first import under inference_mode makes its

# tableau tensors inference tensors, which later breaks gradient-enabled solves
from probeflow_eval.solvers._base import (
    MAX_STEPS,
    Solver,
    SolverOutput,
    Velocity,
    checked_velocity,
    option,
    require,
    time_dtype,
)
from probeflow_eval.solvers._registry import register_solver


class _CountedField(torch.nn.Module):
    """torchdiffeq's ``func(t, y)`` around our velocity: counts calls and accepted steps (its public callback)."""

    def __init__(self, velocity: Velocity, cond: Any, solver_name: str) -> None:
        super().__init__()
        self.velocity = checked_velocity(velocity, solver_name)
        self.cond = cond
        self.calls = 0
        self.accepted = 0

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.velocity(x, t.to(time_dtype(x)).expand(x.shape[0]), self.cond)

    def callback_accept_step(self, t0: torch.Tensor, y0: torch.Tensor, dt: torch.Tensor) -> None:
        self.accepted += 1


@register_solver("rk45")
@dataclasses.dataclass(frozen=True, kw_only=True)
class RK45Solver(Solver):
    """Adaptive Dormand-Prince 5(4) (torchdiffeq ``dopri5``); NFE = 6 per attempted step + 2 to start.

    With ``per_sample=false`` (default) the batch is one ODE state, so the step size, and with it NFE and
    steps, is shared by the batch and set by its hardest sample (torchdiffeq's RMS error norm over all
    elements). ``per_sample=true`` solves each sample on its own (B sequential solves): honest per-sample
    NFE, the result equal to solving that sample alone. ``steps`` counts accepted steps. Defaults follow
    SciPy's ``solve_ivp`` RK45 (rtol=1e-3, atol=1e-6). It syncs with the host at every step.
    """

    rtol: float = option(1e-3, "relative tolerance")
    atol: float = option(1e-6, "absolute tolerance")
    max_steps: int = option(10_000, "give up after this many steps")
    per_sample: bool = option(False, "adapt the step size per sample (B sequential solves)")

    def __post_init__(self) -> None:
        require(self.rtol > 0, self.name, "rtol must be > 0", self.rtol)
        require(self.atol > 0, self.name, "atol must be > 0", self.atol)
        require(
            1 <= self.max_steps <= 100 * MAX_STEPS,
            self.name,
            f"max_steps must be in 1..{100 * MAX_STEPS}",
            self.max_steps,
        )

    @property
    def batch_rule(self) -> str:
        return "per_sample" if self.per_sample else "shared"

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        if not self.per_sample:
            return self._solve_shared(velocity, x0, cond)
        from probeflow_eval.core import _tree

        outs = [
            self._solve_shared(velocity, x0[i : i + 1], _tree.take(cond, torch.tensor([i]))) for i in range(x0.shape[0])
        ]
        return SolverOutput(
            x1=torch.cat([o.x1 for o in outs]),
            nfe=torch.cat([o.nfe for o in outs]),
            steps=torch.cat([o.steps for o in outs]),
            similarity=torch.cat([o.similarity for o in outs]),
            calls=sum(o.calls for o in outs),
        )

    def _solve_shared(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        field = _CountedField(velocity, cond, self.name)
        t = torch.tensor([0.0, 1.0], dtype=time_dtype(x0), device=x0.device)
        # step_t makes the last step land on t = 1 instead of stepping past it and interpolating back:
        # a flow network is never evaluated outside the [0, 1] it was trained on.
        options = {"max_num_steps": self.max_steps, "step_t": t[1:]}
        try:
            x1 = odeint(field, x0, t, rtol=self.rtol, atol=self.atol, method="dopri5", options=options)[-1]
        except AssertionError as err:  # torchdiffeq reports step-size trouble with assert
            raise RuntimeError(
                f"{self.name}: the adaptive solve failed ({err}); loosen rtol/atol or raise max_steps"
            ) from None
        return self._fixed(x1, nfe=field.calls, steps=field.accepted, calls=field.calls)
