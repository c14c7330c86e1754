"""The decision rule of ``probeflow-eval recommend``, on closed-loop evidence only (README "Which solver for my
policy"). Pure functions of run summaries and episode records, so every branch is tested on synthetic evidence.

Terms, all measured on the confirmation seeds (never the seeds the offline screen chose settings on):

- the **reference** R (``euler:n=50`` unless given): its success and Wilson 95 % interval;
- **reaching** R: a mean success >= the low end of R's interval (the test the reports' verdict uses);
- the **comparator** E*: the cheapest fixed Euler that reaches R (found by :func:`ladder_search`);
- **significantly below** X: fewer successes than X on the same episodes, with McNemar's exact p < alpha.

Objectives (``--match``, ``--nfe-budget B``, ``--ms-budget M``) each pick the cheapest *eligible* candidate:

- ``match``: eligible = reaches R, and is significantly below neither R nor E*; cost = NFE per chunk.
- ``nfe`` / ``ms``: the candidates within the budget (mean NFE <= B, or mean total ms per chunk <= M); among
  them, eligible = not significantly below the most successful one; cost = NFE (or ms). When nothing fits the
  budget, the cheapest candidate measured is named, with that said (branch ``over_budget``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

from probeflow_eval.aggregate import Paired, SolverSummary, euler_steps, paired
from probeflow_eval.records import EpisodeRecord
from probeflow_eval.registry import Registry

ALPHA = 0.05


@dataclasses.dataclass(frozen=True)
class Objective:
    """What "cheapest" means, and the budget (None for ``match``)."""

    name: str  #: "match", "nfe" or "ms"
    budget: float | None = None

    def __post_init__(self) -> None:
        if self.name not in ("match", "nfe", "ms"):
            raise ValueError(f"objective must be match, nfe or ms, got {self.name!r}")
        if (self.budget is None) != (self.name == "match"):
            raise ValueError(f"the {self.name} objective {'takes no' if self.name == 'match' else 'needs a'} budget")

    @property
    def cost_name(self) -> str:
        return "total ms per chunk" if self.name == "ms" else "NFE per chunk"

    def cost(self, s: SolverSummary) -> float:
        return s.total_ms if self.name == "ms" else s.nfe

    def describe(self) -> str:
        if self.name == "match":
            return "match the reference's success for the fewest NFE"
        unit = "ms per chunk (encoder + solver, batch 1)" if self.name == "ms" else "NFE per chunk"
        return f"the best success within {self.budget:g} {unit}, for the least cost"


@dataclasses.dataclass(frozen=True)
class Row:
    """One candidate of the evidence table."""

    summary: SolverSummary
    role: str  #: "reference", "euler" (a rung of the ladder) or "screened" (an offline shortlist pick)
    versus_comparator: Paired | None  #: against E*, on the same episodes (None for E* itself)
    versus_reference: Paired | None
    eligible: bool
    why: str  #: why it is or is not eligible, in a few words


@dataclasses.dataclass(frozen=True)
class Decision:
    objective: Objective
    reference: SolverSummary
    comparator: SolverSummary  #: E*, the cheapest fixed Euler reaching the reference
    chosen: SolverSummary
    branch: str  #: which branch of the rule decided (see DECIDERS and "over_budget")
    rows: list[Row]
    reason: str  #: one sentence: why ``chosen``

    @property
    def spec(self) -> str:
        return self.chosen.solver


def reaches(s: SolverSummary, reference: SolverSummary) -> bool:
    return s.success_mean >= reference.success_ci95[0]


def significantly_below(p: Paired | None, alpha: float = ALPHA) -> bool:
    """``p`` is (candidate, other): the candidate solved fewer of the shared episodes, with p < alpha."""
    return p is not None and p.episodes > 0 and p.difference < 0 and p.p_value < alpha


def comparator(summaries: Sequence[SolverSummary], reference: SolverSummary) -> SolverSummary:
    """E*: the fewest-step fixed Euler reaching the reference; the reference itself when no Euler does."""
    eulers = sorted((s for s in summaries if euler_steps(s.solver) is not None), key=lambda s: euler_steps(s.solver))
    return next((e for e in eulers if reaches(e, reference)), reference)


Versus = Callable[[SolverSummary, SolverSummary], "Paired | None"]  #: (a, b) -> a against b, episode by episode
Verdicts = dict[str, tuple[bool, str]]  #: spec -> (eligible, why)
#: (objective, summaries, reference, E*, versus) -> (verdicts, branch)
Decider = Callable[[Objective, list[SolverSummary], SolverSummary, SolverSummary, Versus], tuple[Verdicts, str]]
DECIDERS: Registry[Decider] = Registry("recommend objective")


@DECIDERS.register("match")
def _match(
    objective: Objective,
    summaries: list[SolverSummary],
    reference: SolverSummary,
    best_euler: SolverSummary,
    versus: Versus,
) -> tuple[Verdicts, str]:
    verdicts: Verdicts = {}
    for s in summaries:
        if not reaches(s, reference):
            verdicts[s.solver] = (False, f"below the reference's interval (< {100 * reference.success_ci95[0]:.1f}%)")
        elif significantly_below(versus(s, reference)):
            verdicts[s.solver] = (False, "significantly below the reference")
        elif significantly_below(versus(s, best_euler)):
            verdicts[s.solver] = (False, f"significantly below {best_euler.label}")
        else:
            verdicts[s.solver] = (True, "reaches the reference, not significantly below it or the comparator")
    return verdicts, "match"


def _within_budget(
    objective: Objective,
    summaries: list[SolverSummary],
    reference: SolverSummary,
    best_euler: SolverSummary,
    versus: Versus,
) -> tuple[Verdicts, str]:
    budget = float(objective.budget or 0.0)  # set for every budget objective (Objective checks it)
    inside = [s for s in summaries if objective.cost(s) <= budget + 1e-9]
    if not inside:
        return {s.solver: (False, f"over the budget of {objective.budget:g}") for s in summaries}, "over_budget"
    best = max(inside, key=lambda s: (s.success_mean, -objective.cost(s)))
    verdicts: Verdicts = {}
    for s in summaries:
        if objective.cost(s) > budget + 1e-9:
            verdicts[s.solver] = (False, f"over the budget of {objective.budget:g}")
        elif significantly_below(versus(s, best)):
            verdicts[s.solver] = (False, f"significantly below {best.label}, the best within the budget")
        else:
            verdicts[s.solver] = (True, f"within the budget, not significantly below {best.label}")
    return verdicts, objective.name


DECIDERS.register("nfe")(_within_budget)
DECIDERS.register("ms")(_within_budget)


def decide(
    objective: Objective,
    summaries: Sequence[SolverSummary],
    records: Sequence[EpisodeRecord],
    reference_spec: str,
    roles: dict[str, str] | None = None,
) -> Decision:
    """The one spec to use, and why, from the confirmation stage's summaries and records."""
    summaries = list(summaries)
    by_spec = {s.solver: s for s in summaries}
    if reference_spec not in by_spec:
        raise ValueError(f"the evidence holds no closed-loop result for the reference {reference_spec}")
    reference = by_spec[reference_spec]
    best_euler = comparator(summaries, reference)
    cache: dict[tuple[str, str], Paired | None] = {}

    def versus(a: SolverSummary, b: SolverSummary) -> Paired | None:
        if a.solver == b.solver:
            return None
        if (a.solver, b.solver) not in cache:
            cache[(a.solver, b.solver)] = paired(records, a.solver, b.solver)
        return cache[(a.solver, b.solver)]

    verdicts, branch = DECIDERS.get(objective.name)(objective, summaries, reference, best_euler, versus)
    eligible = [s for s in summaries if verdicts[s.solver][0]]
    if branch == "over_budget":
        chosen = min(summaries, key=lambda s: (objective.cost(s), -s.success_mean))
    else:
        chosen = cheapest(objective, eligible, versus)
    roles = roles or {}
    rows = [
        Row(
            s,
            "reference" if s.solver == reference_spec else roles.get(s.solver, "euler"),
            versus(s, best_euler),
            versus(s, reference),
            verdicts[s.solver][0],
            verdicts[s.solver][1],
        )
        for s in summaries
    ]
    reason = _reason(objective, branch, chosen, eligible, reference)
    tied = [s.label for s in eligible if s is not chosen and abs(objective.cost(s) - objective.cost(chosen)) < 1e-9]
    if tied and branch != "over_budget":
        if euler_steps(chosen.solver) is not None:
            reason += f"; {', '.join(tied)} cost the same, and none solved significantly more of the same episodes"
        else:
            reason += f"; the most successful of those tied at that cost ({', '.join(tied)})"
    return Decision(objective, reference, best_euler, chosen, branch, rows, reason)


