"""Markdown reports (tables and PNG plots) rebuilt from stored run directories alone; nothing is re-run."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

from probeflow_eval.aggregate import (
    SolverSummary,
    baseline_table,
    baselines,
    euler_steps,
    family,
    group_summaries,
    group_table,
    markdown_table,
    offline_vs_closed_loop,
    per_task_table,
    similarity_table,
    summarize,
    verdict,
)
from probeflow_eval.run.records import EpisodeRecord
from probeflow_eval.run.rundir import labels_of, read_run


def load_runs(run_dirs: list[Path]) -> tuple[list[EpisodeRecord], list[dict[str, Any]]]:
    """All episode records and manifests of the given run directories; a duplicate episode is an error."""
    records, manifests, seen = [], [], {}
    for run in run_dirs:
        manifest, recs = read_run(run)
        manifests.append(manifest)
        for r in recs:
            if r.key() in seen:
                raise ValueError(f"episode {r.key()} appears in both {seen[r.key()]} and {run}")
            seen[r.key()] = run
            records.append(r)
    if not records:
        raise ValueError(f"no finished episodes in {', '.join(map(str, run_dirs))}")
    return records, manifests


def _labels(manifests: list[dict[str, Any]]) -> dict[str, str]:
    """Canonical spec -> label, in the order the runs list their solvers (the first run's spelling wins)."""
    labels: dict[str, str] = {}
    for m in manifests:
        for spec, label in labels_of(m).items():
            labels.setdefault(spec, label)
    return labels


def write_markdown(run_dirs: list[Path], out: Path, title: str = "probeflow-eval report", plots: bool = True,
                   fidelity: Path | None = None) -> Path:
    """The report of ``run_dirs``; ``fidelity`` (a JSON written by ``probeflow-eval fidelity --out``) adds the
    solvers' offline chunk errors next to their closed-loop success, with the rank correlation."""
    records, manifests = load_runs(run_dirs)
    labels = _labels(manifests)
    summaries = summarize(records, labels=labels, order=list(labels))
    out.parent.mkdir(parents=True, exist_ok=True)
    figures, notes = _plots(records, summaries, out) if plots else ([], [])
    m0 = manifests[0]
    title_arg = "" if title == "probeflow-eval report" else f" --title {shlex.quote(title)}"
    similarity = similarity_table(summaries)
    offline = _offline_section(summaries, fidelity) if fidelity is not None else []
    partition = _partition(m0['config']['suite'])
    lines = [
        f"# {title}",
        "",
        f"Policy `{m0['config']['policy']}` on `{m0['config']['suite']}`; "
        f"{len({r.task for r in records})} task(s), seeds {sorted({r.seed for r in records})}, "
        f"{len(records)} episodes. Success is mean ± std over seeds (each seed's rate pools its tasks and "
        "episodes); the 95% interval is Wilson's on all episodes pooled. Steps, NFE and latencies are means per "
        "action chunk (one chunk = one encoder pass + one solve).",
        "",
        markdown_table(summaries),
        "",
        *_group_section(records, summaries, partition),
        "## Per task (success %, all seeds pooled)",
        "",
        per_task_table(summaries, partition),
        "",
        "## Against the best fixed step count",
        "",
        verdict(summaries, records),
        "",
        "For each method: the fewest-step fixed Euler whose success reaches the method's 95% interval, and the "
        "method against the fixed Euler that costs no more NFE, on the episodes both ran (same scenes and noise): "
        "the success difference, the episodes only one of them solved, and McNemar's exact test. Dominated: another "
        "method has no more NFE and no less success.",
        "",
        baseline_table(baselines(summaries, records)),
        "",
        *(["## ProbeFlow's probe similarity S and step allocation N", "", similarity, ""] if similarity else []),
        *offline,
        *[f"![{name}]({path.name})" for name, path in figures],
        *([""] + notes if notes else []),
        "",
        "## Provenance",
        "",
        *[f"- `{m['command']}` (git {str(m.get('git_revision'))[:10]}, torch {m['versions'].get('torch')}, "
          f"mujoco {m['versions'].get('mujoco')}, {m['torch_threads']} torch thread(s), {m['hardware'].get('cpus')} CPUs)"
          for m in manifests],
        f"- report: `probeflow-eval report markdown {' '.join(map(str, run_dirs))} --out {out}{title_arg}"
        + (f" --fidelity {fidelity}`" if fidelity is not None else "`"),
        "",
    ]
    out.write_text("\n".join(lines))
    return out


def _partition(suite: str) -> dict[str, list[str]]:
    """The suite's task groups (MetaWorld's difficulty levels); none for a suite this install does not know."""
    from probeflow_eval.envs import get_suite

    try:
        return get_suite(suite).partition()
    except ValueError:
        return {}


def _group_section(records: list[EpisodeRecord], summaries: list[SolverSummary],
                   partition: dict[str, list[str]]) -> list[str]:
    table = group_table(group_summaries(records, summaries, partition), partition, {r.task for r in records})
    if not table:
        return []
    return ["## By task group (success %)", "",
            "Groups pool their tasks' episodes over all seeds. Two overall averages, as papers report them: "
            "episode-weighted (every task weighs by its episodes; the table above) and the mean of the groups "
            "(Evo-1's \"Average\": every group weighs the same however many tasks it holds), each as mean ± std "
            "over seeds.", "", table, ""]


def _offline_section(summaries: list[SolverSummary], fidelity: Path) -> list[str]:
    import json

    try:
        data = json.loads(Path(fidelity).read_text())
        offline = {row["spec"]: row for row in data["rows"]}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--fidelity {fidelity}: expected the JSON `probeflow-eval fidelity --out` writes ({err})") from None
    table, rho_mean, rho_p95 = offline_vs_closed_loop(summaries, offline)
    return ["## Offline chunk error against closed-loop success", "",
            f"Offline errors from `{fidelity}` ({data['chunks']} recorded chunks, against `{data['reference']}`). "
            f"Spearman's rank correlation of success with the mean error: {rho_mean:.2f}, with the p95 error: "
            f"{rho_p95:.2f} (negative: more error, less success).", "", table, ""]


def _plots(records: list[EpisodeRecord], summaries: list[SolverSummary], out: Path) -> tuple[list[tuple[str, Path]], list[str]]:
    """The figures (caption, path) and notes on figures left out; none without matplotlib (the `plots` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return [], []
    made, notes = [_pareto_plot(plt, summaries, out)], []
    probe = [s for s in summaries if s.probed_chunks]
    if probe:
        made.append(_probe_plot(plt, records, probe, out))
        allocation = _allocation_plot(plt, records, probe[-1], out)
        if allocation is None:
            notes.append(f"No step-allocation figure: `{probe[-1].label}` had no successful episode to show.")
        else:
            made.append(allocation)
    sweep = _probe_dt_sweep(summaries)
    if sweep:
        made.append(_probe_dt_plot(plt, sweep, out))
    return made, notes


def _pareto_plot(plt: Any, summaries: list[SolverSummary], out: Path) -> tuple[str, Path]:
    """Success against NFE: fixed Euler as a curve over N, each other family's settings as its own curve,
    dominated settings hollow."""
    dominated = {b.summary.solver for b in baselines(summaries, []) if b.dominated}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    families: dict[str, list[SolverSummary]] = {}
    for s in summaries:
        families.setdefault(family(s.solver), []).append(s)
    for name, members in families.items():
        members = sorted(members, key=lambda s: (s.nfe, euler_steps(s.solver) or 0))
        line, = ax.plot([s.nfe for s in members], [100 * s.success_mean for s in members], "-", alpha=0.6,
                        label=f"{name} ({len(members)})")
        for s in members:
            filled = s.solver not in dominated
            ax.errorbar(s.nfe, 100 * s.success_mean, yerr=100 * s.success_std, fmt="o", capsize=2, color=line.get_color(),
                        markerfacecolor=line.get_color() if filled else "white")
            ax.annotate(s.label.split(":", 1)[-1] if len(members) > 1 else s.label, (s.nfe, 100 * s.success_mean),
                        fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_xscale("log")
    ax.set_xlabel("mean NFE per chunk (log)")
    ax.set_ylabel("success % (mean ± std over seeds)")
    ax.set_title("Success vs NFE (hollow: dominated)")
    ax.grid(alpha=0.3, which="both")
    return _save(fig, out, "_pareto", "success vs NFE, per solver family")


def _probe_plot(plt: Any, records: list[EpisodeRecord], probe: list[SolverSummary], out: Path) -> tuple[str, Path]:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
    for s in probe:
        sims = [x for r in records if r.solver == s.solver for x in r.chunk_similarity]
        steps = [x for r in records if r.solver == s.solver for x in r.chunk_steps]
        a1.hist([1 - x for x in sims], bins=40, histtype="step", label=s.label)
        a2.hist(steps, bins=range(1, max(steps) + 2), histtype="step", label=s.label, align="left")
    a1.set_xlabel("1 - S (probe)")
    a1.set_yscale("log")
    a2.set_xlabel("steps N")
    a1.legend(fontsize=7)
    a1.set_title("Probe dissimilarity")
    a2.set_title("Step allocation")
    return _save(fig, out, "_probe", "ProbeFlow S and N histograms")


def _allocation_plot(plt: Any, records: list[EpisodeRecord], s: SolverSummary, out: Path) -> tuple[str, Path] | None:
    """The paper's Fig. 3: where along a successful episode ProbeFlow spends its steps (None: no success)."""
    shown: dict[str, EpisodeRecord] = {}
    for r in records:
        if r.solver == s.solver and r.success and r.task not in shown and r.chunk_steps:
            shown[r.task] = r
    if not shown:
        return None
    fig, ax = plt.subplots(figsize=(7, 3))
    for task, r in list(shown.items())[:4]:
        ax.step(range(len(r.chunk_steps)), r.chunk_steps, where="post", label=f"{task} (seed {r.seed}, ep {r.episode})")
    ax.set_xlabel("action chunk along the episode")
    ax.set_ylabel("steps N")
    ax.set_title(f"Step allocation along an episode: {s.label}")
    ax.legend(fontsize=7)
    return _save(fig, out, "_allocation", "step allocation along an episode")


def _probe_dt_plot(plt: Any, sweep: list[tuple[float, SolverSummary]], out: Path) -> tuple[str, Path]:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    xs = [x for x, _ in sweep]
    ax.plot(xs, [100 * s.success_mean for _, s in sweep], "o-", color="tab:blue", label="success %")
    ax.set_xlabel("probe_dt")
    ax.set_ylabel("success % (mean over seeds)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(xs, [s.steps for _, s in sweep], "s--", color="tab:orange", label="avg steps N")
    ax2.set_ylabel("avg steps N", color="tab:orange")
    ax.set_title("Probe horizon ablation")
    return _save(fig, out, "_probe_dt", "probe_dt ablation")


def _save(fig: Any, out: Path, suffix: str, name: str) -> tuple[str, Path]:
    """Save a figure as ``<report stem><suffix>.png`` beside the report; returns (caption, path)."""
    import matplotlib.pyplot as plt

    path = out.with_name(out.stem + suffix + ".png")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return name, path


def _probe_dt_sweep(summaries: list[SolverSummary]) -> list[tuple[float, SolverSummary]]:
    """ProbeFlow runs that differ only in probe_dt, sorted by it (the paper's Fig. 4); else empty."""
    from probeflow_eval.solvers import make_solver

    points, rest = [], set()
    for s in summaries:
        try:
            solver = make_solver(s.solver)
        except ValueError:
            return []
        if solver.name != "probeflow":
            continue
        options = dict(vars(solver))
        points.append((options.pop("probe_dt"), s))
        rest.add(tuple(sorted(options.items())))
    return sorted(points, key=lambda p: p[0]) if len(points) >= 2 and len(rest) == 1 else []


def expert_table(data_dirs: list[Path]) -> str:
    """Expert success per task (and per mode for multimodal styles) of demonstration datasets, as markdown."""
    from probeflow_eval.data import load_dataset

    lines = ["| dataset | style | task | scenes | " + "success | " + "per mode |", "|---|---|---|---:|---:|---|"]
    made = []
    for root in data_dirs:
        data = load_dataset(root)
        if data.meta.get("command"):
            made.append(f"- `{Path(root).name}`: `{data.meta['command']}` ({data.meta.get('seconds', '?')} s)")
        style = data.meta.get("expert_style", "?")
        total_ok = total = 0
        for task, demos in data.tasks.items():
            ok, n = int(demos.success.sum()), len(demos.success)
            total_ok, total = total_ok + ok, total + n
            modes = sorted(set(demos.mode.tolist()))
            per_mode = ", ".join(
                f"mode {m}: {int(demos.success[demos.mode == m].sum())}/{int((demos.mode == m).sum())}" for m in modes
            ) if len(modes) > 1 else "-"
            scenes = len(set(demos.seed.tolist()))  # one seed per scene (a multimodal expert shows each in every mode)
            lines.append(f"| `{Path(root).name}` | `{style}` | {task} | {scenes} | {ok}/{n} ({100 * ok / n:.0f}%) | {per_mode} |")
        for group, members in _partition(data.meta.get("suite", "")).items():
            demos_in = [data.tasks[t] for t in members if t in data.tasks]
            ok, n = sum(int(d.success.sum()) for d in demos_in), sum(len(d.success) for d in demos_in)
            if n:
                lines.append(f"| `{Path(root).name}` | `{style}` | **{group.replace('_', ' ')}** ({len(demos_in)} "
                             f"tasks) | | {ok}/{n} ({100 * ok / n:.1f}%) | |")
        lines.append(f"| `{Path(root).name}` | `{style}` | **all** | | **{total_ok}/{total} ({100 * total_ok / max(total, 1):.1f}%)** | |")
    if made:
        lines += ["", "Collected with:", "", *made]
    return "\n".join(lines)
