from __future__ import annotations

import dataclasses

from probeflow_eval.solvers._fixed_grid import FixedGridRK, Tableau
from probeflow_eval.solvers._registry import register_solver


@register_solver("heun")
@dataclasses.dataclass(frozen=True, kw_only=True)
class HeunSolver(FixedGridRK):
    """Heun's method (explicit trapezoid, RK2): order 2, 2n NFE."""

    order = 2
    tableau = Tableau(c=(0.0, 1.0), a=((), (1.0,)), b=(0.5, 0.5))
