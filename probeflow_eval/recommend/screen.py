"""The offline screen of ``recommend``: every tunable family replayed on the calibration seeds' chunks, and the
shortlist of settings worth a closed-loop run.

The screen measures each family's candidate settings (``probeflow_eval.offline.calibrate.FAMILIES``: the ProbeFlow
epsilon grid on ``n_max`` 10 and 20, ``probe_table`` fits, AB2 n, Dense-Jump n and t_jump, Heun, midpoint and
RK4 n) on the fit seed's
chunks, against ``euler:n=200``, with Euler 1-50 beside them. No simulator runs: the screen is minutes.

The shortlist is made once the closed loop has found E*, the cheapest fixed Euler that reaches the reference
(:func:`probeflow_eval.recommend.decide.ladder_search`). E*'s offline error is the accuracy the policy needs,
so per family it keeps the cheapest setting that meets that error, if it costs fewer NFE than E*, and the most
accurate setting that costs no more NFE than E*, if it is more accurate than E*. With an NFE budget it keeps
each family's most accurate setting within the budget instead. The picks are re-measured on the held-out
calibration seed, and the closed loop on fresh seeds decides.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from probeflow_eval.offline.calibrate import FAMILIES, Measured, SeedChunks, pick
from probeflow_eval.offline.fidelity import DEFAULT_REFERENCE, RecordedRun

#: (family, base spec) screened, in this order; euler is measured for every n from the Euler errors.
SCREENED = (
    ("probeflow", ""),
    ("probeflow", "probeflow:n_max=20"),
    ("probe_table", ""),
    ("ab2", ""),
    ("dense_jump", ""),
    ("heun", ""),
    ("midpoint", ""),
    ("rk4", ""),
    ("dpmpp2m", ""),
    ("unipc", ""),
    ("grid", ""),
)
#: Not screened: ``rk45`` (its step control spends 80-110 NFE per chunk on the bundled policies, never a cheap
#: answer) and ``schedule`` (a free time grid: ``grid`` calibrates it per step count, ``dense_jump`` is a tuned form).


def family_label(family: str, base: str) -> str:
    return f"{family} ({base})" if base else family


def screen(
    run: Path,
    fit_seeds: list[int],
    test_seeds: list[int],
    check: Callable[[], None] = lambda: None,
    progress: bool = True,
) -> dict[str, Any]:
    """Every screened family's settings on the fit seeds (and Euler 1-50 on fit and test), as JSON.

    ``check`` is called between measurements (it raises to stop: Ctrl-C lands within one replay)."""
    from probeflow_eval.core._progress import progress_bar
    from probeflow_eval.policies import set_single_thread

    set_single_thread()
    recorded = RecordedRun.open(run)
    fit = SeedChunks(recorded.replay(fit_seeds), DEFAULT_REFERENCE)
    test = SeedChunks(recorded.replay(test_seeds), DEFAULT_REFERENCE) if test_seeds != fit_seeds else fit
    families: dict[str, list[dict[str, float | str]]] = {}
    with progress_bar(progress) as bar:
        handle = bar.add_task("screen: Euler 1-50", total=None, sr="")
        euler = {"fit": fit.euler, "test": test.euler}  # the Euler errors first: probe_table fits on them
        proposals = [(family, base, FAMILIES.get(family)(fit, base)) for family, base in SCREENED]
        bar.update(handle, total=sum(len(specs) for *_, specs in proposals), completed=0)
        for family, base, specs in proposals:
            points = []
            for spec in specs:
                check()
                points.append(dataclasses.asdict(fit.measure(spec)))
                bar.update(handle, advance=1, description=f"screen: {family_label(family, base)}")
            families[family_label(family, base)] = points
    return {
        "reference": DEFAULT_REFERENCE,
        "fit_seeds": fit_seeds,
        "test_seeds": test_seeds,
        "fit_chunks": len(fit.replay.chunks),
        "test_chunks": len(test.replay.chunks),
        "euler_fit": [_euler_point(euler["fit"], n) for n in range(1, len(euler["fit"]) + 1)],
        "euler_test": [_euler_point(euler["test"], n) for n in range(1, len(euler["test"]) + 1)],
        "families": families,
    }


def _euler_point(errors: Any, n: int) -> dict[str, float | str]:
    return dataclasses.asdict(Measured.of(f"euler:n={n}", float(n), errors[n - 1]))


def measured(points: list[dict[str, Any]]) -> list[Measured]:
    return [Measured(p["spec"], p["nfe"], p["error_mean"], p["error_p95"]) for p in points]


@dataclasses.dataclass(frozen=True)
class Pick:
    """One shortlisted setting: which family, why, and its offline numbers on the fit and held-out seeds."""

    family: str
    why: str
    fit: Measured
    test: Measured | None = None


def shortlist(screened: dict[str, Any], euler_steps: int, nfe_budget: float | None, limit: int) -> list[Pick]:
    """The settings to confirm closed loop (at most ``limit``, cheapest first): see the module's docstring."""
    target = screened["euler_fit"][min(euler_steps, len(screened["euler_fit"])) - 1]["error_mean"]
    picks: dict[str, Pick] = {}
    for family, points in screened["families"].items():
        options = measured(points)
        if nfe_budget is not None:
            best = pick(options, "mean", None, nfe_budget)
            if best is not None:
                picks.setdefault(best.spec, Pick(family, f"least error within {nfe_budget:g} NFE", best))
            continue
        cheap = pick(options, "mean", target, None)
        if cheap is not None and cheap.nfe < euler_steps:
            why = f"meets Euler-{euler_steps}'s offline error ({target:.4g}) for fewer NFE"
            picks.setdefault(cheap.spec, Pick(family, why, cheap))
        accurate = pick(options, "mean", None, float(euler_steps))
        if accurate is not None and accurate.error_mean < target:
            why = f"more accurate than Euler-{euler_steps} offline for no more NFE"
            picks.setdefault(accurate.spec, Pick(family, why, accurate))
    ranked = sorted(picks.values(), key=lambda p: (p.fit.nfe, p.fit.error_mean))[:limit]
    return ranked + _probeflow_beside(screened, target, euler_steps, nfe_budget, ranked, limit)


