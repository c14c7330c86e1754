from __future__ import annotations

import dataclasses
from typing import Any

import torch

from probeflow_eval.solvers._base import Solver, SolverOutput, Velocity, option, require_steps
from probeflow_eval.solvers._flow_schedule import data_prediction, first_order, log_snr
from probeflow_eval.solvers._registry import register_solver


@register_solver("dpmpp2m")
@dataclasses.dataclass(frozen=True, kw_only=True)
class DPMSolverPP2MSolver(Solver):
    """DPM-Solver++(2M) (Lu et al., arXiv 2211.01095, Algorithm 2) on the flow's data prediction: order 2, n NFE.

    On the uniform grid t_k = k / n, with D_k = x_k + (1 - t_k) v_k (``_flow_schedule``),
    ``x_{k+1} = sigma_{k+1}/sigma_k x_k - alpha_{k+1} (e^{-h_k} - 1) [(1 + 1/(2 r_k)) D_k - 1/(2 r_k) D_{k-1}]`` with
    ``h_k = lambda_{k+1} - lambda_k`` and ``r_k = h_{k-1} / h_k`` in log-SNR. As published, the first step has no
    D_{k-1} and is first order; so is the second, whose r is infinite (lambda_0 = -inf, where diffusers' flow
    sigmas start at sigma = 0.999 instead); and the last, into sigma = 0 (diffusers' ``lower_order_final`` /
    ``final_sigmas_type="zero"``). Its first-order step is exactly Euler on a flow, so n <= 3 is Euler-n.

    No declared order: it tends to 2 only slowly, because the steps next to t = 0 and t = 1 stay O(1) long in
    log-SNR however large n is (measured on the test ODEs: 1.3-2.4 from n = 8 to 64, 1.7-1.8 at n = 512-1000;
    ``tests/test_solvers_multistep.py`` checks that it rises towards 2). Equal to diffusers 0.39's
    ``DPMSolverMultistepScheduler`` on the same grid to 3e-7 (diffusers upcasts to float32).
    """

    n: int = option(10, "number of uniform steps (one velocity evaluation each)")

    def __post_init__(self) -> None:
        require_steps(self.n, self.name)

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        grid = [k / self.n for k in range(self.n + 1)]
        x, previous = x0, None  # previous: (D_{k-1}, h_{k-1}) once it is finite
        for k in range(self.n):
            s, t = grid[k], grid[k + 1]
            d = data_prediction(x, self._eval(velocity, x, self._time(s, x), cond), s)
            h = log_snr(t) - log_snr(s)
            if previous is not None and t < 1.0:
                d_prev, h_prev = previous
                c = h / (2.0 * h_prev)  # 1 / (2 r)
                d_step = torch.add(d * (1.0 + c), d_prev, alpha=-c)
            else:
                d_step = d
            previous = (d, h) if s > 0.0 else None
            x = first_order(x, d_step, s, t)
        return self._fixed(x, nfe=self.n, steps=self.n, calls=self.n)
