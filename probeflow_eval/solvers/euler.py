from __future__ import annotations

import dataclasses

from probeflow_eval.solvers._fixed_grid import FixedGridRK, Tableau
from probeflow_eval.solvers._registry import register_solver


@register_solver("euler")
@dataclasses.dataclass(frozen=True, kw_only=True)
class EulerSolver(FixedGridRK):
    """Forward Euler, the default of pi0/SmolVLA/GR00T: order 1, n NFE."""

    order = 1
    tableau = Tableau(c=(0.0,), a=((),), b=(1.0,))