#: ProbeFlow as published (``n_max`` 10) and as its authors' code ships it (``n_max`` 20): the screened families
#: that are always judged closed loop (:func:`_probeflow_beside`)
PROBEFLOW_FAMILIES = ("probeflow", family_label("probeflow", "probeflow:n_max=20"))


def _probeflow_beside(
    screened: dict[str, Any], target: float, euler_steps: int, nfe_budget: float | None, ranked: list[Pick], limit: int
) -> list[Pick]:
    """ProbeFlow as published (n_max 10) and as released (n_max 20), each when the shortlist holds none of its
    settings: the schedule this tool exists to judge is always on the evidence table, beyond ``limit`` if need be,
    even where it cannot be cheaper than E* (it then loses the decision in plain view). At its cheapest epsilon
    meeting E*'s offline error; where none does, at its most accurate epsilon. An all-chunk mean error can rank an
    adaptive schedule below uniform Euler where only a minority of chunks decide success: on the ``slots``
    control ProbeFlow's mean error never reaches Euler-12's (its straight chunks keep Euler-2's error, which
    costs nothing closed loop), and it was left out until this rule judged it (``reports/recommend/``)."""
    if nfe_budget is not None:
        return []
    shortlisted = {p.fit.spec for p in ranked}
    picks = []
    for family in PROBEFLOW_FAMILIES:
        options = measured(screened["families"].get(family, []))
        if not options or shortlisted & {m.spec for m in options}:
            continue
        chosen = pick(options, "mean", target, None)
        why = f"{family}: the cheapest epsilon at Euler-{euler_steps}'s offline error, for comparison"
        if chosen is None:
            chosen = min(options, key=lambda m: (m.error_mean, m.nfe))
            why = (
                f"{family}: the most accurate epsilon (none meets Euler-{euler_steps}'s offline error, "
                f"{target:.4g}), for the closed loop to judge"
            )
        picks.append(Pick(family, why, chosen))
    return picks


def remeasure(run: Path, test_seeds: list[int], picks: list[Pick]) -> list[Pick]:
    """The picks measured on the held-out calibration seeds' chunks."""
    if not picks:
        return []
    recorded = RecordedRun.open(run)
    test = SeedChunks(recorded.replay(test_seeds), DEFAULT_REFERENCE)
    return [dataclasses.replace(p, test=test.measure(p.fit.spec)) for p in picks]


def euler_error(screened: dict[str, Any], n: int, split: str = "fit") -> float:
    curve = screened[f"euler_{split}"]
    return curve[n - 1]["error_mean"] if 1 <= n <= len(curve) else math.nan


def pick_to_json(p: Pick) -> dict[str, Any]:
    return {
        "family": p.family,
        "why": p.why,
        "fit": dataclasses.asdict(p.fit),
        "test": dataclasses.asdict(p.test) if p.test else None,
    }


def pick_from_json(data: dict[str, Any]) -> Pick:
    test = data.get("test")
    return Pick(data["family"], data["why"], Measured(**data["fit"]), Measured(**test) if test else None)
