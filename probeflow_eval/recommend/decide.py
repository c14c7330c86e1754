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

Before any objective, the evidence must be able to separate candidates (:data:`EVIDENCE_CHECKS`): when the
reference solved none of its episodes (every candidate trivially reaches it), solved all of them under
``match`` (a ceiling: the closed loop cannot show what fewer steps cost), or its Wilson 95 % interval is wider
than :data:`MAX_CI_WIDTH`, no spec is given (branch ``uninformative``): the decision says why, and how many
episodes per solver would make the evidence informative (:func:`episodes_needed`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence

from probeflow_eval.core.registry import Registry
from probeflow_eval.results.aggregate import Paired, SolverSummary, euler_steps, mcnemar_exact, paired, wilson
from probeflow_eval.results.records import EpisodeRecord

ALPHA = 0.05
#: The widest Wilson 95 % interval of the reference (50 points) that the rule still decides on: wider, the
#: confirmation ran too few episodes to tell candidates apart, and no spec is given.
MAX_CI_WIDTH = 0.5
UNINFORMATIVE = "uninformative"  #: the branch that gives no spec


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
    chosen: SolverSummary | None  #: None on the ``uninformative`` branch: the evidence cannot name one
    branch: str  #: which branch of the rule decided (see DECIDERS, "over_budget" and UNINFORMATIVE)
    rows: list[Row]
    reason: str  #: one sentence: why ``chosen`` (or why none)
    episodes_needed: int | None = None  #: uninformative: episodes per solver that would separate candidates

    @property
    def spec(self) -> str | None:
        return self.chosen.solver if self.chosen is not None else None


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


@DECIDERS.register(UNINFORMATIVE)
def _uninformative(
    objective: Objective,
    summaries: list[SolverSummary],
    reference: SolverSummary,
    best_euler: SolverSummary,
    versus: Versus,
) -> tuple[Verdicts, str]:
    """What decides when an evidence check fails, for every objective: no candidate is eligible."""
    return {s.solver: (False, "the evidence cannot separate candidates") for s in summaries}, UNINFORMATIVE


# ------------------------------------------------------------------ can the evidence separate candidates?
#: (objective, reference) -> why the confirmation episodes cannot separate candidates, in one sentence (None:
#: they can). Every check runs, in name order, before the objective's decider; the first to object decides.
EvidenceCheck = Callable[[Objective, SolverSummary], "str | None"]
EVIDENCE_CHECKS: Registry[EvidenceCheck] = Registry("recommend evidence check")


def min_discordant(alpha: float = ALPHA) -> int:
    """The fewest discordant pairs, all one way, for which McNemar's exact test gives p < alpha (6 at 0.05)."""
    return next(k for k in itertools.count(1) if mcnemar_exact(k, 0) < alpha)


def _width(rate: float, n: int) -> float:
    low, high = wilson(round(rate * n), n)
    return high - low


def episodes_needed(rate: float, bound: float = MAX_CI_WIDTH) -> int:
    """Episodes per solver at which evidence at success ``rate`` separates candidates: the Wilson 95 % interval
    at that rate is at most ``bound`` wide, and the fewest losses McNemar's exact test calls significant
    (:func:`min_discordant`) are at most ``bound`` of the episodes.

    >>> episodes_needed(0.5), episodes_needed(0.9), episodes_needed(0.5, bound=0.2)
    (12, 12, 93)
    """
    n = math.ceil(min_discordant() / bound)
    while _width(rate, n) > bound:
        n += 1
    return n


@EVIDENCE_CHECKS.register("ceiling")
def _ceiling(objective: Objective, reference: SolverSummary) -> str | None:
    if objective.name != "match" or reference.success_mean < 1:
        return None  # a budget compares candidates with the best within it, not with the reference
    needed = episodes_needed(1.0)
    more = f", at least {needed} episodes per solver" if needed > reference.episodes else ""
    return (
        f"{reference.label} solved all {reference.episodes} of its episodes, a ceiling: the closed loop cannot "
        f"show what fewer steps cost; confirm on tasks (or --max-steps) where it sometimes fails{more}"
    )


@EVIDENCE_CHECKS.register("floor")
def _floor(objective: Objective, reference: SolverSummary) -> str | None:
    if reference.success_mean > 0:
        return None
    return (
        f"{reference.label} solved none of its {reference.episodes} episodes, so every candidate trivially reaches "
        "it, and more episodes cannot change that: check the policy, --max-steps and --protocol"
    )


@EVIDENCE_CHECKS.register("width")
def _wide(objective: Objective, reference: SolverSummary) -> str | None:
    low, high = reference.success_ci95
    if not high - low > MAX_CI_WIDTH:
        return None
    rate = reference.success_mean
    return (
        f"{reference.label}'s 95% interval over its {reference.episodes} episodes ({percent(low)}-{percent(high)}%) "
        f"is {100 * (high - low):.0f} points wide, over the {100 * MAX_CI_WIDTH:.0f} the rule decides on: run at "
        f"least {episodes_needed(rate)} episodes per solver (tasks x confirmation seeds x --episodes), where the "
        f"interval at {percent(rate)}% is narrower and a loss of {min_discordant()} episodes, the fewest McNemar's "
        f"exact test calls significant at p < {ALPHA:g}, is at most {100 * MAX_CI_WIDTH:.0f} points"
    )


def uninformative(objective: Objective, reference: SolverSummary) -> str | None:
    """Why the evidence cannot separate candidates (the first check to object), or None."""
    return next((why for _, check in EVIDENCE_CHECKS.items() if (why := check(objective, reference))), None)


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

    why_not = uninformative(objective, reference)
    decider = DECIDERS.get(UNINFORMATIVE if why_not else objective.name)
    verdicts, branch = decider(objective, summaries, reference, best_euler, versus)
    eligible = [s for s in summaries if verdicts[s.solver][0]]
    chosen = _choose(objective, branch, summaries, eligible, versus)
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
    if chosen is None:
        needed = episodes_needed(reference.success_mean) if reference.success_mean > 0 else 0
        more = needed if needed > reference.episodes else None  # None: more episodes alone would not help
        return Decision(objective, reference, best_euler, None, branch, rows, str(why_not), more)
    reason = _reason(objective, branch, chosen, eligible, reference)
    tied = [s.label for s in eligible if s is not chosen and abs(objective.cost(s) - objective.cost(chosen)) < 1e-9]
    if tied and branch != "over_budget":
        if euler_steps(chosen.solver) is not None:
            reason += f"; {', '.join(tied)} cost the same, and none solved significantly more of the same episodes"
        else:
            reason += f"; the most successful of those tied at that cost ({', '.join(tied)})"
    return Decision(objective, reference, best_euler, chosen, branch, rows, reason)


def _choose(
    objective: Objective, branch: str, summaries: list[SolverSummary], eligible: list[SolverSummary], versus: Versus
) -> SolverSummary | None:
    if branch == UNINFORMATIVE:
        return None
    if branch == "over_budget":
        return min(summaries, key=lambda s: (objective.cost(s), -s.success_mean))
    return cheapest(objective, eligible, versus)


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
    from probeflow_eval.results.aggregate import solver_family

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
