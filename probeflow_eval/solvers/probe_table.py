from __future__ import annotations

import bisect
import dataclasses

from probeflow_eval.solvers._base import MAX_STEPS, Solver, option, require
from probeflow_eval.solvers._registry import register_solver
from probeflow_eval.solvers.probeflow import ProbeMixin


@register_solver("probe_table")
@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeTableSolver(ProbeMixin, Solver):
    """ProbeFlow's probe with a fitted monotone S -> N table instead of the linear epsilon rule.

    The probe is ProbeFlow's (``v(x0, 0)``, one Euler step of ``probe_dt``, ``v`` there, their cosine S);
    then ``N = n[i]`` for the first threshold ``s[i] > S`` (``n[-1]`` when S is above every threshold), so
    the lowest similarities get the most steps. N == 2 finishes from the probe (NFE 2); otherwise a uniform
    N-step Euler grid restarts from the noise, reusing the first evaluation (NFE N + 1), as in ProbeFlow.
    ``probeflow-eval calibrate --family probe_table`` fits the table on recorded chunks.
    """

    s: tuple[float, ...] = option((0.98, 0.995), "S thresholds, '/'-separated, strictly increasing, in (-1, 1]")
    n: tuple[int, ...] = option((10, 4, 2), "steps per S band, one more than the thresholds, non-increasing, each >= 2")
    probe_dt: float = option(0.5, "length of the Euler probe step, in (0, 1)")
    batch: str = option(
        "per_sample", "per_sample: each sample its own N; min: one N for all, from the batch's smallest S"
    )

    #: N == n_min finishes from the probe (two evaluations: with probe_dt = 0.5 that is exactly Euler-2)
    n_min = 2

    def __post_init__(self) -> None:
        require(len(self.s) >= 1, self.name, "s must list at least one threshold", self.s)
        require(all(-1 < v <= 1 for v in self.s), self.name, "s thresholds must be in (-1, 1]", self.s)
        require(all(a < b for a, b in zip(self.s, self.s[1:])), self.name, "s must strictly increase", self.s)
        require(
            len(self.n) == len(self.s) + 1, self.name, f"n must list len(s) + 1 = {len(self.s) + 1} step counts", self.n
        )
        require(all(k >= 2 for k in self.n), self.name, "every n must be >= 2 (the probe already costs two)", self.n)
        require(max(self.n) <= MAX_STEPS, self.name, f"every n must be <= {MAX_STEPS}", self.n)
        require(
            all(a >= b for a, b in zip(self.n, self.n[1:])),
            self.name,
            "n must not increase with S (a straighter field never gets more steps)",
            self.n,
        )
        require(0 < self.probe_dt < 1, self.name, "probe_dt must be in (0, 1)", self.probe_dt)
        require(self.batch in ("per_sample", "min"), self.name, "batch must be 'per_sample' or 'min'", self.batch)

    def steps_for(self, similarity: float) -> int:
        return self.n[bisect.bisect_right(self.s, similarity)]
