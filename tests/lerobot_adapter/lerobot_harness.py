"""The same episodes through lerobot-eval 0.7.1 and through ``probeflow-eval run --protocol lerobot``, with the
actions each evaluator sent the env recorded, for ``benchmarks/vs_lerobot_eval.py`` and
``test_rollout_parity.py``.

LeRobot's side (:func:`run_lerobot`) is its own evaluator, in this process: ``lerobot_eval.eval_policy`` on its
``LocalVectorEnv`` (``lerobot_envs.vector_env``), set up as ``eval_main`` sets it up (:func:`lerobot_policy`: env
processors, ``validate_checkpoint``, ``make_policy``, the pre-processor's ``rename_map`` replaced by ``{}``),
seeds from :data:`START_SEED` (its ``--seed`` default), LIBERO init states read through
``lerobot_envs.our_init_states``. :func:`recorded_rollouts` keeps what each ``rollout()`` returned, and
:func:`episodes_from_batches` cuts it into :class:`Episode` s as ``eval_policy`` counts them.

This project's side is ``probeflow-eval`` with :func:`run_command`'s arguments (one worker: in one process, one
torch thread) and :func:`recording` in place of ``probeflow_eval.run.episode.run_episode`` (the serial worker
imports it when each episode starts), which appends each episode's actions to a JSON-lines file (and can step
the env with another evaluator's actions instead); :func:`read_recorded` reads them back.

Both sides draw the same noise: SmolVLA's ``sample_noise`` is replaced by :class:`SameNoise`, what ``FlowPolicy``
draws (per episode a ``torch.Generator`` seeded with the scene seed ``1000 + e``, one
``randn((1, chunk_size, max_action_dim))`` per chunk). Nothing here is applied to a user's run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

START_SEED = 1000  # lerobot-eval's --seed default; this project's --seeds 1 (episode e: scene 1000 + e)
#: what each ``rollout()`` of a run returned: (the batch's seeds, its result, seconds)
Batches = list[tuple[list[int], dict, float]]


@dataclasses.dataclass
class Episode:
    """One episode as an evaluator ran it: the actions it sent the env (before clipping), success, time."""

    task: str
    episode: int
    actions: np.ndarray  # [steps, action_dim]
    success: bool
    wall_s: float


# ------------------------------------------------------------------ LeRobot's side
class SameNoise:
    """SmolVLA's ``sample_noise(shape, device)`` as ``FlowPolicy`` draws noise: row ``i`` of the batch from its own
    generator, seeded with that env's episode seed at the start of each rollout."""

    def __init__(self) -> None:
        self.generators: list[torch.Generator] = []

    def seed(self, seeds: Sequence[int]) -> None:
        """One generator per env of the next rollout, seeded with its episode seed."""
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]

    def __call__(self, shape: Sequence[int], device: Any) -> torch.Tensor:
        """A batch of noise, row ``i`` the next draw of generator ``i``."""
        if shape[0] != len(self.generators):
            raise ValueError(f"noise for a batch of {shape[0]}, seeded for {len(self.generators)}")
        rows = [torch.randn((1, *shape[1:]), generator=g) for g in self.generators]
        return torch.cat(rows).to(device)


@contextlib.contextmanager
def recorded_rollouts(noise: SameNoise, out: Batches) -> Iterator[None]:
    """``lerobot_eval.rollout`` (which ``eval_policy`` calls) seeding ``noise`` and keeping each batch's result."""
    from lerobot.scripts import lerobot_eval

    original = lerobot_eval.rollout

    def rollout(*args: Any, seeds: list[int] | None = None, **kwargs: Any) -> dict:
        if seeds is None:
            raise ValueError("the same noise needs seeded rollouts (eval_policy's start_seed)")
        noise.seed(seeds)
        start = time.perf_counter()
        ret = original(*args, seeds=seeds, **kwargs)
        out.append((list(seeds), ret, time.perf_counter() - start))
        return ret

    lerobot_eval.rollout = rollout
    try:
        yield
    finally:
        lerobot_eval.rollout = original


