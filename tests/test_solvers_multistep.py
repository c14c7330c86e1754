"""DPM-Solver++(2M) and UniPC on the flow: hand-derived numbers, and DPM-Solver++(2M)'s slow approach to order 2
(the registry's tests cover accounting, batching, non-finite fields, specs and UniPC's order)."""

from __future__ import annotations

import math

import pytest
import torch
from problems import PROBLEMS

from probeflow_eval.solvers import make_solver

GROWTH = lambda x, t, cond: x  # dx/dt = x: x(1) = e x(0)  # noqa: E731


def _solve(spec: str, x0: float = 1.0) -> float:
    return make_solver(spec).solve(GROWTH, torch.tensor([[x0]], dtype=torch.float64)).x1.item()


def test_dpmpp2m_on_four_steps_equals_the_hand_derivation():
    # t = 0, 1/4, 1/2, 3/4, 1; D = x + (1 - t) v. Steps 0 and 1 are Euler (the second's r is infinite): 1.25, 1.5625.
    # Step 2: D_1 = 1.25 * 1.75 = 2.1875, D_2 = 1.5625 * 1.5 = 2.34375, h_1 = h_2 = log 3, so 1/(2r) = 1/2 and
    # D = 1.5 D_2 - 0.5 D_1 = 2.421875; x_3 = (1/4)/(1/2) x_2 + (3/4 - (1/2)(1/2)) D = 0.78125 + 1.2109375.
    # Step 3 lands on its data prediction: x_4 = x_3 (1 + 1/4) = 2.490234375 (Euler-4: 2.44140625, e: 2.71828).
    assert _solve("dpmpp2m:n=4") == pytest.approx(2.490234375, abs=1e-12)
    assert _solve("euler:n=4") == pytest.approx(1.25**4, abs=1e-12)


def test_unipc_on_three_steps_equals_the_hand_derivation():
    # t = 0, 1/3, 2/3, 1. Step 0: Euler, x_1 = 4/3, D_0 = 2. Step 1: D_1 = (4/3)(5/3) = 20/9 at the predicted x_1;
    # UniC (order 1, from lambda = -inf): x_1 = 4/3 + (1/3)(1/2)(D_1 - D_0) = 4/3 + 1/27 = 37/27; UniP-2's
    # difference from t = 0 vanishes, so x_2 = (1/3)/(2/3) x_1 + (2/3 - (1/3)(1/2)) D_1 = 37/54 + 10/9.
    # Step 2: D_2 = x_2 (1 + 1/3) at the predicted x_2; x_3 = D_2, whatever UniC made of x_2 (its weight is 0).
    x2 = 37 / 54 + 10 / 9
    assert _solve("unipc:n=3") == pytest.approx(x2 * 4 / 3, abs=1e-12)
    assert _solve("unipc:n=2") == pytest.approx(_solve("euler:n=2"), abs=1e-15)  # its correction is discarded


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
def test_dpmpp2m_converges_towards_order_two(problem):
    x0, cond = problem.make(8, torch.Generator().manual_seed(0))
    exact = problem.exact(x0, cond)
    ns = (128, 256, 512, 1000)
    errors = [(make_solver("dpmpp2m", n=n).solve(problem.velocity, x0, cond).x1 - exact).abs().max().item() for n in ns]
    orders = [math.log(a / b) / math.log(m / k) for a, b, k, m in zip(errors, errors[1:], ns, ns[1:])]
    assert all(1.4 < o < 2.1 for o in orders), orders  # a first-order slip would show ~1
    assert orders[-1] > orders[0] - 0.05, orders  # rising towards 2, not falling away
