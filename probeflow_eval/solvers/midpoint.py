from __future__ import annotations

import dataclasses

from probeflow_eval.solvers._fixed_grid import FixedGridRK, Tableau
from probeflow_eval.solvers._registry import register_solver


@register_solver("midpoint")
@dataclasses.dataclass(frozen=True, kw_only=True)
class MidpointSolver(FixedGridRK):
    """Explicit midpoint (RK2): order 2, 2n NFE."""

    order = 2
    tableau = Tableau(c=(0.0, 0.5), a=((), (0.5,)), b=(0.0, 1.0))
