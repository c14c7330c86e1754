"""``eval_info.json`` in lerobot-eval 0.7.1's schema, from a run's records: what a tool that reads lerobot-eval's
output (``info["overall"]["pc_success"]``, its per-task list, its Wilson interval) can read of ours.

lerobot-eval evaluates one policy, so each solver of a run gets its own file, ``eval_info/<solver>.json`` (the
canonical spec in plain characters, as video names spell it), holding exactly the keys ``eval_policy_all``
returns (``lerobot/scripts/lerobot_eval.py``):

- ``per_task``: one entry per task, ``{"task_group", "task_id", "metrics": {"sum_rewards", "max_rewards",
  "successes", "video_paths", "predicted_video_paths", "per_episode": [{"episode_ix", "sum_reward", "max_reward",
  "success", "seed"}]}, "n_episodes", "n_success", "pc_success", "pc_success_ci95"}``;
- ``per_group``: group -> ``{"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "n_success",
  "pc_success_ci95", "video_paths", "predicted_video_paths"}``;
- ``overall``: the same over every episode, with ``eval_s`` and ``eval_ep_s``.

How our runs map onto it: a task's ``task_group`` and ``task_id`` are what lerobot-eval's env factories give the
same tasks (:func:`lerobot_tasks`); ``seed`` is the episode's scene seed (``seed * 1000 + episode``: lerobot-eval's
``--seed 1000`` is our ``--seeds 1``) and ``episode_ix`` counts a task's episodes in (seed, episode) order;
``success`` is the record's (complete at some step: lerobot-eval's "any" over the steps). Episodes stopped by a
machine error are left out, as from every rate. ``eval_s`` is the sum of the solver's episodes' ``wall_s`` (each
episode's own time; lerobot-eval's is its loop's wall clock), ``video_paths`` are relative to the run directory,
``predicted_video_paths`` is always empty (no world-model policy here), and a mean over nothing, or over
rewards older records lack, is ``null`` where lerobot-eval's ``json.dump`` writes ``NaN``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from statistics import NormalDist
from typing import Any

import numpy as np

from probeflow_eval.results.aggregate import is_outcome, wilson
from probeflow_eval.results.records import EpisodeRecord

#: lerobot's ``success_summary``: a 95% Wilson interval from the exact normal quantile (not 1.96)
Z95 = NormalDist().inv_cdf(0.975)
#: the folder of a run directory (and the default ``report eval-info --out``) its files go in
EVAL_INFO = "eval_info"
LIBERO_PREFIX = "libero"
#: (evaluation seed, episode) -> the episode's scene seed
SceneSeed = Callable[[int, int], int]


def lerobot_tasks(suite: str, tasks: Iterable[str]) -> list[tuple[str, int, str]]:
    """``(task_group, task_id, task)`` of each task, as lerobot-eval names it, in the order it runs them.

    LIBERO: the suite is the group and a task's id its index in the suite (``--env.task=libero_spatial``).
    MetaWorld: a difficulty group the run covers whole is a group, its tasks numbered in the group's order
    (``--env.task=easy``); any other task is a group of its own, id 0 (lerobot's "custom task"). Other suites have
    no lerobot-eval env: each task is its own group, as a custom task."""
    from probeflow_eval.envs import get_suite

    tasks, suite_obj = list(tasks), get_suite(suite)
    if suite.startswith(LIBERO_PREFIX):
        order = suite_obj.tasks()
        return sorted(((suite, order.index(t), t) for t in tasks), key=lambda g: g[1])
    out, left = [], list(tasks)
    if suite.startswith("metaworld"):
        for name in ("easy", "medium", "hard", "very_hard"):
            members = suite_obj.groups().get(name, [])
            if members and set(members) <= set(left):
                out += [(name, i, t) for i, t in enumerate(members)]
                left = [t for t in left if t not in members]
    return out + [(t, 0, t) for t in left]


def eval_info(
    records: Iterable[EpisodeRecord], suite: str, tasks: Iterable[str], solver: str, scene: SceneSeed
) -> dict[str, Any]:
    """The ``eval_info.json`` of ``solver`` (a canonical spec) over ``records``, in lerobot-eval 0.7.1's schema;
    ``scene(seed, episode)`` is an episode's scene seed (``run.episode.episode_seed``, a floor above this one)."""
    mine = [r for r in records if r.solver == solver and is_outcome(r)]
    per_task, groups, ordered = [], {}, []  # ordered: every episode in lerobot-eval's order (task by task)
    for group, task_id, task in lerobot_tasks(suite, tasks):
        episodes = sorted((r for r in mine if r.task == task), key=lambda r: (r.seed, r.episode))
        if not episodes:
            continue
        per_episode = [
            {
                "episode_ix": i,
                "sum_reward": r.sum_reward,
                "max_reward": r.max_reward,
                "success": r.success,
                "seed": scene(r.seed, r.episode),
            }
            for i, r in enumerate(episodes)
        ]
        metrics = {
            "sum_rewards": [e["sum_reward"] for e in per_episode],
            "max_rewards": [e["max_reward"] for e in per_episode],
            "successes": [e["success"] for e in per_episode],
            "video_paths": [r.video for r in episodes if r.video],
            "predicted_video_paths": [],
            "per_episode": per_episode,
        }
        per_task.append({"task_group": group, "task_id": task_id, "metrics": metrics, **_success(metrics)})
        groups.setdefault(group, []).extend(episodes)
        ordered += episodes
    overall = {**_aggregate(ordered), "eval_s": sum(r.wall_s for r in ordered)}
    overall["eval_ep_s"] = overall["eval_s"] / max(1, len(ordered))
    overall["video_paths"] = overall.pop("video_paths")  # lerobot's key order: the timings, then the paths
    overall["predicted_video_paths"] = overall.pop("predicted_video_paths")
    return {"per_task": per_task, "per_group": {g: _aggregate(rs) for g, rs in groups.items()}, "overall": overall}


def _success(metrics: dict[str, Any]) -> dict[str, Any]:
    """lerobot's ``success_summary``: counts, the rate in percent and its 95% Wilson interval in percent."""
    n, k = len(metrics["successes"]), sum(bool(s) for s in metrics["successes"])
    low, high = wilson(k, n, z=Z95)
    return {
        "n_episodes": n,
        "n_success": k,
        "pc_success": 100.0 * k / n if n else math.nan,
        "pc_success_ci95": [100.0 * low, 100.0 * high],
    }


def _aggregate(records: list[EpisodeRecord]) -> dict[str, Any]:
    """A ``per_group`` entry (and the start of ``overall``) as ``eval_policy_all`` builds it."""
    summary = _success({"successes": [r.success for r in records]})
    return {
        "avg_sum_reward": _nanmean([r.sum_reward for r in records]),
        "avg_max_reward": _nanmean([r.max_reward for r in records]),
        "pc_success": _nanmean([r.success for r in records]) * 100,  # its arithmetic, to the last bit
        "n_episodes": len(records),
        "n_success": summary["n_success"],
        "pc_success_ci95": summary["pc_success_ci95"],
        "video_paths": [r.video for r in records if r.video],
        "predicted_video_paths": [],
    }


def _nanmean(values: list[float]) -> float:
    """``np.nanmean`` as ``eval_policy_all`` takes it (NaN for nothing, without numpy's warning)."""
    array = np.array(values, dtype=float)
    return float(np.nanmean(array)) if np.any(~np.isnan(array)) else math.nan


def eval_info_files(records: list[EpisodeRecord], manifest: dict[str, Any], scene: SceneSeed) -> dict[str, bytes]:
    """``<solver>.json`` -> its bytes (strict JSON, indented as lerobot-eval's), one per solver of the run, in its
    order; the manifest says the suite, the tasks and the solvers."""
    from probeflow_eval.core._io import plain_name
    from probeflow_eval.core._json import dumps

    config = manifest["config"]
    tasks = config.get("tasks") or sorted({r.task for r in records})
    return {
        f"{plain_name(entry['spec'])}.json": (
            dumps(eval_info(records, config["suite"], tasks, entry["spec"], scene), indent=2) + "\n"
        ).encode()
        for entry in manifest["solvers"]
    }
