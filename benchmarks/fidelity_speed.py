"""How long offline fidelity takes: recorded chunks x solvers, replayed without the simulator, on one thread.

Target (issue 13): 1000 recorded chunks under 10 solvers in under a minute on this CPU, oracle included
(Euler-1..50 on every chunk plus the Euler-200 reference). Prints the wall time of each part, side by side.

    python benchmarks/fidelity_speed.py [--run reports/metaworld_wall/runs/recorded_seeds10_11] [--chunks 1000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

SOLVERS = [
    "euler:n=1",
    "euler:n=2",
    "euler:n=3",
    "euler:n=5",
    "euler:n=10",
    "euler:n=20",
    "ab2:n=10",
    "probeflow:epsilon=0.002",
    "probeflow",
    "probeflow:n_max=20",
]


def main() -> None:
    from probeflow_eval.offline.fidelity import euler_errors, fidelity, load_replay
    from probeflow_eval.policies import set_single_thread
    from probeflow_eval.solvers import make_solver

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, default=Path("reports/metaworld_wall/runs/recorded_seeds10_11"))
    parser.add_argument("--chunks", type=int, default=1000)
    args = parser.parse_args()
    set_single_thread()
    t0 = time.perf_counter()
    replay, _ = load_replay(args.run, max_chunks=args.chunks)
    t1 = time.perf_counter()
    ref = replay.solve(make_solver("euler:n=200"))[0]
    t2 = time.perf_counter()
    for spec in SOLVERS:
        replay.solve(make_solver(spec))
    t3 = time.perf_counter()
    euler_errors(replay, ref)
    t4 = time.perf_counter()
    result = fidelity(args.run, SOLVERS, max_chunks=args.chunks)
    t5 = time.perf_counter()
    print(f"{len(replay.chunks)} chunks of {args.run}, {len(SOLVERS)} solvers, 1 torch thread")
    print("| part | s |")
    print("|---|---:|")
    print(f"| load chunks + policy, encode | {t1 - t0:.2f} |")
    print(f"| reference euler:n=200 | {t2 - t1:.2f} |")
    print(f"| {len(SOLVERS)} solvers, batched | {t3 - t2:.2f} |")
    print(f"| oracle: Euler-1..50 | {t4 - t3:.2f} |")
    print(f"| whole `fidelity` call (also times 64 batch-1 solves per solver) | {t5 - t4:.2f} |")
    print(f"target < 60 s: {'met' if t5 - t4 < 60 else 'missed'} ({result.chunks} chunks)")


if __name__ == "__main__":
    main()
