"""Flow-matching behaviour cloning on a demonstration dataset, written out as a checkpoint directory.

Loss: ``x_t = t * x1 + (1 - t) * x0``, regress ``velocity(x_t, t, cond)`` onto ``x1 - x0``, with
``x0 ~ N(0, I)`` and ``t ~ U(0, 1)`` (or beta / logit-normal). Examples: every step ``i`` of every successful
episode, ``obs = state[i]``, target ``action[i : i + H]`` padded by repeating the episode's last action.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

import probeflow_eval
from probeflow_eval.core._checks import is_int
from probeflow_eval.core._command import command_line
from probeflow_eval.core._settings import parse_given, setting
from probeflow_eval.demos.data import DemoDataset, load_dataset
from probeflow_eval.policies.checkpoint import PolicyConfig, check_checkpoint_out, check_device, save_policy
from probeflow_eval.policies.models import (
    ARCHITECTURES,
    EncoderConfig,
    ModelConfig,
    ReferenceFlowModel,
    batch_kernels,
    build_model,
)
from probeflow_eval.policies.normalizer import Normalizer

log = logging.getLogger(__name__)

T_SAMPLING = ("uniform", "beta", "logit_normal")
#: The end-of-training loss is measured on at most this many examples, with fixed noise and times.
EVAL_EXAMPLES = 4096


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. Validated on construction; stored in the checkpoint's config.json."""

    tasks: tuple[str, ...] | None = setting(
        None, "--tasks", "comma-separated tasks to train on (default: all)", parse=lambda raw, _: _task_names(raw)
    )
    #: regexes over the dataset's state-slice names (``meta.json`` ``state_layout``); a slice is kept when one
    #: matches its whole name, e.g. ``("robot0_eef_pos", "robot0_gripper_qpos", ".*_pos")``. None: the whole state
    state_keys: tuple[str, ...] | None = setting(
        None,
        "--state-keys",
        "comma-separated regexes over the state's slice names (meta.json state_layout) to train on, e.g. "
        "'robot0_eef_pos,robot0_gripper_qpos,.*_pos' (default: the whole state)",
        parse=lambda raw, _: tuple(k.strip() for k in raw.split(",")) if isinstance(raw, str) else raw,
    )
    use_task_id: bool = setting(
        True, "--task-id/--no-task-id", "learned task embedding (multi-task; ignored for one task)", cli=bool
    )
    horizon: int = setting(16, "--horizon", "action chunk length H", cli=int)
    n_action_steps: int = setting(8, "--n-action-steps", "actions executed per chunk K", cli=int)
    arch: str = setting("film_mlp", "--arch", "velocity head: film_mlp or dit")
    width: int = setting(256, "--width", "head and encoder width", cli=int)
    blocks: int = setting(4, "--blocks", "residual blocks (film_mlp) or layers (dit)", cli=int)
    steps: int = setting(5000, "--steps", "optimiser iterations", cli=int)
    batch_size: int = setting(256, "--batch-size", "", cli=int)
    lr: float = setting(1e-3, "--lr", "peak AdamW learning rate (cosine decay)", cli=float)
    weight_decay: float = setting(1e-4, "--weight-decay", "", cli=float)
    warmup_steps: int = setting(200, "--warmup-steps", "", cli=int)
    grad_clip: float = setting(1.0, "--grad-clip", "max gradient norm; 0 disables", cli=float)
    t_sampling: str = setting("uniform", "--t-sampling", "uniform, beta or logit_normal")
    seed: int = setting(0, "--seed", "seed for weights, batches and noise", cli=int)
    device: str = setting("cpu", "--device", "torch device, e.g. cpu or cuda")
    progress: bool = setting(True, "--progress/--no-progress", "progress bar with the loss", cli=bool)

    def __post_init__(self) -> None:
        if self.tasks is not None:
            tasks = tuple(self.tasks) if isinstance(self.tasks, (list, tuple)) else None
            if not tasks or not all(isinstance(t, str) and t.strip() for t in tasks):
                raise ValueError(f"tasks must be None (all) or a non-empty list of task names, got {self.tasks!r}")
            if len(set(tasks)) != len(tasks):
                raise ValueError(f"tasks must not repeat, got {list(tasks)}")
            object.__setattr__(self, "tasks", tasks)
        if self.state_keys is not None:
            keys = tuple(self.state_keys) if isinstance(self.state_keys, (list, tuple)) else None
            if not keys or not all(isinstance(k, str) and k.strip() for k in keys):
                raise ValueError(
                    f"state_keys must be None (the whole state) or a non-empty list of regexes, got {self.state_keys!r}"
                )
            for key in keys:
                try:
                    re.compile(key)
                except re.error as err:
                    raise ValueError(f"state_keys: {key!r} is not a regular expression ({err})") from None
            object.__setattr__(self, "state_keys", keys)
        for name in ("use_task_id", "progress"):
            _require(isinstance(getattr(self, name), bool), f"{name} must be a bool", getattr(self, name))
        for name in ("horizon", "n_action_steps", "width", "blocks", "steps", "batch_size"):
            _require(
                is_int(getattr(self, name)) and getattr(self, name) >= 1,
                f"{name} must be an int >= 1",
                getattr(self, name),
            )
        _require(
            is_int(self.warmup_steps) and self.warmup_steps >= 0, "warmup_steps must be an int >= 0", self.warmup_steps
        )
        _require(is_int(self.seed), "seed must be an int", self.seed)
        _require(
            self.n_action_steps <= self.horizon,
            f"n_action_steps must be <= horizon={self.horizon}",
            self.n_action_steps,
        )
        for name in ("lr", "weight_decay", "grad_clip"):
            value = getattr(self, name)
            _require(
                _is_number(value) and math.isfinite(value) and value >= 0, f"{name} must be a finite number >= 0", value
            )
        _require(self.lr > 0, "lr must be > 0", self.lr)
        _require(self.t_sampling in T_SAMPLING, f"t_sampling must be one of {', '.join(T_SAMPLING)}", self.t_sampling)
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError):
            raise ValueError(
                f"device must be a torch device string like 'cpu' or 'cuda:0', got {self.device!r}"
            ) from None
        self.model_config(state_dim=1, action_dim=1, n_tasks=0)  # arch name and width/blocks fit the head

    @classmethod
    def resolve(cls, **raw: Any) -> TrainConfig:
        """CLI values -> a config: ``tasks`` and ``state_keys`` are comma lists; a None is "not given" and takes the
        field's default."""
        return cls(**parse_given(cls, raw))

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["tasks"] = list(self.tasks) if self.tasks is not None else None
        data["state_keys"] = list(self.state_keys) if self.state_keys is not None else None
        return data

    def command(self, data: Any, out: Any) -> str:
        """The ``probeflow-eval train`` line that trains this config on ``data`` into ``out``.

        Every option spelled out, so a change of defaults does not change what it reproduces.
        """
        flags: list[tuple[str, Any]] = [("--data", data), ("--out", out)]
        for key, value in self.to_dict().items():
            if key == "progress":
                continue  # how training looks, not what it makes
            if key in ("tasks", "state_keys"):
                flags.append((f"--{key.replace('_', '-')}", None if value is None else ",".join(value)))
            elif key == "use_task_id":
                flags.append(("--task-id" if value else "--no-task-id", True))
            else:
                flags.append((f"--{key.replace('_', '-')}", value))
        return command_line("train", flags)

    def model_config(self, state_dim: int, action_dim: int, n_tasks: int) -> ModelConfig:
        head = ARCHITECTURES.get(self.arch).config_for(
            horizon=self.horizon, action_dim=action_dim, cond_dim=self.width, width=self.width, blocks=self.blocks
        )
        encoder = EncoderConfig(state_dim=state_dim, cond_dim=self.width, hidden=self.width, n_tasks=n_tasks)
        return ModelConfig(arch=self.arch, encoder=encoder, head=head)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _require(condition: bool, what: str, got: Any) -> None:
    if not condition:
        raise ValueError(f"{what}, got {got!r}")


