"""Markdown reports (tables and PNG plots) rebuilt from stored run directories alone; nothing is re-run."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from probeflow_eval.aggregate import SolverSummary, markdown_table, per_task_table, summarize
from probeflow_eval.evaluate import read_episodes


def load_runs(run_dirs: list[Path]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """All episode records and manifests of the given run directories; a duplicate episode is an error."""
    records, manifests, seen = [], [], {}
    for run in run_dirs:
        manifest = run / "manifest.json"
        if not manifest.is_file():
            raise FileNotFoundError(f"{run} is not a run directory: no manifest.json (make one with `probeflow-eval run`)")
        manifests.append(json.loads(manifest.read_text()))
        for r in read_episodes(run):
            key = (r["suite"], r["task"], r["seed"], r["episode"], r["solver"])
            if key in seen:
                raise ValueError(f"episode {key} appears in both {seen[key]} and {run}")
            seen[key] = run
            records.append(r)
    if not records:
        raise ValueError(f"no finished episodes in {', '.join(map(str, run_dirs))}")
    return records, manifests


def _solver_order(manifests: list[dict[str, Any]], records: list[dict[str, Any]]) -> list[str]:
    order: list[str] = []
    for m in manifests:
        order += [s for s in m["config"]["solvers"] if s not in order]
    return order + sorted({r["solver"] for r in records} - set(order))


def write_markdown(run_dirs: list[Path], out: Path, title: str = "probeflow-eval report") -> Path:
    records, manifests = load_runs(run_dirs)
    order = _solver_order(manifests, records)
    summaries = sorted(summarize(records), key=lambda s: order.index(s.solver))
    out.parent.mkdir(parents=True, exist_ok=True)
    plots = _plots(records, summaries, out)
    m0 = manifests[0]
    lines = [
        f"# {title}",
        "",
        f"Policy `{m0['config']['policy']}` on `{m0['config']['suite']}`; "
        f"{len({r['task'] for r in records})} task(s), seeds {sorted({r['seed'] for r in records})}, "
        f"{len(records)} episodes. Success is mean ± std over seeds (each seed's rate pools its tasks and "
        "episodes); the 95% interval is Wilson's on all episodes pooled. Steps, NFE and latencies are means per "
        "action chunk (one chunk = one encoder pass + one solve).",
        "",
        markdown_table(summaries),
        "",
        "## Per task (success %, all seeds pooled)",
        "",
        per_task_table(summaries),
        "",
        *_similarity_section(records, summaries),
        *[f"![{name}]({path.name})" for name, path in plots],
        "",
        "## Provenance",
        "",
        *[f"- `{m['command']}` (git {str(m.get('git_revision'))[:10]}, torch {m['versions'].get('torch')}, "
          f"mujoco {m['versions'].get('mujoco')}, {m['torch_threads']} torch thread(s), {m['hardware'].get('cpus')} CPUs)"
          for m in manifests],
        f"- report: `probeflow-eval report markdown {' '.join(map(str, run_dirs))} --out {out}`",
        "",
    ]
    out.write_text("\n".join(lines))
    return out


def _similarity_section(records: list[dict[str, Any]], summaries: list[SolverSummary]) -> list[str]:
    rows = []
    for s in summaries:
        sims = [x for r in records if r["solver"] == s.solver for x in r.get("chunk_similarity", []) if x is not None and not math.isnan(x)]
        steps = [x for r in records if r["solver"] == s.solver for x in r.get("chunk_steps", [])]
        if not sims:
            continue
        hist = defaultdict(int)
        for n in steps:
            hist[n] += 1
        share = ", ".join(f"N={n}: {100 * c / len(steps):.0f}%" for n, c in sorted(hist.items()))
        sims.sort()
        q = lambda p: sims[min(len(sims) - 1, int(p * len(sims)))]
        rows.append(f"| `{s.solver}` | {len(sims)} | {q(0.05):.4f} | {q(0.5):.4f} | {q(0.95):.4f} | {share} |")
    if not rows:
        return []
    return ["## ProbeFlow's probe similarity S and step allocation N", "",
            "| Method | chunks | S p5 | S p50 | S p95 | N share |", "|---|---:|---:|---:|---:|---|", *rows, ""]


def _plots(records: list[dict[str, Any]], summaries: list[SolverSummary], out: Path) -> list[tuple[str, Path]]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []  # plots need the `plots` extra; the tables do not
    made = []
    fig, ax = plt.subplots(figsize=(8, 4))
    markers = "osD^v<>pXh*"
    for i, s in enumerate(summaries):
        ax.errorbar(s.solver_ms, 100 * s.success_mean, yerr=100 * s.success_std, fmt=markers[i % len(markers)],
                    capsize=3, label=f"{s.solver} ({s.nfe:.1f} NFE)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_xscale("log")
    ax.set_xlabel("flow solver ms per chunk (log)")
    ax.set_ylabel("success % (mean ± std over seeds)")
    ax.set_title("Success vs solver latency")
    ax.grid(alpha=0.3)
    made.append(_save(fig, out, "_pareto", "success vs solver latency"))
    probe = [s for s in summaries if any(r["solver"] == s.solver and r.get("chunk_similarity") and r["chunk_similarity"][0] is not None
                                          and not math.isnan(r["chunk_similarity"][0]) for r in records)]
    if probe:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
        for s in probe:
            sims = [x for r in records if r["solver"] == s.solver for x in r["chunk_similarity"]]
            steps = [x for r in records if r["solver"] == s.solver for x in r["chunk_steps"]]
            a1.hist([1 - x for x in sims], bins=40, histtype="step", label=s.solver)
            a2.hist(steps, bins=range(1, max(steps) + 2), histtype="step", label=s.solver, align="left")
        a1.set_xlabel("1 - S (probe)")
        a1.set_yscale("log")
        a2.set_xlabel("steps N")
        a1.legend(fontsize=7)
        a1.set_title("Probe dissimilarity")
        a2.set_title("Step allocation")
        made.append(_save(fig, out, "_probe", "ProbeFlow S and N histograms"))
    if probe:  # the paper's Fig. 3: where along an episode ProbeFlow spends its steps
        solver = probe[-1].solver
        shown = {}
        for r in records:
            if r["solver"] == solver and r["success"] and r["task"] not in shown and r.get("chunk_steps"):
                shown[r["task"]] = r
        fig, ax = plt.subplots(figsize=(7, 3))
        for task, r in list(shown.items())[:4]:
            ax.step(range(len(r["chunk_steps"])), r["chunk_steps"], where="post", label=f"{task} (seed {r['seed']}, ep {r['episode']})")
        ax.set_xlabel("action chunk along the episode")
        ax.set_ylabel("steps N")
        ax.set_title(f"Step allocation along an episode: {solver}")
        ax.legend(fontsize=7)
        made.append(_save(fig, out, "_allocation", "step allocation along an episode"))
    sweep = _probe_dt_sweep(summaries)
    if sweep:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        xs = [x for x, _ in sweep]
        ax.plot(xs, [100 * s.success_mean for _, s in sweep], "o-", color="tab:blue", label="success %")
        ax.set_xlabel("probe_dt")
        ax.set_ylabel("success % (mean over seeds)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(xs, [s.steps for _, s in sweep], "s--", color="tab:orange", label="avg steps N")
        ax2.set_ylabel("avg steps N", color="tab:orange")
        ax.set_title("Probe horizon ablation")
        made.append(_save(fig, out, "_probe_dt", "probe_dt ablation"))
    return made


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
        lines.append(f"| `{Path(root).name}` | `{style}` | **all** | | **{total_ok}/{total} ({100 * total_ok / max(total, 1):.1f}%)** | |")
    if made:
        lines += ["", "Collected with:", "", *made]
    return "\n".join(lines)
