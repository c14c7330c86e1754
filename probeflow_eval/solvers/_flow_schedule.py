"""The rectified-flow path in the terms diffusion multistep solvers are written in (DPM-Solver++, UniPC).

This project's time runs from t = 0 (noise) to t = 1 (action) on the path x_t = t x_1 + (1 - t) x_0, so in
diffusion notation alpha_t = t (signal), sigma_t = 1 - t (noise), the log signal-to-noise ratio is
lambda_t = log(t / (1 - t)), and the velocity v predicts the data as D = x + sigma_t v (diffusers' "flow
sigmas": ``x0_pred = sample - sigma_t * model_output``, its model output being -v). At the two ends lambda is
infinite (-inf at the noise, +inf at the action); the steps that touch an end are written in closed form,
which is where the published solvers' first-order start and ``lower_order_final`` land in the limit.
"""

from __future__ import annotations

import math

import torch


def alpha(t: float) -> float:
    return t


def sigma(t: float) -> float:
    return 1.0 - t


def log_snr(t: float) -> float:
    """lambda_t = log(alpha_t / sigma_t); -inf at t = 0 and +inf at t = 1."""
    if t <= 0.0:
        return -math.inf
    if t >= 1.0:
        return math.inf
    return math.log(t) - math.log1p(-t)


def data_prediction(x: torch.Tensor, v: torch.Tensor, t: float) -> torch.Tensor:
    """D = x + sigma_t v: where the straight path through x with velocity v arrives at t = 1."""
    return torch.add(x, v, alpha=sigma(t))


def first_order(x: torch.Tensor, d: torch.Tensor, s: float, t: float) -> torch.Tensor:
    """DPM-Solver++'s first-order (DDIM) step from s to t on the data prediction d at s, for s < 1:
    ``sigma_t / sigma_s x + alpha_t (1 - e^{-h}) d`` with ``alpha_t e^{-h} = alpha_s sigma_t / sigma_s``, finite at
    both ends. On a flow it is exactly the Euler step ``x + (t - s) v``."""
    ratio = sigma(t) / sigma(s)
    return torch.add(x * ratio, d, alpha=alpha(t) - alpha(s) * ratio)


def phi_scale(s: float, t: float) -> float:
    """``alpha_t (e^{-h} - 1)`` for the step s -> t (h = lambda_t - lambda_s): the factor both solvers put in front
    of their data-prediction corrections, finite at both ends."""
    return alpha(s) * sigma(t) / sigma(s) - alpha(t)