# ----------------------------------------------------------------- examples
@dataclasses.dataclass(frozen=True)
class Examples:
    """Training examples as indices into the concatenated successful episodes (chunks gathered per batch)."""

    states: torch.Tensor  #: float32 [N, S], normalised
    actions: torch.Tensor  #: float32 [N, A], normalised to [-1, 1]
    last: torch.Tensor  #: int64 [N]: row of the episode's last step
    task_index: torch.Tensor  #: int64 [N]
    episodes: int

    def __len__(self) -> int:
        return self.states.shape[0]

    def batch(self, rows: torch.Tensor, horizon: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        steps = torch.minimum(rows[:, None] + torch.arange(horizon, device=rows.device), self.last[rows][:, None])
        return {"state": self.states[rows], "task_index": self.task_index[rows]}, self.actions[steps]

    def to(self, device: torch.device) -> Examples:
        tensors = {f: getattr(self, f).to(device) for f in ("states", "actions", "last", "task_index")}
        return Examples(**tensors, episodes=self.episodes)


def select_state(dataset: DemoDataset, tasks: tuple[str, ...], keys: tuple[str, ...] | None) -> tuple[int, ...] | None:
    """State columns whose slice name fully matches one of ``keys``; the same columns for every task, or a
    ValueError."""
    if keys is None:
        return None
    layouts = dataset.meta.get("state_layout")
    if not layouts:
        raise ValueError(
            f"state_keys needs the state's slice names, and {dataset.root}/meta.json has no state_layout "
            "(collect with an env that names them: LIBERO, robosuite)"
        )
    chosen: dict[tuple[int, ...], list[str]] = {}
    for task in tasks:
        index, i = [], 0
        for name, width in layouts[task]:
            if any(re.fullmatch(k, name) for k in keys):
                index += range(i, i + width)
            i += width
        chosen.setdefault(tuple(index), []).append(task)
    if len(chosen) > 1:
        raise ValueError(
            f"state_keys {list(keys)} pick different state columns in different tasks "
            f"({'; '.join(f'{len(v)} task(s) e.g. {v[0]}: {len(k)} columns' for k, v in chosen.items())})"
        )
    index = next(iter(chosen))
    if not index:
        names = sorted({n for t in tasks for n, _ in layouts[t]})
        raise ValueError(f"state_keys {list(keys)} match no state slice; the names are: {', '.join(names)}")
    return index


def select_tasks(dataset: DemoDataset, tasks: tuple[str, ...] | None) -> tuple[str, ...]:
    available = list(dataset.tasks)
    if tasks is None:
        return tuple(available)
    unknown = [t for t in tasks if t not in dataset.tasks]
    if unknown:
        raise ValueError(f"tasks {unknown} are not in the dataset {dataset.root}; it has: {', '.join(available)}")
    return tasks


def collect_examples(
    dataset: DemoDataset, tasks: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Raw (state, action, last-row, task index) arrays over every successful episode of ``tasks``."""
    states, actions, last, index, episodes = [], [], [], [], 0
    offset = 0
    for i, task in enumerate(tasks):
        n_before = episodes
        for state, action, _mode in dataset.tasks[task].episodes(only_success=True):
            if len(state) == 0:
                continue
            states.append(state)
            actions.append(action)
            last.append(np.full(len(state), offset + len(state) - 1, dtype=np.int64))
            index.append(np.full(len(state), i, dtype=np.int64))
            offset += len(state)
            episodes += 1
        if episodes == n_before:
            raise ValueError(f"task {task!r} has no successful episodes in {dataset.root}; nothing to learn from")
    return np.concatenate(states), np.concatenate(actions), np.concatenate(last), np.concatenate(index), episodes


# ----------------------------------------------------------------- training
def sample_t(n: int, how: str, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    if how == "uniform":
        return torch.rand(n, generator=generator, device=device)
    if how == "logit_normal":
        return torch.sigmoid(torch.randn(n, generator=generator, device=device))
    # pi0's schedule: s * (1 - Beta(1.5, 1)), s = 0.999, which favours the noisy end (t near 0).
    beta = torch.rand(n, generator=generator, device=device).pow(1 / 1.5)
    return 0.999 * (1 - beta)


def fm_loss(
    model: ReferenceFlowModel, obs: dict[str, torch.Tensor], x1: torch.Tensor, t: torch.Tensor, x0: torch.Tensor
) -> torch.Tensor:
    tt = t.view(-1, 1, 1)
    v = model.velocity(tt * x1 + (1 - tt) * x0, t, model.encode(obs))
    return F.mse_loss(v, x1 - x0)


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


@torch.no_grad()
def evaluate_loss(model: ReferenceFlowModel, data: Examples, horizon: int, seed: int) -> float:
    """FM loss on a fixed subset with fixed noise and times: comparable before and after training."""
    was_training = model.training
    model.eval()
    device = data.states.device
    gen = torch.Generator(device=device).manual_seed(seed + 1)
    n = min(len(data), EVAL_EXAMPLES)
    rows = torch.randperm(len(data), generator=gen, device=device)[:n]
    total = 0.0
    for chunk in rows.split(1024):
        obs, x1 = data.batch(chunk, horizon)
        t = torch.rand(len(chunk), generator=gen, device=device)
        x0 = torch.randn(x1.shape, generator=gen, device=device)
        total += float(fm_loss(model, obs, x1, t, x0)) * len(chunk)
    model.train(was_training)
    return total / n


def train_policy(dataset_dir: str | Path, out_dir: str | Path, config: TrainConfig, *, overwrite: bool = False) -> Path:
    """Train a reference flow policy on ``dataset_dir`` and save it as a checkpoint at ``out_dir``.

    Refuses, before training, an ``out_dir`` that cannot take the checkpoint (a link, a file, read-only, the
    dataset itself) and one that already holds a checkpoint unless ``overwrite``.
    """
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    check_checkpoint_out(out_dir, overwrite=overwrite, source=Path(dataset_dir), source_flag="--data")
    check_device(config.device)
    dataset = load_dataset(dataset_dir)
    tasks = select_tasks(dataset, config.tasks)
    state_index = select_state(dataset, tasks, config.state_keys)
    device = torch.device(config.device)
    data, normalizer = _normalized_examples(dataset, tasks, state_index, device)
    n_tasks = len(tasks) if config.use_task_id and len(tasks) > 1 else 0
    model_config = config.model_config(data.states.shape[1], dataset.action_dim, n_tasks)
    with torch.random.fork_rng(devices=[]):  # weights from the seed, without touching the caller's RNG
        torch.manual_seed(config.seed)
        model = build_model(model_config)
    model.to(device)

    # Training batches are never closed-loop batches: RowLinear's row-by-row products (which keep a batched
    # episode's actions equal to its batch-1 ones) would make every step ~40x slower here.
    with batch_kernels():
        initial = evaluate_loss(model, data, config.horizon, config.seed)
        started = time.perf_counter()
        last_loss = _fit(model, data, config, device)
        seconds = time.perf_counter() - started
        final = evaluate_loss(model, data, config.horizon, config.seed)
    log.info(
        "trained %s for %d steps in %.1fs: final batch loss %.4f, train loss %.4f (was %.4f)",
        config.arch,
        config.steps,
        seconds,
        last_loss,
        final,
        initial,
    )

    summary = {
        "initial_train_loss": initial,
        "final_train_loss": final,
        "final_batch_loss": last_loss,
        "seconds": round(seconds, 2),
        "steps_per_s": round(config.steps / seconds, 2) if seconds > 0 else None,
        "examples": len(data),
        "episodes": data.episodes,
        "torch_threads": torch.get_num_threads(),
    }
    policy_config = PolicyConfig(
        model=model_config,
        tasks=tasks,
        n_action_steps=config.n_action_steps,
        state_index=state_index,
        train=config.to_dict(),
        dataset=_dataset_summary(dataset, tasks),
        training=summary,
    )
    # the card goes with the weights and config, so a failed save leaves no card of a checkpoint that is not there
    return save_policy(model.cpu(), normalizer, policy_config, out_dir, card=_model_card(Path(out_dir), policy_config))


def _normalized_examples(
    dataset: DemoDataset, tasks: tuple[str, ...], state_index: tuple[int, ...] | None, device: torch.device
) -> tuple[Examples, Normalizer]:
    """Every (state, action chunk) example of ``tasks``, on the state columns kept, normalised by a normalizer fit
    on them."""
    states, actions, last, index, episodes = collect_examples(dataset, tasks)
    if state_index is not None:
        states = states[:, list(state_index)]
    normalizer = Normalizer.fit(torch.from_numpy(states), torch.from_numpy(actions))
    data = Examples(
        states=normalizer.normalize_state(torch.from_numpy(states)),
        actions=normalizer.normalize_action(torch.from_numpy(actions)),
        last=torch.from_numpy(last),
        task_index=torch.from_numpy(index),
        episodes=episodes,
    ).to(device)
    return data, normalizer


def _fit(model: ReferenceFlowModel, data: Examples, config: TrainConfig, device: torch.device) -> float:
    from tqdm.auto import tqdm

    model.train()
    gen = torch.Generator(device=device).manual_seed(config.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, config.warmup_steps, config.steps))
    bar = tqdm(range(config.steps), desc=f"train {config.arch}", disable=not config.progress, dynamic_ncols=True)
    running, loss_value = None, math.nan
    for step in bar:
        rows = torch.randint(len(data), (config.batch_size,), generator=gen, device=device)
        obs, x1 = data.batch(rows, config.horizon)
        t = sample_t(config.batch_size, config.t_sampling, gen, device)
        x0 = torch.randn(x1.shape, generator=gen, device=device)
        loss = fm_loss(model, obs, x1, t, x0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        sched.step()
        if step % 25 == 0 or step == config.steps - 1:
            loss_value = float(loss.detach())
            running = loss_value if running is None else 0.9 * running + 0.1 * loss_value
            bar.set_postfix(loss=f"{running:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}", refresh=False)
    bar.close()
    if not math.isfinite(loss_value):
        raise FloatingPointError(f"training diverged: loss {loss_value} (try a lower lr than {config.lr})")
    return loss_value


def _dataset_summary(dataset: DemoDataset, tasks: tuple[str, ...]) -> dict[str, Any]:
    keep = ("format", "suite", "state_dim", "action_dim", "multimodality", "command", "created")
    summary = {k: dataset.meta[k] for k in keep if k in dataset.meta}
    summary["path"] = str(Path(dataset.root).resolve())
    summary["episodes"] = {
        t: {"total": int(len(d.success)), "successful": int(np.sum(d.success))}
        for t, d in dataset.tasks.items()
        if t in tasks
    }
    return summary


def _model_card(path: Path, config: PolicyConfig) -> str:
    train, training = config.train or {}, config.training or {}
    lines = [
        f"# {path.name}",
        "",
        f"Flow-matching policy, arch `{config.model.arch}`, horizon {config.model.head.horizon}, "
        f"executes {config.n_action_steps} actions per chunk. probeflow-eval {probeflow_eval.__version__}.",
        "",
        "## Data",
        f"- dataset: `{(config.dataset or {}).get('path')}` (suite {(config.dataset or {}).get('suite')})",
        f"- tasks ({len(config.tasks)}): {', '.join(config.tasks)}",
        f"- {training.get('episodes')} successful episodes, {training.get('examples')} examples",
        "",
        "## Recipe",
        "Reproduce with:",
        "```",
        TrainConfig(**train).command((config.dataset or {}).get("path"), path.name),
        "```",
        "```json",
        json.dumps(train, indent=2, sort_keys=True),
        "```",
        f"Train loss {training.get('initial_train_loss', math.nan):.4f} -> "
        f"{training.get('final_train_loss', math.nan):.4f} in {training.get('seconds')} s.",
        "",
        "## Success by solver",
        "Not measured yet: run `probeflow-eval` evaluation on this checkpoint and paste the table here.",
        "",
    ]
    return "\n".join(lines)


def _task_names(raw: str | tuple[str, ...]) -> tuple[str, ...]:
    """``--tasks``: a comma list of task names; a name left empty is refused."""
    names = tuple(n.strip() for n in raw.split(",")) if isinstance(raw, str) else tuple(raw)
    if not all(names):
        raise ValueError(f"--tasks must be comma-separated task names, got {raw!r}")
    return names
