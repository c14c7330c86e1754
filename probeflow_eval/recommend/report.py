"""The story of one ``recommend`` output directory, as markdown (``report markdown OUT``): the request and its
command, each stage's wall time, the offline screen (plot and shortlist), the closed-loop evidence table, the
decision and why, and as the last line the spec to use (or, where the evidence cannot separate candidates, a
line that says there is none)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from probeflow_eval.core._io import make_dir, write_together
from probeflow_eval.recommend.decide import Decision, Row, decide, percent
from probeflow_eval.recommend.evidence import SCREEN, SHORTLIST, STAGES, config_of, evidence, read_request, read_stage

ROLE_TEXT = {"reference": "reference", "euler": "fixed Euler (search rung)", "screened": "screened offline"}


def decision_to_json(d: Decision) -> dict[str, Any]:
    def paired(p: Any) -> dict[str, Any] | None:
        return dataclasses.asdict(p) if p is not None else None

    return {
        "objective": dataclasses.asdict(d.objective),
        "branch": d.branch,
        "reference": d.reference.solver,
        "comparator": d.comparator.solver,
        "chosen": d.spec,  # null on the uninformative branch: no spec
        "chosen_label": d.chosen.label if d.chosen is not None else None,
        "reason": d.reason,
        "episodes_needed": d.episodes_needed,
        "rows": [
            {
                "solver": r.summary.solver,
                "label": r.summary.label,
                "role": r.role,
                "episodes": r.summary.episodes,
                "success": r.summary.success_mean,
                "ci95": list(r.summary.success_ci95),
                "nfe": r.summary.nfe,
                "total_ms": r.summary.total_ms,
                "versus_comparator": paired(r.versus_comparator),
                "versus_reference": paired(r.versus_reference),
                "eligible": r.eligible,
                "why": r.why,
            }
            for r in d.rows
        ],
    }


def evidence_table(d: Decision) -> str:
    """The closed-loop table: every candidate on the same confirmation episodes, against E*."""
    lines = [
        f"| Solver | role | NFE | Total ms | Success % | 95% CI | vs `{d.comparator.label}`: Δ points "
        "| wins / losses | McNemar p | eligible |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in sorted(d.rows, key=lambda r: (r.summary.nfe, r.summary.solver)):
        lines.append(_row(r, d))
    return "\n".join(lines)


def _row(r: Row, d: Decision) -> str:
    s, p = r.summary, r.versus_comparator
    low, high = s.success_ci95
    versus = f"{100 * p.difference:+.1f} | {p.a_only} / {p.b_only} | {p.p_value:.3g}" if p else "(E*) | |"
    mark = "**chosen**" if s.solver == d.spec else ("yes" if r.eligible else "no")
    return (
        f"| `{s.label}` | {ROLE_TEXT.get(r.role, r.role)} | {s.nfe:.2f} | {s.total_ms:.2f} | {percent(s.success_mean)} "
        f"| {percent(low)}–{percent(high)} | {versus} | {mark}: {r.why} |"
    )


def _stage_lines(out: Path) -> list[str]:
    times = read_stage(out, STAGES) or {}
    if not times:
        return []
    order = ["timing", "record", "screen", "confirm: reference", "confirm: search", "confirm: shortlist"]
    ranked = sorted(times.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order))
    rows = [f"| {name} | {seconds / 60:.1f} |" for name, seconds in ranked]
    total = sum(times.values())
    return ["| stage | wall min |", "|---|---:|", *rows, f"| all | {total / 60:.1f} |", ""]


def _at_target_lines(screen: dict[str, Any], euler_steps: int) -> list[str]:
    """Each family's cheapest setting at E*'s offline error: what matching E* offline costs, family by family."""
    from probeflow_eval.offline.calibrate import pick
    from probeflow_eval.recommend.screen import euler_error, measured

    target = euler_error(screen, euler_steps)
    if not euler_steps or math.isnan(target):
        return []
    lines = [
        f"What each family needs to meet E* (Euler-{euler_steps})'s offline error, {target:.4g}, on the fit chunks:",
        "",
        "| family | cheapest setting meeting it | NFE | error |",
        "|---|---|---:|---:|",
        f"| euler | `euler:n={euler_steps}` | {euler_steps:.2f} | {target:.4g} |",
    ]
    for family, points in screen["families"].items():
        m = pick(measured(points), "mean", target, None)
        lines.append(
            f"| {family} | `{m.spec}` | {m.nfe:.2f} | {m.error_mean:.4g} |" if m else f"| {family} | none | | |"
        )
    return lines + [""]


def _shortlist_lines(out: Path) -> list[str]:
    data = read_stage(out, SHORTLIST)
    if data is None:
        return []
    lines = [
        "| Screened setting | family | why | fit NFE | fit error | held-out NFE | held-out error |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for p in data["picks"]:
        test, fit = p.get("test") or {}, p["fit"]
        lines.append(
            f"| `{fit['spec']}` | {p['family']} | {p['why']} | {fit['nfe']:.2f} | {fit['error_mean']:.4g} "
            f"| {test.get('nfe', math.nan):.2f} | {test.get('error_mean', math.nan):.4g} |"
        )
    if not data["picks"]:
        lines = ["No screened setting beat fixed Euler offline, so the closed loop confirmed none."]
    return lines + [""]


def markdown(out: Path, plot: Path | None, command: str | None = None) -> str:
    request = read_request(out)["config"]
    screen = _screen(out)
    config = config_of(read_request(out))
    title = "QUICK smoke answer: which" if request["quick"] else "Which"
    d = _decision_of(out)
    lines = [
        f"# {title} solver for `{request['policy']}` on `{request['suite']}`",
        "",
        f"Objective: {d.objective.describe()}; reference `{request['reference']}`; {len(request['tasks'])} task(s), "
        f"{request['episodes']} episode(s) per task per seed, under protocol `{request['protocol']}`. Calibration "
        f"seeds {request['calibration_seeds']} (chunks for the offline screen), confirmation seeds "
        f"{request['confirm_seeds']} (the closed loop; never the calibration seeds).",
        "",
        *_realtime_lines(config),
        f"Made with `{config.command(out)}`" + (f"; this file with `{command}`." if command else "."),
        "",
        *_stage_lines(out),
        "## Offline screen",
        "",
        f"{screen['fit_chunks']} chunks of seed(s) {screen['fit_seeds']} recorded under the reference, replayed under "
        f"every family against `{screen['reference']}` (RMS in normalised action space); " + _held_out(screen),
        "",
        *([f"![offline error against NFE]({plot.name})", ""] if plot is not None else []),
        *_at_target_lines(screen, _e_star_steps(out)),
        *_shortlist_lines(out),
        "## Closed loop, on the confirmation seeds",
        "",
        f"Every row ran the same episodes (scenes and noise). E* = `{d.comparator.label}`, the cheapest fixed Euler "
        f"that reaches `{d.reference.label}`'s interval (>= {percent(d.reference.success_ci95[0])}%), found by the "
        "search over Euler step counts; Δ, wins / losses and McNemar's exact p are against it.",
        "",
        evidence_table(d),
        "",
        "## Decision",
        "",
        f'Rule ({d.branch}): see the README, "Which solver for my policy". {d.reason}.',
        "",
        *([f"{config.label()}: rerun without --quick for the evidence.", ""] if config.quick else []),
        last_line(d, markdown=True),
    ]
    return "\n".join(lines) + "\n"


def _realtime_lines(config: Any) -> list[str]:
    """What the real-time loop changes (nothing is said for a synchronous request)."""
    if not config.realtime:
        return []
    return [
        f"Real time: every closed-loop confirmation (the reference, the search for E* and every candidate) ran "
        f"under `{config.realtime_text()}`, so each is measured under the same delay (docs/realtime.md); the "
        "decision rule is the synchronous one. The chunks the offline screen replays were recorded synchronously.",
        "",
    ]


def last_line(d: Decision, *, markdown: bool = False) -> str:
    """The command's (and the report's) last line: the spec to use, or on the uninformative branch a line that
    no solver parser takes for one."""
    if d.spec is not None:
        return f"`{d.spec}`" if markdown else d.spec
    more = f"; rerun with at least {d.episodes_needed} episodes per solver" if d.episodes_needed else ""
    text = f"no spec: the evidence cannot separate candidates{more}"
    return f"**{text}**" if markdown else text


def _e_star_steps(out: Path) -> int:
    return int((read_stage(out, SHORTLIST) or {}).get("euler_steps") or 0)


def _screen(out: Path) -> dict[str, Any]:
    screen = read_stage(out, SCREEN)
    if screen is None:
        raise ValueError(f"{out} holds no {SCREEN} yet: resume the recommendation (its command is in recommend.json)")
    return dict(screen)


def _held_out(screen: dict[str, Any]) -> str:
    if screen["test_seeds"] == screen["fit_seeds"]:
        return "one calibration seed, so the held-out columns are the same chunks (give two to hold one out)."
    return f"picks re-measured on {screen['test_chunks']} held-out chunks of seed(s) {screen['test_seeds']}."


def _decision_of(out: Path) -> Decision:
    """The decision, recomputed from the stored records (so the report is rebuilt from evidence, not copied)."""
    config = config_of(read_request(out))
    records, summaries, roles = evidence(out)
    return decide(config.objective, summaries, records, config.reference, roles)


def offline_plot(plt: Any, screen: dict[str, Any], shortlisted: list[str], euler_steps: int = 0) -> Any:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if euler_steps:
        from probeflow_eval.recommend.screen import euler_error

        ax.axhline(euler_error(screen, euler_steps), color="grey", ls=":", label=f"E* (Euler-{euler_steps})'s error")
    euler = screen["euler_fit"]
    ax.plot([p["nfe"] for p in euler], [p["error_mean"] for p in euler], "k.-", label="fixed Euler")
    for family, points in screen["families"].items():
        ordered = sorted(points, key=lambda p: p["nfe"])
        ax.plot([p["nfe"] for p in ordered], [p["error_mean"] for p in ordered], ".", alpha=0.6, label=family)
    chosen = [p for points in screen["families"].values() for p in points if p["spec"] in shortlisted]
    if chosen:
        ax.plot(
            [p["nfe"] for p in chosen],
            [p["error_mean"] for p in chosen],
            "o",
            mfc="none",
            ms=10,
            color="red",
            label="shortlisted",
        )
    ax.set(xscale="log", yscale="log", xlabel="NFE per chunk", ylabel="chunk RMS error (fit seeds)")
    ax.legend(fontsize=7)
    return fig


def write_report(out: Path, dest: Path | None = None, *, overwrite: bool = True, command: str | None = None) -> Path:
    """``dest`` (default ``OUT/report.md``) and its offline plot beside it, written together; ``command``: the
    line that wrote it, said in it."""
    from probeflow_eval.core._io import check_outputs

    out = Path(out)
    dest = Path(dest) if dest is not None else out / "report.md"
    plot_path = dest.with_name(dest.stem + "_offline.png")
    png = _plot_png(out)
    outputs = [dest, *([plot_path] if png is not None else [])]
    check_outputs(outputs, overwrite=overwrite)
    text = markdown(out, plot_path if png is not None else None, command)
    make_dir(dest.parent)
    write_together({**({plot_path: png} if png is not None else {}), dest: text.encode()})
    return dest


def _plot_png(out: Path) -> bytes | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from probeflow_eval.report.markdown import png_bytes

    screen = _screen(out)
    shortlist = read_stage(out, SHORTLIST) or {"picks": []}
    return png_bytes(offline_plot(plt, screen, [p["fit"]["spec"] for p in shortlist["picks"]], _e_star_steps(out)))
