"""lerobot-eval 0.7.1 beside ``probeflow-eval run --protocol lerobot``: the same episodes through both evaluators.

Builds a tiny random-weight SmolVLA (``probeflow_eval.policies._lerobot_build``, offline), then runs the same tasks
and episodes

- through LeRobot's own evaluator, in this process: ``lerobot.scripts.lerobot_eval.eval_policy`` on its
  ``LocalVectorEnv`` of ``--batch-size`` envs, set up as ``eval_main`` sets it up (env processors,
  ``validate_checkpoint``, ``make_policy``, the pre-processor's ``rename_map`` replaced by ``{}``), seeds from
  1000 (its ``--seed`` default); LIBERO init states are read through ``tests/lerobot_adapter/lerobot_envs.py``
  (this LIBERO ships ``.npz`` files LeRobot's loader cannot read);
- through ``probeflow-eval run --policy lerobot:CKPT --protocol lerobot --solver euler:n=<num_steps> --seeds 1``
  (a subprocess of this script that runs the CLI with a hook recording each episode's actions).

Both draw the same noise: SmolVLA's ``sample_noise`` is replaced, for this benchmark only, by what
``FlowPolicy`` draws (per episode a ``torch.Generator`` seeded with the scene seed 1000 + e, one
``randn((1, chunk_size, max_action_dim))`` per chunk). Both run torch on one thread. Both sides, the noise and
the action recording are ``tests/lerobot_adapter/lerobot_harness.py`` (shared with ``test_rollout_parity.py``).

It prints episodes per minute of each (episode time only, and end to end: policy load, sim builds, the run's
preflight and process start-up included), then per episode the steps, success and seconds of each, the largest
action difference in the first chunk (the policy alone) and over the steps both ran, and whether they agree: the
same length, the first chunk within ``CHUNK_TOL``, every action within ``--atol``. LeRobot's progress bars go to
stderr.

    MUJOCO_GL=egl .venv-lerobot/bin/python benchmarks/vs_lerobot_eval.py                    # libero_object 0-1, 2 eps
    .venv-lerobot/bin/python benchmarks/vs_lerobot_eval.py --suite metaworld_mt50 --tasks push-v3 --episodes 2
    .venv-lerobot/bin/python benchmarks/vs_lerobot_eval.py --max-steps 40    # shorter episodes, a quick look

LIBERO tasks are indices into the suite (``probeflow_eval.envs.libero.TASKS``) or names. A random policy
succeeds at nothing, so every episode runs its full budget (LIBERO 280 steps: minutes per episode on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the checkpoint is built here; a hub call would be a bug
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "lerobot_adapter"))
from lerobot_harness import Episode, read_recorded, recording, recording_batched, run_command, run_lerobot  # noqa: E402

HOOK = "_record_actions"  # argv[1] of the subprocess that runs probeflow-eval with the action hook
#: the first chunk differs only by float32 rounding in the two Euler loops (tests/lerobot_adapter/
#: test_rollout_parity.py checks it to 1e-5); later chunks also by what those ~2e-6 differences do to the sim's
#: state and images (that test: 9.8e-5 in LIBERO's second chunk; within 1e-5 when our env replays LeRobot's actions)
CHUNK_TOL = 1e-5


@dataclasses.dataclass
class Side:
    """One evaluator's episodes and its end-to-end time."""

    name: str
    episodes: list[Episode]
    wall_s: float  # end to end

    def per_minute(self) -> tuple[float, float]:
        """Episodes per minute over the episodes' own time, and over the whole run."""
        n = len(self.episodes)
        return 60 * n / sum(e.wall_s for e in self.episodes), 60 * n / self.wall_s


def run_theirs(ckpt: Path, suite: str, tasks: list[str], args: argparse.Namespace) -> Side:
    """Every task through lerobot-eval's ``eval_policy`` (``lerobot_harness.run_lerobot``), timed."""
    start = time.perf_counter()
    episodes = run_lerobot(ckpt, suite, tasks, episodes=args.episodes, batch_size=args.batch_size,
                           max_steps=args.max_steps)  # fmt: skip
    return Side("lerobot-eval", episodes, time.perf_counter() - start)


def run_ours(ckpt: Path, suite: str, tasks: list[str], args: argparse.Namespace, tmp: Path, batch: int = 1) -> Side:
    """``probeflow-eval run --batch batch`` in a subprocess that records each episode's actions (JSON lines)."""
    cmd = run_command(ckpt, suite, tasks, episodes=args.episodes, max_steps=args.max_steps, out=tmp / f"run{batch}",
                      batch=batch)  # fmt: skip
    actions = tmp / f"actions{batch}.jsonl"
    print("probeflow-eval " + " ".join(cmd), flush=True)
    start = time.perf_counter()
    subprocess.run([sys.executable, __file__, HOOK, str(actions), *cmd], check=True)
    wall = time.perf_counter() - start
    return Side(f"probeflow-eval B={batch}", read_recorded(actions), wall)