def significantly_above(p: Paired | None, alpha: float = ALPHA) -> bool:
    return p is not None and p.episodes > 0 and p.difference > 0 and p.p_value < alpha


def cheapest(objective: Objective, eligible: list[SolverSummary], versus: Versus) -> SolverSummary:
    """The eligible candidate of least cost. Among those tied at it, the fixed Euler (the simplest schedule to
    deploy), unless another solved significantly more of the same episodes: a higher success that McNemar cannot
    tell from chance does not displace it (it would not hold on other seeds)."""
    least = min(objective.cost(s) for s in eligible)
    tied = [s for s in eligible if objective.cost(s) <= least + 1e-9]
    eulers = sorted((s for s in tied if euler_steps(s.solver) is not None), key=lambda s: euler_steps(s.solver))
    if not eulers:
        return max(tied, key=lambda s: s.success_mean)
    better = [s for s in tied if significantly_above(versus(s, eulers[0]))]
    return max(better, key=lambda s: s.success_mean) if better else eulers[0]


def _kind(spec: str) -> str:
    from probeflow_eval.aggregate import solver_family

    family = solver_family(spec)
    if family == "euler":
        return "a fixed Euler"
    return "an adaptive schedule" if family in ("probeflow", "probe_table") else f"a fixed {family} schedule"


