"""Evaluation throughput: episodes per minute with 1 vs 2 worker processes on the same units, side by side.

Also the runner's own overhead per episode: episode wall time minus env-step time minus policy time.

    python benchmarks/eval_throughput.py [--episodes 25] [--seeds 0,1,2,3]   (worker start-up is ~3 s: keep runs long)
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from probeflow_eval.run import RunConfig, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="metaworld_wall_multimodal")
    parser.add_argument("--tasks", default="reach-wall-v3,pick-place-wall-v3")
    parser.add_argument("--solver", default="euler:n=10")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--seeds", default="0,1,2,3")
    args = parser.parse_args()
    config = RunConfig.resolve(
        suite="metaworld_mt50",
        tasks=args.tasks,
        policy=args.policy,
        solvers=[args.solver],
        episodes=args.episodes,
        seeds=args.seeds,
    )
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            start = time.perf_counter()
            evaluate(config, out, workers=workers, progress=False)
            wall = time.perf_counter() - start
            records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
            rows[workers] = (wall, records)
    n = len(rows[1][1])
    print(
        f"{n} episodes ({args.tasks}, {args.solver}, seeds {args.seeds} x {args.episodes}), "
        "whole command incl. start-up"
    )
    print("| workers | wall s | episodes / min |")
    print("|---:|---:|---:|")
    for workers, (wall, _) in rows.items():
        print(f"| {workers} | {wall:.1f} | {60 * n / wall:.1f} |")
    print(f"speed-up 2 vs 1 workers: {rows[1][0] / rows[2][0]:.2f}x")
    recs = rows[1][1]
    episode_s = sum(r["wall_s"] for r in recs)
    env_s = sum(r["env_ms"] * r["env_steps"] for r in recs) / 1e3
    policy_s = sum(r["total_ms"] * r["chunks"] for r in recs if r["total_ms"] is not None) / 1e3
    other = episode_s - env_s - policy_s
    print(
        f"1 worker, per episode: {1e3 * episode_s / n:.1f} ms wall = env {1e3 * env_s / n:.1f} + policy "
        f"{1e3 * policy_s / n:.1f} + runner/other {1e3 * other / n:.1f} ms ({100 * other / episode_s:.1f}%)"
    )
    same = sorted((r["task"], r["seed"], r["episode"], r["success"], r["env_steps"]) for r in rows[1][1]) == sorted(
        (r["task"], r["seed"], r["episode"], r["success"], r["env_steps"]) for r in rows[2][1]
    )
    print(f"identical episodes with 1 and 2 workers: {same}")


if __name__ == "__main__":
    main()