def lerobot_policy(ckpt: Path, env_config: Any, env: Any) -> dict[str, Any]:
    """Policy and processors, as ``eval_main`` builds them for ``--policy.path=ckpt`` (no ``--rename_map``)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs import descriptor_features, make_env_pre_post_processors, validate_checkpoint
    from lerobot.policies import make_policy, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(ckpt)
    config.pretrained_path, config.device = ckpt, "cpu"
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_config, policy_cfg=config)
    env_config.features = descriptor_features(env.descriptor)
    validate_checkpoint(env.descriptor, config, {}, env_preprocessor=env_pre, env_postprocessor=env_post)
    policy = make_policy(cfg=config, env_cfg=env_config, rename_map={})
    policy.eval()
    overrides = {"device_processor": {"device": "cpu"}, "rename_observations_processor": {"rename_map": {}}}
    pre, post = make_pre_post_processors(policy_cfg=config, pretrained_path=ckpt, preprocessor_overrides=overrides)
    return {"policy": policy, "preprocessor": pre, "postprocessor": post,
            "env_preprocessor": env_pre, "env_postprocessor": env_post}  # fmt: skip


def episodes_from_batches(task: str, batches: Batches, n: int) -> list[Episode]:
    """Each env of each batch as an episode, cut at its first done (as ``eval_policy`` counts it); the first ``n``."""
    out = []
    for seeds, ret, wall in batches:
        done, success = ret["done"], ret["success"]
        for row, seed in enumerate(seeds):
            steps = int(torch.argmax(done[row].to(int))) + 1
            actions = ret["action"][row, :steps].numpy()
            ok = bool(success[row, :steps].any())
            out.append(Episode(task, seed - START_SEED, actions, ok, wall / len(seeds)))
    return out[:n]


def run_lerobot(
    ckpt: Path, suite: str, tasks: list[str], *, episodes: int, batch_size: int = 1, max_steps: int | None = None
) -> list[Episode]:
    """``episodes`` of every task through ``eval_policy``, one ``LocalVectorEnv`` of ``batch_size`` envs per task;
    ``max_steps`` is its ``max_episode_steps`` (None: the env's budget). Torch runs on one thread from here on."""
    import lerobot_envs
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed

    torch.set_num_threads(1)  # as this project's workers (set_single_thread)
    out, built, noise = [], None, SameNoise()
    set_seed(START_SEED)  # as eval_main, once per run (the noise is SameNoise's, the scenes the seeds')
    with lerobot_envs.our_init_states():
        for task in tasks:
            env = lerobot_envs.vector_env(suite, task, batch_size)
            if built is None:  # as eval_main: from the first task's env
                built = lerobot_policy(ckpt, lerobot_envs.env_config(suite, task), env)
                built["policy"].model.sample_noise = noise
            batches: Batches = []
            try:
                with recorded_rollouts(noise, batches), torch.no_grad():
                    eval_policy(env=env, **built, n_episodes=episodes, start_seed=START_SEED,
                                max_episode_steps=max_steps)  # fmt: skip
            finally:
                env.close()
            out += episodes_from_batches(task, batches, episodes)
    return out


# ------------------------------------------------------------------ this project's side
def run_command(
    ckpt: Path, suite: str, tasks: list[str], *, episodes: int, max_steps: int | None, out: Path, batch: int = 1
) -> list[str]:
    """The ``probeflow-eval`` arguments of the same episodes: ``--protocol lerobot``, the checkpoint's own Euler
    steps, ``--seeds 1`` (lerobot-eval's seeds from 1000), one worker (the default), ``--batch batch``."""
    steps = json.loads((ckpt / "config.json").read_text())["num_steps"]
    cmd = ["run", "--policy", f"lerobot:{ckpt}", "--suite", suite, "--tasks", ",".join(tasks),
           "--protocol", "lerobot", "--solver", f"euler:n={steps}", "--seeds", "1",
           "--episodes", str(episodes), "--out", str(out)]  # fmt: skip
    cmd += ["--batch", str(batch)] if batch > 1 else []
    return cmd + (["--max-steps", str(max_steps)] if max_steps else [])


def recording_batched(path: Path) -> None:
    """For ``run --batch``: every slot's executed actions appended to ``path`` as its episode ends, in
    :func:`recording`'s format (patches ``BatchedUnit`` in this process)."""
    from probeflow_eval.run import batched

    step, record = batched.BatchedUnit._step, batched.BatchedUnit._record
    actions: dict[int, list[list[float]]] = {}

    def recorded_step(self: Any, slot: Any) -> None:
        actions.setdefault(id(slot), []).append(np.asarray(slot.queue[0]).tolist())
        step(self, slot)

    def recorded_record(self: Any, slot: Any) -> Any:
        rec = record(self, slot)
        line = {"task": rec.task, "episode": rec.episode, "success": rec.success, "wall_s": rec.wall_s,
                "error": rec.error, "actions": actions.pop(id(slot), [])}  # fmt: skip
        with path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        return rec

    batched.BatchedUnit._step, batched.BatchedUnit._record = recorded_step, recorded_record


def recording(original: Callable[..., Any], path: Path, replay: np.ndarray | None = None) -> Callable[..., Any]:
    """``run_episode`` that also appends the episode's actions (what ``policy.act`` returned) to ``path``.

    With ``replay`` (``[steps, action_dim]``), step ``i`` sends the env ``replay[i]`` in place of the policy's
    action, which is still what is recorded: the policy's answer to the observations another evaluator's actions
    led to."""

    def run_episode(env: Any, policy: Any, **kwargs: Any) -> Any:
        actions: list[list[float]] = []
        act = policy.act

        def recorded(obs: Any) -> np.ndarray:
            action = act(obs)
            actions.append(np.asarray(action).tolist())
            if replay is None:
                return action
            if len(actions) > len(replay):
                raise ValueError(f"step {len(actions)} of an episode that replays {len(replay)} actions")
            return np.asarray(replay[len(actions) - 1], dtype=np.asarray(action).dtype)

        policy.act = recorded
        try:
            rec = original(env, policy, **kwargs)
        finally:
            del policy.act
        line = {"task": rec.task, "episode": rec.episode, "success": rec.success, "wall_s": rec.wall_s,
                "error": rec.error, "actions": actions}  # fmt: skip
        with path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        return rec

    return run_episode


def read_recorded(path: Path) -> list[Episode]:
    """The episodes :func:`recording` wrote to ``path``; an episode that errored raises ``RuntimeError``."""
    episodes = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r["error"]:
            raise RuntimeError(f"{r['task']} episode {r['episode']}: {r['error']}")
        actions = np.asarray(r["actions"], np.float32).reshape(len(r["actions"]), -1)
        episodes.append(Episode(r["task"], r["episode"], actions, r["success"], r["wall_s"]))
    return episodes
