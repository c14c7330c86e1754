"""Flow-matching ODE solvers: batched, per-sample step counts, honest NFE accounting.

>>> import torch
>>> from probeflow_eval.solvers import make_solver
>>> solver = make_solver("probeflow:epsilon=0.008")
>>> velocity = lambda x, t, cond: cond - x            # any velocity(x, t, cond) -> v shaped like x
>>> x0, cond = torch.randn(4, 16, 7), torch.zeros(4, 16, 7)
>>> out = solver.solve(velocity, x0, cond)            # out.x1, out.nfe, out.steps, out.similarity
>>> out.x1.shape, out.nfe.tolist(), out.steps.tolist()  # a straight field: S = 1, so N = n_min, finished from the probe
(torch.Size([4, 16, 7]), [2, 2, 2, 2], [2, 2, 2, 2])

A new solver is one small class in its own file, registered with ``@register_solver("name")``, plus its
import line below.
"""

from probeflow_eval.solvers._base import NonFiniteVelocityError, OptionInfo, Solver, SolverOutput, Velocity
from probeflow_eval.solvers._registry import (
    SOLVERS,
    canonical_spec,
    list_solvers,
    make_solver,
    parse_spec,
    register_solver,
)
from probeflow_eval.solvers.ab2 import AB2Solver
from probeflow_eval.solvers.dense_jump import DenseJumpSolver
from probeflow_eval.solvers.dpmpp2m import DPMSolverPP2MSolver

# Registration happens on import; one line per solver.
from probeflow_eval.solvers.euler import EulerSolver
from probeflow_eval.solvers.heun import HeunSolver
from probeflow_eval.solvers.midpoint import MidpointSolver
from probeflow_eval.solvers.probe_table import ProbeTableSolver
from probeflow_eval.solvers.probeflow import ProbeFlowSolver
from probeflow_eval.solvers.rk4 import RK4Solver
from probeflow_eval.solvers.rk45 import RK45Solver
from probeflow_eval.solvers.schedule import ScheduleSolver
from probeflow_eval.solvers.unipc import UniPCSolver

__all__ = [
    "SOLVERS",
    "AB2Solver",
    "DPMSolverPP2MSolver",
    "DenseJumpSolver",
    "EulerSolver",
    "HeunSolver",
    "MidpointSolver",
    "NonFiniteVelocityError",
    "OptionInfo",
    "ProbeFlowSolver",
    "ProbeTableSolver",
    "RK45Solver",
    "RK4Solver",
    "ScheduleSolver",
    "Solver",
    "SolverOutput",
    "UniPCSolver",
    "Velocity",
    "canonical_spec",
    "list_solvers",
    "make_solver",
    "parse_spec",
    "register_solver",
]
