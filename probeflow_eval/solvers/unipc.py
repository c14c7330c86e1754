from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from probeflow_eval.solvers._base import Solver, SolverOutput, Velocity, option, require_steps
from probeflow_eval.solvers._flow_schedule import data_prediction, first_order, log_snr, phi_scale
from probeflow_eval.solvers._registry import register_solver


def _bh2_coefficients(h: float, order: int) -> list[float]:
    """UniPC's b vector for the B(h) = e^{-h} - 1 ("bh2") variant in data prediction, as diffusers'
    ``UniPCMultistepScheduler`` computes it (``hh = -h``; ``h_phi_k`` the scaled phi functions), in float64."""
    hh = -h
    h_phi_1 = math.expm1(hh)
    h_phi_k, factorial, b = h_phi_1 / hh - 1.0, 1, []
    for i in range(1, order + 1):
        b.append(h_phi_k * factorial / h_phi_1)
        factorial *= i + 1
        h_phi_k = h_phi_k / hh - 1.0 / factorial
    return b


@register_solver("unipc")
@dataclasses.dataclass(frozen=True, kw_only=True)
class UniPCSolver(Solver):
    """UniPC (Zhao et al., arXiv 2302.04867): the order-2 predictor UniP-2 with the corrector UniC, B(h) = bh2,
    on the flow's data prediction: n NFE, order 2 here.

    The corrector reuses the evaluation the next step needs anyway: the field is evaluated at the predicted
    x_k, UniC corrects x_k with it, and the next prediction starts from the corrected x_k with that same
    evaluation, so it costs no extra NFE. As in diffusers' ``UniPCMultistepScheduler`` (``predict_x0``,
    ``solver_type="bh2"``, ``lower_order_final``, flow sigmas): the first step is first order, the last is a
    first-order prediction into sigma = 0 with no correction after it (there is no evaluation at t = 1), and
    terms from the point t = 0 (lambda = -inf) are their limits. With bh2 the order-2 predictor is
    DPM-Solver++(2M)'s step; the corrector is what differs. The last uncorrected first-order step bounds the
    global order at 2 (UniC's order 3 in the interior). That last step lands on its data prediction, which does
    not depend on the corrected x_{n-1} (its weight sigma_1 / sigma_{n-1} is 0), so n = 2 is Euler-2. Equal to
    diffusers 0.39's scheduler on the same grid to 1e-15 (``tests/lerobot_adapter/test_diffusers_solvers.py``).
    """

    order = 2
    order_steps = (64, 128, 256)  # measured on the test ODEs: 1.5-2.7 from n = 8 to 32, 1.8-2.0 from 32 to 1000

    n: int = option(10, "number of uniform steps (one velocity evaluation each)")

    def __post_init__(self) -> None:
        require_steps(self.n, self.name)

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        t = [k / self.n for k in range(self.n + 1)]
        x, x_last, ds, orders = x0, None, [], []  # ds[k]: D at the predicted x_k; orders[k]: step k's order
        for k in range(self.n):
            ds.append(data_prediction(x, self._eval(velocity, x, self._time(t[k], x), cond), t[k]))
            if k > 0:
                x = self._correct(x_last, ds, t, k, orders[k - 1])
            orders.append(min(2, k + 1, self.n - k))
            x_last = x
            x = self._predict(x, ds, t, k, orders[k])
        return self._fixed(x, nfe=self.n, steps=self.n, calls=self.n)

    @staticmethod
    def _predict(x: torch.Tensor, ds: list[torch.Tensor], t: list[float], k: int, order: int) -> torch.Tensor:
        """UniP from t_k to t_{k+1}: the first-order step, plus rho = 1/2 of the divided difference at order 2."""
        out = first_order(x, ds[k], t[k], t[k + 1])
        if order < 2 or t[k - 1] <= 0.0:  # from lambda = -inf the difference term's limit is 0
            return out
        rk = (log_snr(t[k - 1]) - log_snr(t[k])) / (log_snr(t[k + 1]) - log_snr(t[k]))
        return torch.add(out, ds[k - 1] - ds[k], alpha=-phi_scale(t[k], t[k + 1]) * 0.5 / rk)

    @staticmethod
    def _correct(x_prev: torch.Tensor, ds: list[torch.Tensor], t: list[float], k: int, order: int) -> torch.Tensor:
        """UniC at t_k: x_k again from the corrected x_{k-1}, with the evaluation at the predicted x_k."""
        s0, m0, scale = t[k - 1], ds[k - 1], phi_scale(t[k - 1], t[k])
        out = first_order(x_prev, m0, s0, t[k])
        if order < 2:
            return torch.add(out, ds[k] - m0, alpha=-scale * 0.5)
        b1, b2 = _bh2_coefficients(log_snr(t[k]) - log_snr(s0), 2)
        if t[k - 2] <= 0.0:  # rk = -inf: rho_0 -> 0, its difference -> 0, rho_1 -> b1
            return torch.add(out, ds[k] - m0, alpha=-scale * b1)
        rk = (log_snr(t[k - 2]) - log_snr(s0)) / (log_snr(t[k]) - log_snr(s0))
        rho0 = (b1 - b2) / (1.0 - rk)  # R = [[1, 1], [rk, 1]] solved for (rho0, rho1) against (b1, b2)
        out = torch.add(out, ds[k - 2] - m0, alpha=-scale * rho0 / rk)
        return torch.add(out, ds[k] - m0, alpha=-scale * (b1 - rho0))