def hooked_cli(path: Path, argv: list[str]) -> None:
    """The subprocess: ``probeflow-eval ARGV`` with ``lerobot_harness.recording`` around every episode."""
    from probeflow_eval.cli import main
    from probeflow_eval.run import episode

    episode.run_episode = recording(episode.run_episode, path)
    recording_batched(path)  # the same for run --batch
    sys.argv = ["probeflow-eval", *argv]
    main()


# ------------------------------------------------------------------ the comparison
def print_rates(lerobot: Side, ours: Side) -> None:
    """Episodes per minute of each side, and their ratio."""
    for side in (lerobot, ours):
        episode_rate, total_rate = side.per_minute()
        print(f"{side.name:>20}: {episode_rate:6.2f} episodes/min (episode time), {total_rate:6.2f} end to end "
              f"({len(side.episodes)} episodes, {side.wall_s:.0f} s)")  # fmt: skip
    # end to end: a batched run's episodes overlap, so their own times add up to more than the run took
    print(f"{'ratio':>20}: {ours.per_minute()[1] / lerobot.per_minute()[1]:6.2f}x end to end "
          "(probeflow-eval / lerobot-eval)")  # fmt: skip


def compare(lerobot: Side, ours: Side, chunk: int, atol: float) -> None:
    """Per episode: steps, success and seconds of each, and the largest action difference in the first chunk (the
    policy alone: same observation, same noise) and over the steps both ran (the sim feeds differences back)."""
    print_rates(lerobot, ours)
    theirs = {(e.task, e.episode): e for e in lerobot.episodes}
    print(f"\n{'task':<40} ep  steps le/pf  success le/pf   seconds le/pf  max|da| 1st chunk / all  agree")
    agree = 0
    for e in ours.episodes:
        other = theirs.get((e.task, e.episode))
        if other is None:
            print(f"{e.task[:40]:<40} {e.episode:>2}  lerobot-eval has no such episode")
            continue
        n = min(len(e.actions), len(other.actions))
        diff = np.abs(e.actions[:n] - other.actions[:n]).max(axis=1) if n else np.zeros(1)
        same = len(e.actions) == len(other.actions) and diff[:chunk].max() <= CHUNK_TOL and diff.max() <= atol
        agree += same
        print(f"{e.task[:40]:<40} {e.episode:>2}  {len(other.actions):>5}/{len(e.actions):<5}  "
              f"{other.success!s:>6}/{e.success!s:<6}  {other.wall_s:6.1f}/{e.wall_s:<6.1f}  "
              f"{diff[:chunk].max():9.2e} / {diff.max():8.2e}  {'yes' if same else 'NO'}")  # fmt: skip
    print(f"\n{agree}/{len(ours.episodes)} episodes agree: same length, first chunk within {CHUNK_TOL:g}, every "
          f"action within {atol:g}")  # fmt: skip


def resolve_tasks(suite: str, spec: str) -> list[str]:
    """LIBERO tasks by index or name; MetaWorld tasks by name."""
    from probeflow_eval.envs.libero import TASKS

    names = [t.strip() for t in spec.split(",") if t.strip()]
    return [TASKS[suite][int(t)] if suite in TASKS and t.isdigit() else t for t in names]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_object", help="a LIBERO suite or metaworld_mt50")
    parser.add_argument("--tasks", default="0,1", help="LIBERO: indices or names; MetaWorld: names (push-v3)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task")
    parser.add_argument(
        "--batch-size",
        type=int,
        default=1,
        help="lerobot-eval's --eval.batch_size, and probeflow-eval's --batch (run beside --batch 1)",
    )
    parser.add_argument("--max-steps", type=int, default=None, help="step budget (default: the protocol's)")
    parser.add_argument("--atol", type=float, default=1e-2, help="largest action difference that agrees")
    args = parser.parse_args()
    from probeflow_eval.policies._lerobot_build import build_checkpoint

    tasks = resolve_tasks(args.suite, args.tasks)
    family = "metaworld" if args.suite.startswith("metaworld") else "robosuite"
    with tempfile.TemporaryDirectory(prefix="vs_lerobot_eval_") as tmp:
        ckpt = build_checkpoint("smolvla", Path(tmp) / "smolvla", family=family, seed=0)
        lerobot = run_theirs(ckpt, args.suite, tasks, args)
        ours = [run_ours(ckpt, args.suite, tasks, args, Path(tmp), b) for b in sorted({1, args.batch_size})]
        chunk = json.loads((ckpt / "config.json").read_text())["n_action_steps"]
    if len(ours) > 1:  # --batch B beside --batch 1 on the same episodes: end to end, the whole command
        print(f"\nprobeflow-eval --batch {args.batch_size} vs --batch 1: {ours[0].wall_s / ours[1].wall_s:.2f}x the "
              f"episodes per minute (end to end); lerobot-eval --eval.batch_size={args.batch_size}: "
              f"{lerobot.wall_s:.0f} s")  # fmt: skip
    compare(lerobot, ours[-1], chunk, args.atol)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == HOOK:
        hooked_cli(Path(sys.argv[2]), sys.argv[3:])
    else:
        main()