def _reason(
    objective: Objective, branch: str, chosen: SolverSummary, eligible: list[SolverSummary], reference: SolverSummary
) -> str:
    cost = f"{objective.cost(chosen):.3g} {objective.cost_name}"
    if branch == "over_budget":
        return (
            f"no candidate fits the budget of {objective.budget:g} {objective.cost_name}; {chosen.label} is the "
            f"cheapest measured ({cost}, {100 * chosen.success_mean:.1f}% success): raise the budget"
        )
    kind = _kind(chosen.solver)
    others = len(eligible) - 1
    reach = "reaches" if reaches(chosen, reference) else "does not reach"
    return (
        f"{chosen.label} ({kind}) is the cheapest of the {others + 1} eligible candidate(s) at {cost}, "
        f"{100 * chosen.success_mean:.1f}% success; it {reach} {reference.label}'s interval "
        f"(>= {100 * reference.success_ci95[0]:.1f}%)"
    )


# ------------------------------------------------------------------ the comparator, closed loop
#: Euler step counts the closed-loop search may try (below the reference's own count).
LADDER = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 25, 32, 40, 50, 64, 80, 100)


def ladder_search(reaches_at: Callable[[int], bool], top: int, rungs: Sequence[int] = LADDER) -> int:
    """The fewest Euler steps on ``rungs`` (below ``top``, which reaches by definition) for which ``reaches_at``
    is True, found by galloping up from 1 (1, 2, 4, 8, ... rungs) and bisecting the last gap: about
    ``2 log2`` of the answer's rank closed-loop runs, fewest when the answer is cheap. Assumes success grows
    with the step count, which is what makes one run per rung enough; ``top`` when no rung below it reaches."""
    below = sorted(r for r in set(rungs) if r < top)
    if not below:
        return top
    lo, i, step = -1, 0, 1  # below[lo] fails (-1: none tried); below[i] is the next to try
    while i < len(below) and not reaches_at(below[i]):
        lo, i, step = i, min(i + step, len(below)), step * 2
    hi = i  # below[hi] reaches (len(below): the top is the first that does)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if reaches_at(below[mid]):
            hi = mid
        else:
            lo = mid
    return below[hi] if hi < len(below) else top


def percent(x: float) -> str:
    return "-" if math.isnan(x) else f"{100 * x:.1f}"
