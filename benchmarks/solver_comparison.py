"""Every solver family at equal NFE, offline, on a policy's recorded chunks (issue 29, ``reports/solvers/``).

For each recorded run (a ``run --record-chunks`` directory, e.g. a recommendation's ``record`` stage) the chunks
of ``--fit-seed`` propose and rank each calibration family's settings (``probeflow_eval.offline.calibrate``'s
``FAMILIES``: the fixed-step solvers, ProbeFlow's epsilon, the probe table, Dense-Jump, the calibrated grid),
and the chunks of ``--test-seed``, which chose nothing, measure them. Per NFE budget K the table gives each
family's best setting whose mean NFE on the fit chunks is <= K, its held-out mean error, and that error over
uniform Euler-K's (< 1: the family beats Euler at the same budget). ``--json`` also writes the best two settings
per family per K, which ``--specs`` prints as ``--solver`` flags for the closed-loop run.

    python benchmarks/solver_comparison.py reports/recommend/runs/slots/record --fit-seed 10 --test-seed 11 \\
        --name slots_multimodal --json reports/solvers/slots_multimodal_offline.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

BUDGETS = (1, 2, 3, 4, 6, 8)
#: adaptive settings whose mean NFE is within this of a budget count as meeting it
SLACK = 0.05


def compare(run: Path, fit_seed: int, test_seed: int, reference: str) -> dict:
    from probeflow_eval.offline.calibrate import FAMILIES, SeedChunks
    from probeflow_eval.offline.fidelity import RecordedRun

    recorded = RecordedRun.open(run)
    fit = SeedChunks(recorded.replay([fit_seed]), reference)
    test = SeedChunks(recorded.replay([test_seed]), reference)
    rows: dict[str, dict[str, list[dict]]] = {}
    seconds: dict[str, float] = {}
    for family in FAMILIES.names():
        started = time.perf_counter()
        measured = {m.spec: m for m in (fit.measure(spec) for spec in FAMILIES.get(family)(fit, ""))}
        per_budget: dict[str, list[dict]] = {}
        for k in BUDGETS:
            within = sorted((m for m in measured.values() if m.nfe <= k + SLACK), key=lambda m: m.error_mean)
            best = []
            for m in within[:2]:
                held = test.measure(m.spec)
                best.append({"spec": m.spec, "fit_nfe": m.nfe, "fit_error": m.error_mean, "nfe": held.nfe,
                             "error": held.error_mean, "error_p95": held.error_p95})  # fmt: skip
            per_budget[str(k)] = best
        rows[family] = per_budget
        seconds[family] = round(time.perf_counter() - started, 1)
    return {
        "run": str(run),
        "policy": recorded.policy_spec,
        "reference": reference,
        "fit_seed": fit_seed,
        "test_seed": test_seed,
        "fit_chunks": len(fit.replay.chunks),
        "test_chunks": len(test.replay.chunks),
        "families": rows,
        "seconds": seconds,
    }


def markdown(result: dict, name: str) -> str:
    euler = {k: (v[0]["error"] if v else None) for k, v in result["families"]["euler"].items()}
    head = "| family | " + " | ".join(f"NFE <= {k}" for k in BUDGETS) + " |"
    lines = [
        f"### {name}",
        "",
        f"{result['fit_chunks']} chunks of seed {result['fit_seed']} pick each family's setting per budget; "
        f"{result['test_chunks']} chunks of seed {result['test_seed']} measure it (mean RMS error against "
        f"`{result['reference']}` in normalised action space; in brackets: over uniform Euler-K's, < 1 beats it). "
        f"Recorded run: `{result['run']}`.",
        "",
        head,
        "|---|" + "---:|" * len(BUDGETS),
    ]
    for family, per_budget in result["families"].items():
        cells = []
        for k in BUDGETS:
            best = per_budget[str(k)]
            if not best:
                cells.append("-")
                continue
            err, ref = best[0]["error"], euler[str(k)]
            ratio = f" ({err / ref:.2f})" if ref and family != "euler" else ""
            cells.append(f"{err:.4f}{ratio}")
        lines.append(f"| {family} | " + " | ".join(cells) + " |")
    lines += ["", "Best setting per cell (held-out NFE):", ""]
    for family, per_budget in result["families"].items():
        if family == "euler":
            continue
        picks = [f"{k}: `{v[0]['spec']}` ({v[0]['nfe']:.2f})" for k, v in per_budget.items() if v]
        lines.append(f"- {family}: " + "; ".join(picks))
    return "\n".join(lines)


def specs(result: dict, budgets: tuple[int, ...], top: int = 2) -> list[str]:
    """The closed-loop solvers: uniform Euler at every budget, and the best ``top`` settings of every other family."""
    chosen: dict[str, None] = {}
    for family, per_budget in result["families"].items():
        for k in budgets:
            for pick in per_budget[str(k)][: 1 if family == "euler" else top]:
                chosen[pick["spec"]] = None
    return list(chosen)


def main() -> None:
    from probeflow_eval.policies import set_single_thread

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--fit-seed", type=int, required=True)
    parser.add_argument("--test-seed", type=int, required=True)
    parser.add_argument("--reference", default="euler:n=200")
    parser.add_argument("--name", default=None, help="the policy's name in the table (default: the pinned policy)")
    parser.add_argument("--json", type=Path, default=None, help="write the result here (read back by --from-json)")
    parser.add_argument("--from-json", action="store_true", help="read RUN as a result written by --json")
    parser.add_argument("--specs", default=None, help="print --solver flags for these budgets, e.g. 2,3,4")
    parser.add_argument("--top", type=int, default=2, help="with --specs: settings per family per budget")
    args = parser.parse_args()
    set_single_thread()
    if args.from_json:
        result = json.loads(args.run.read_text())
    else:
        result = compare(args.run, args.fit_seed, args.test_seed, args.reference)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(result, indent=1) + "\n")
    if args.specs:
        print(" ".join(f"--solver {s}" for s in specs(result, tuple(int(k) for k in args.specs.split(",")), args.top)))
        return
    print(markdown(result, args.name or result["policy"]))
    print(f"\nper family, seconds: {result['seconds']}")


if __name__ == "__main__":
    main()
