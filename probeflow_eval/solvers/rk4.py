from __future__ import annotations

import dataclasses

from probeflow_eval.solvers._fixed_grid import FixedGridRK, Tableau
from probeflow_eval.solvers._registry import register_solver


@register_solver("rk4")
@dataclasses.dataclass(frozen=True, kw_only=True)
class RK4Solver(FixedGridRK):
    """Classic fourth-order Runge-Kutta: order 4, 4n NFE."""

    order = 4
    tableau = Tableau(
        c=(0.0, 0.5, 0.5, 1.0), a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), b=(1 / 6, 1 / 3, 1 / 3, 1 / 6)
    )
