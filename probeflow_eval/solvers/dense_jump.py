from __future__ import annotations

import dataclasses

from probeflow_eval.solvers._base import option, require, require_steps
from probeflow_eval.solvers._registry import register_solver
from probeflow_eval.solvers._time_grid import TimeGridEuler


@register_solver("dense_jump")
@dataclasses.dataclass(frozen=True, kw_only=True)
class DenseJumpSolver(TimeGridEuler):
    """Dense-Jump (arXiv 2509.13574): n - 1 uniform Euler steps up to t_jump, then one step to 1 (n NFE).

    The grid is ``0, t_jump/(n-1), ..., t_jump, 1``: the single last step skips the region near t = 1,
    where a flow-matching field is least regular. No convergence order in n: the last step keeps its
    length 1 - t_jump however large n is. The defaults are ours; the paper tunes both per task.
    """

    n: int = option(5, "velocity evaluations: n - 1 dense steps and the jump")
    t_jump: float = option(0.6, "where the dense steps end and the single jump to 1 starts, in (0, 1)")

    def __post_init__(self) -> None:
        require(self.n >= 2, self.name, "n must be >= 2 (at least one dense step before the jump)", self.n)
        require_steps(self.n, self.name, low=2)
        require(0 < self.t_jump < 1, self.name, "t_jump must be in (0, 1)", self.t_jump)

    @property
    def grid(self) -> tuple[float, ...]:
        dense = self.n - 1
        return tuple(self.t_jump * k / dense for k in range(dense)) + (self.t_jump, 1.0)
