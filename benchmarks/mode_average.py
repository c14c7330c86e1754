"""Where averaging a multimodal expert's modes costs success: each mode alone against the per-step mean of all.

A one-step Euler decode returns roughly the mean of the demonstrated chunks for a state, so a style separates
solvers only on tasks where that mean fails. This replays, per task and scene, every mode of the expert alone
and then the per-step mean of all modes' actions (each expert tracks its own mode on the same states), and
prints success per task and per group.

    python benchmarks/mode_average.py --style via_point --tasks all --scenes 10
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from probeflow_eval.demos.experts import make_expert
from probeflow_eval.envs import get_suite, make_env


def rollout(env, style: str, modes: list[int], seed: int) -> bool:
    """One episode on scene ``seed`` executing the per-step mean of the actions of one expert per mode."""
    obs, _ = env.reset(seed=seed)
    experts = [make_expert(style, env) for _ in modes]
    for expert, mode in zip(experts, modes):
        expert.reset(obs["state"], episode=mode)  # a multimodal expert's mode is its episode index mod n_modes
    while True:
        action = np.mean([e.get_action(obs["state"]) for e in experts], axis=0)
        obs, _, terminated, truncated, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
        if terminated or truncated:
            return bool(info["is_success"])


def measure(suite: str, task: str, style: str, scenes: int, max_steps: int) -> tuple[list[float], float]:
    """(success of each mode alone, success of the per-step mean of all modes) over ``scenes`` scenes."""
    env = make_env(suite, task, max_episode_steps=max_steps)
    modes = list(range(make_expert(style, env).n_modes))
    alone = [sum(rollout(env, style, [m], seed) for seed in range(scenes)) / scenes for m in modes]
    mean = sum(rollout(env, style, modes, seed) for seed in range(scenes)) / scenes
    env.close()
    return alone, mean


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="metaworld_mt50")
    parser.add_argument("--tasks", default="all")
    parser.add_argument("--style", default="via_point")
    parser.add_argument("--scenes", type=int, default=10, help="scenes (env seeds 0..scenes-1) per task")
    parser.add_argument("--max-steps", type=int, default=500)
    args = parser.parse_args()
    suite = get_suite(args.suite)
    start = time.perf_counter()
    rows = {
        task: measure(args.suite, task, args.style, args.scenes, args.max_steps) for task in suite.resolve(args.tasks)
    }
    print(f"| task | {' | '.join(f'mode {m}' for m in range(len(next(iter(rows.values()))[0])))} | mean of the modes |")
    print("|---|" + "---:|" * (len(next(iter(rows.values()))[0]) + 1))
    for task, (alone, mean) in rows.items():
        print(f"| {task} | " + " | ".join(f"{100 * a:.0f}" for a in alone) + f" | {100 * mean:.0f} |")
    groups = {"all": list(rows), **suite.partition()}
    for name, members in groups.items():
        inside = [rows[t] for t in members if t in rows]
        if inside:
            alone = np.mean([a for a, _ in inside], axis=0)
            print(
                f"| **{name}** ({len(inside)} tasks) | "
                + " | ".join(f"{100 * a:.1f}" for a in alone)
                + f" | {100 * np.mean([m for _, m in inside]):.1f} |"
            )
    print(
        f"\n{len(rows)} tasks x {args.scenes} scenes in {time.perf_counter() - start:.0f} s; "
        f"`python benchmarks/mode_average.py --suite {args.suite} --tasks {args.tasks} --style {args.style} "
        f"--scenes {args.scenes} --max-steps {args.max_steps}`"
    )


if __name__ == "__main__":
    main()
