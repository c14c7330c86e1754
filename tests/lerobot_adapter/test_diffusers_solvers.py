"""Our DPM-Solver++(2M) and UniPC equal diffusers' schedulers (installed here with lerobot) on the same time grid,
with diffusers' flow sigmas (sigma = 1 - t), data prediction, the zero final sigma and lower-order final steps."""

from __future__ import annotations

import pytest
import torch

from probeflow_eval.solvers import make_solver

diffusers = pytest.importorskip("diffusers")


def velocity(x, t, cond):  # a nonlinear, time-varying field: rotation at rate (1 + t) plus a pull towards cond
    rate = (1 + t).view(-1, 1, 1).to(x.dtype)
    return rate * torch.stack([-x[..., 1], x[..., 0]], dim=-1) + (cond - x) * x.abs()


def _diffusers(scheduler, x0, cond, n):
    grid = [k / n for k in range(n + 1)]
    scheduler.set_timesteps(n)
    scheduler.sigmas = torch.tensor([1 - t for t in grid], dtype=torch.float64)  # ours, instead of 0.999, ...
    scheduler.timesteps = torch.tensor([1000 * (1 - t) for t in grid[:-1]], dtype=torch.float64)
    x = x0.clone()
    for k in range(n):
        v = velocity(x, torch.full((x.shape[0],), grid[k], dtype=torch.float64), cond)
        x = scheduler.step(-v, scheduler.timesteps[k], x).prev_sample  # diffusers' flow output is -v
    return x


CASES = {
    "dpmpp2m": (
        lambda: diffusers.DPMSolverMultistepScheduler(
            use_flow_sigmas=True,
            prediction_type="flow_prediction",
            final_sigmas_type="zero",
            solver_order=2,
            algorithm_type="dpmsolver++",
            lower_order_final=True,
        ),
        3e-6,  # diffusers upcasts the sample to float32 in each step
    ),
    "unipc": (
        lambda: diffusers.UniPCMultistepScheduler(
            use_flow_sigmas=True,
            prediction_type="flow_prediction",
            final_sigmas_type="zero",
            solver_order=2,
            solver_type="bh2",
            predict_x0=True,
            lower_order_final=True,
        ),
        1e-12,
    ),
}


@pytest.mark.parametrize("n", [2, 3, 4, 7, 16])
@pytest.mark.parametrize("name", sorted(CASES))
def test_the_solver_equals_diffusers_scheduler_on_the_same_grid(name, n):
    make, tolerance = CASES[name]
    gen = torch.Generator().manual_seed(n)
    x0 = torch.randn(5, 3, 2, generator=gen, dtype=torch.float64)
    cond = torch.randn(5, 3, 2, generator=gen, dtype=torch.float64)
    ours = make_solver(name, n=n).solve(velocity, x0, cond)
    theirs = _diffusers(make(), x0, cond, n)
    assert (ours.x1 - theirs).abs().max().item() < tolerance
    assert ours.nfe.tolist() == [n] * 5 and ours.calls == n
