"""Evaluation throughput of ``run --batch B``: episodes per minute for each B, side by side in one run.

The same config (default: MetaWorld MT10, the suite's bundled policy, 10 episodes, seed 0, the paper's solver
set, 2 worker processes) runs once per batch size into its own directory. For each B it prints the wall time
(whole command, worker start-up included), episodes per minute, the speed-up over B = 1, the policy's share of
worker time (each chunk's batched call counted once) and the env's, and whether every record of a per-sample
solver is the one B = 1 gave (success, steps, per-chunk NFE, N, S, calls; ProbeFlow ``batch=min`` couples a
batch by design and is left out of that check).

    MUJOCO_GL=egl .venv/bin/python benchmarks/eval_throughput.py                      # B = 1, 4, 16; ~6 min
    .venv/bin/python benchmarks/eval_throughput.py --batches 1,8 --tasks reach-v3 --workers 1
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from probeflow_eval.run import RunConfig, evaluate
from probeflow_eval.run.config import DEFAULT_SOLVERS
from probeflow_eval.solvers import make_solver

OUTCOME = ("success", "env_steps", "chunks", "nfe", "steps", "calls", "similarity", "chunk_nfe", "chunk_steps",
           "chunk_calls", "chunk_similarity", "error", "failure")  # fmt: skip


def measure(config: RunConfig, out: Path, workers: int) -> dict[str, Any]:
    start = time.perf_counter()
    evaluate(config, out, workers=workers, progress=False)
    wall = time.perf_counter() - start
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    policy_s = sum(_policy_s(r) for r in records)
    env_s = sum((r["env_ms"] or 0) * r["env_steps"] for r in records) / 1e3
    return {"wall": wall, "records": records, "policy_share": policy_s / (wall * workers),
            "env_share": env_s / (wall * workers)}  # fmt: skip


def _policy_s(record: dict[str, Any]) -> float:
    """Policy seconds of one episode, each batched call split over its rows (so a call is counted once)."""
    if record["total_ms"] is None or not record["chunks"]:
        return 0.0
    rows = record.get("chunk_batch") or [1] * record["chunks"]
    return record["total_ms"] * sum(1 / b for b in rows) / 1e3


def outcomes(records: list[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    per_sample = {r["solver"] for r in records if make_solver(r["solver"]).batch_rule != "min"}
    return {(r["task"], r["seed"], r["episode"], r["solver"]): {k: r.get(k) for k in OUTCOME}
            for r in records if r["solver"] in per_sample}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default=None, help="default: the suite's bundled policy for the tasks")
    parser.add_argument("--tasks", default="mt10")
    parser.add_argument("--solvers", default=";".join(DEFAULT_SOLVERS), help="';'-separated specs")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--batches", default="1,4,16")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for batch in batches:
            config = RunConfig.resolve(tasks=args.tasks, policy=args.policy, solvers=args.solvers.split(";"),
                                       episodes=args.episodes, seeds=args.seeds, batch=batch)  # fmt: skip
            rows[batch] = measure(config, Path(tmp) / f"b{batch}", args.workers)
            print(f"B = {batch}: {rows[batch]['wall']:.1f} s", flush=True)
    n, base = len(rows[batches[0]]["records"]), rows[batches[0]]
    print(
        f"\n{n} episodes ({config.policy}, tasks {args.tasks}, {args.episodes} episodes x seeds {args.seeds}, "
        f"{len(config.solvers)} solvers), {args.workers} worker(s); wall time of the whole command"
    )
    print("| B | wall s | episodes / min | speed-up vs B = 1 | policy share | env share | records = B = 1 |")
    print("|---:|---:|---:|---:|---:|---:|---|")
    for batch, row in rows.items():
        same = outcomes(row["records"]) == outcomes(base["records"])
        print(
            f"| {batch} | {row['wall']:.1f} | {60 * n / row['wall']:.1f} | {base['wall'] / row['wall']:.2f}x | "
            f"{100 * row['policy_share']:.0f}% | {100 * row['env_share']:.0f}% | {'identical' if same else 'DIFFER'} |"
        )

    print_per_solver(rows)


def print_per_solver(rows: dict[int, dict[str, Any]]) -> None:
    """Policy seconds per solver at each B (a batched call counted once): where the batching gain comes from."""
    solvers = list(dict.fromkeys(r["solver"] for r in next(iter(rows.values()))["records"]))
    print("\npolicy seconds per solver (all workers)")
    print("| solver | " + " | ".join(f"B = {b}" for b in rows) + " |")
    print("|---|" + "---:|" * len(rows))
    for spec in solvers:
        cells = [sum(_policy_s(r) for r in row["records"] if r["solver"] == spec) for row in rows.values()]
        print(f"| `{spec}` | " + " | ".join(f"{c:.1f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
