"""Roll out scripted experts into a demonstration dataset (format: ``probeflow_eval.demos.data``).

A collection owns its directory and its processes, as a run does (``probeflow_eval.run``):

- ``collect.json`` is written first: the config the directory is being collected for, then each finished task
  with the sha256 of its ``.npz``. Every file is written whole through ``probeflow_eval.core._io``, and ``meta.json``
  last, so a directory holding ``meta.json`` is a complete dataset and one without it is resumable.
- Rerunning the same command on an unfinished directory keeps the tasks ``collect.json`` lists (while their
  file still has that sha256) and collects the rest. A task's bytes depend only on the config and the task, so
  the result is byte-identical to a collection never interrupted. Another config is refused; ``--overwrite``
  starts over, as it must to replace a complete dataset.
- The first Ctrl-C or SIGTERM cancels every task in flight at its next env step and raises
  :class:`CollectInterrupted`; a second leaves at once. Worker processes die with the collection (their pipe's
  end-of-file, and ``PR_SET_PDEATHSIG`` on Linux), so none outlives it.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import pickle
import queue
import re
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from probeflow_eval.core._io import OutputError, check_output_dir, make_dir, refuse_link, write_text
from probeflow_eval.core._process import WorkerSlot, die_with_parent, listen, reap, worker_signals
from probeflow_eval.core._progress import progress_bar
from probeflow_eval.core._settings import parse_given, setting
from probeflow_eval.demos.data import TaskDemos, write_meta, write_task_demos
from probeflow_eval.demos.experts import EXPERT_STYLES, make_expert

#: Demonstrations use env seeds from here on; evaluation seeds stay below it, so no test scene is a demo scene.
#: (Suites with a fixed set of scenes map seeds onto it, LIBERO as init state = seed % 50: use ``first_scene``.)
DEMO_SEED_BASE = 100_000
#: Scenes each collection seed owns above DEMO_SEED_BASE (seed s: s * SCENES_PER_SEED + first_scene + ...).
SCENES_PER_SEED = 10_000
JOURNAL, JOURNAL_FORMAT = "collect.json", "probeflow-collect/1"
#: Seconds a stopping worker gets to cancel its task and exit before it is killed.
STOP_GRACE_S = 5.0


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """One collection, stored in ``collect.json`` and ``meta.json``. Each field's default is the one default of
    its setting (the CLI passes None, "not given"; :meth:`resolve` fills it); ``tasks`` must be given."""

    suite: str = setting("metaworld_mt50", "--suite", "env suite")
    tasks: tuple[str, ...] = ()  #: ``--tasks`` (required), resolved against the suite by :meth:`resolve`
    episodes: int = setting(50, "--episodes", "demonstrations per task", cli=int)
    style: str = setting(
        "via_point",
        "--style",
        "expert style: scripted (one mode), or multimodal: wall_detour (MetaWorld's walls), bowl_rim "
        "(libero_spatial), via_point",
    )
    seed: int = setting(0, "--seed", "collection seed (demo scenes never overlap evaluation scenes)", cli=int)
    max_episode_steps: int = setting(500, "--max-steps", "step limit per demonstration", cli=int)
    #: scene index of the first demonstration. LIBERO has 50 fixed init states per task (init state = seed % 50)
    #: and evaluation episode ``i`` uses init state ``i``: ``first_scene=10`` keeps demos off episodes 0-9.
    first_scene: int = setting(
        0,
        "--first-scene",
        "scene of the first demo; LIBERO: 10 holds out the init states 0-9 that evaluation episodes 0-9 use",
        cli=int,
    )

    def __post_init__(self) -> None:
        from probeflow_eval.run.config import MAX_EPISODE_STEPS, MAX_EPISODES, MAX_SEED, check_int

        check_int(self.episodes, "episodes", 1, MAX_EPISODES)
        check_int(self.seed, "seed", 0, MAX_SEED)  # a negative seed would reach below DEMO_SEED_BASE: test scenes
        check_int(self.first_scene, "first_scene", 0, SCENES_PER_SEED - MAX_EPISODES)  # seeds' scenes never overlap
        check_int(self.max_episode_steps, "max_episode_steps", 1, MAX_EPISODE_STEPS)
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        EXPERT_STYLES.get(self.style)  # unknown style -> the list of valid ones

    @classmethod
    def resolve(cls, selection: str, **given: Any) -> CollectConfig:
        """CLI values -> a config: ``selection`` is ``--tasks`` ('all', groups or a comma list), a None is "not
        given" and takes the field's default."""
        from probeflow_eval.envs import resolve_tasks

        options = parse_given(cls, given)
        suite = options.get("suite", _COLLECT_DEFAULTS["suite"])
        return cls(**{**options, "tasks": tuple(resolve_tasks(suite, selection))})

    def command(self, out: str | Path, selection: str | None = None, workers: int = 1) -> str:
        """The ``probeflow-eval collect`` line that makes this dataset in ``out``, every setting spelled out.

        ``selection`` is the ``--tasks`` text as given (so 'all' stays 'all'; default: the task list). ``workers``
        > 1 is added for a resume line only: the data do not depend on it.
        """
        from probeflow_eval.core._command import command_line

        return command_line(
            "collect",
            [
                ("--suite", self.suite),
                ("--tasks", selection or ",".join(self.tasks)),
                ("--episodes", self.episodes),
                ("--style", self.style),
                ("--seed", self.seed),
                ("--max-steps", self.max_episode_steps),
                ("--first-scene", self.first_scene),
                ("--out", out),
                ("--workers", workers if workers > 1 else None),
            ],
        )


#: Each CollectConfig field's default, by name (what the CLI's help shows).
_COLLECT_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CollectConfig)}


def env_seed(config: CollectConfig, episode: int, n_modes: int = 1) -> int:
    """Scene seed of a demonstration. A multimodal expert shows every scene once in each of its modes
    (episodes ``k * n_modes ... k * n_modes + n_modes - 1`` share scene ``k``), so the mode cannot be read off
    the scene: with one mode per scene a network can memorise scene -> mode and the data are unimodal again."""
    return DEMO_SEED_BASE + config.seed * SCENES_PER_SEED + config.first_scene + episode // n_modes


def state_layout(env) -> list[tuple[str, int]] | None:
    """``(name, width)`` of every slice of ``obs["state"]`` when the env says (LIBERO, robosuite), else None."""
    layout = getattr(env.unwrapped, "state_layout", None)
    return None if layout is None else [(str(name), int(width)) for name, width in layout]


class CollectCancelled(Exception):
    """Raised by :func:`collect_task` when ``should_stop`` says so; nothing of the task is kept."""


class CollectInterrupted(Exception):
    """Raised by :func:`collect` after a clean stop: finished tasks are kept; rerunning the command resumes."""

    def __init__(self, signum: int, kept: int, total: int, out: Path) -> None:
        self.signum = signum
        super().__init__(
            f"interrupted by {signal.Signals(signum).name}: {kept} of {total} tasks kept in {out} (no meta.json yet)"
        )

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def collect_task(
    config: CollectConfig,
    task: str,
    on_episode: Callable[[bool], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> TaskDemos:
    """Every demonstration of ``task``; raises CollectCancelled at the first env step where ``should_stop()``."""
    from probeflow_eval.envs import make_env

    env = make_env(config.suite, task, max_episode_steps=config.max_episode_steps)
    expert = make_expert(config.style, env)  # built for this env: reads its task and state layout
    layout = state_layout(env)
    states, actions, ends, success, modes, seeds = [], [], [], [], [], []
    try:
        for episode in range(config.episodes):
            seed = env_seed(config, episode, expert.n_modes)
            obs, info = env.reset(seed=seed)
            expert.reset(obs["state"], episode)
            ok = False
            while True:
                if should_stop():
                    raise CollectCancelled(task)
                action = np.clip(expert.get_action(obs["state"]), env.action_space.low, env.action_space.high)
                states.append(obs["state"])
                actions.append(action.astype(np.float32))
                obs, _, terminated, truncated, info = env.step(action)
                ok = ok or bool(info["is_success"])
                if terminated or truncated:
                    break
            ends.append(len(states))
            success.append(ok)
            modes.append(expert.mode)
            seeds.append(seed)
            if on_episode is not None:
                on_episode(ok)
    finally:
        env.close()
    return TaskDemos(
        task=task,
        state=np.stack(states).astype(np.float32),
        action=np.stack(actions).astype(np.float32),
        episode_ends=np.asarray(ends, dtype=np.int64),
        success=np.asarray(success, dtype=bool),
        mode=np.asarray(modes, dtype=np.int64),
        seed=np.asarray(seeds, dtype=np.int64),
        state_layout=layout,
    )


def collect(
    config: CollectConfig,
    out: str | Path,
    command: str = "",
    progress: bool = True,
    workers: int = 1,
    overwrite: bool = False,
) -> dict[str, float]:
    """Collect every task into ``out``; returns the expert success rate per task.

    ``workers > 1`` collects tasks in parallel processes (one task each at a time); every task's episodes and
    scenes are the same as with one worker, so the dataset does not depend on it. ``out`` is checked before any
    work: a complete dataset there is refused unless ``overwrite``; an unfinished one of this config resumes.
    """
    from probeflow_eval.run.config import MAX_WORKERS, check_int

    check_int(workers, "workers", 1, MAX_WORKERS)
    out = Path(out)
    journal = _Journal.open(out, config, overwrite)
    from probeflow_eval.run.interrupt import Interrupt  # after the checks: it brings torch, seconds to import

    todo = [task for task in config.tasks if task not in journal.done]
    started = time.time()
    with Interrupt() as interrupt, _Bar(config, journal, progress) as bar:

        def record(task: str, result: dict[str, Any]) -> None:
            journal.record(task, result)
            bar.task_done(task, result)

        if workers == 1 or len(todo) <= 1:  # one task: a process would only add its start-up
            _collect_here(config, out, todo, record, interrupt, bar)
        else:
            bar.workers(min(workers, len(todo)))
            _collect_in_workers(config, out, todo, workers, record, interrupt)
    if len(journal.done) < len(config.tasks):  # only a signal stops short; errors raise on their way
        raise CollectInterrupted(interrupt.signum or signal.SIGINT, len(journal.done), len(config.tasks), out)
    write_meta(out, _meta(config, out, journal.done, command, time.time() - started, workers))
    return {task: journal.done[task]["expert_success"] for task in config.tasks}


def _write_task(out: Path, demos: TaskDemos) -> dict[str, Any]:
    """Write one task's .npz; what ``collect.json`` keeps of it (the rest of meta.json comes from the file)."""
    path = write_task_demos(out, demos)
    return {
        "sha256": _sha256(path),
        "expert_success": float(demos.success.mean()),
        "episodes": len(demos.success),
        "state_layout": None if demos.state_layout is None else [list(s) for s in demos.state_layout],
    }


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:  # missing, or unreadable: either way not a kept task
        return None


def _meta(
    config: CollectConfig, out: Path, done: dict[str, dict], command: str, seconds: float, workers: int
) -> dict[str, Any]:
    with np.load(out / f"{config.tasks[0]}.npz") as first:
        state_dim, action_dim = int(first["state"].shape[1]), int(first["action"].shape[1])
    style = EXPERT_STYLES.get(config.style)
    layouts = {task: done[task]["state_layout"] for task in config.tasks}
    return {
        "suite": config.suite,
        "tasks": list(config.tasks),
        "state_dim": state_dim,
        "action_dim": action_dim,
        "episodes_per_task": config.episodes,
        "expert_style": config.style,
        "multimodality": {"style": config.style, "modes": style.n_modes, "doc": (style.__doc__ or "").strip()},
        "expert_success": {task: done[task]["expert_success"] for task in config.tasks},
        # names of the state's slices per task (envs that expose them): lets training pick state keys
        **({"state_layout": layouts} if all(v is not None for v in layouts.values()) else {}),
        "seed": config.seed,
        "first_scene": config.first_scene,
        "env_seed_base": DEMO_SEED_BASE,
        "max_episode_steps": config.max_episode_steps,
        "command": command,
        "seconds": round(seconds, 1),  # of the run that finished the collection
        "workers": workers,
    }


# ------------------------------------------------------------ the directory: collect.json
class _Journal:
    """``collect.json``: the config a directory is collected for, and every finished task (its file's sha256)."""

    def __init__(self, root: Path, config: CollectConfig, done: dict[str, dict]) -> None:
        self.root, self.config, self.done = root, config, done

    @classmethod
    def open(cls, root: Path, config: CollectConfig, overwrite: bool) -> _Journal:
        """Check ``root`` before any work; the journal of a new collection, or of the unfinished one resumed."""
        refuse_link(root)
        check_output_dir(root, overwrite=overwrite, marker="meta.json")
        refuse_link(root / JOURNAL)
        make_dir(root)
        if overwrite:
            _start_over(root, config)
        stored = _read_journal(root)
        if stored is None:
            stray = [f"{task}.npz" for task in config.tasks if (root / f"{task}.npz").exists()]
            if stray:
                raise OutputError(
                    f"{root} holds {', '.join(stray[:3])} but no {JOURNAL} saying which collection "
                    "wrote them; pass --overwrite to collect them again, or pick another --out"
                )
            journal = cls(root, config, {})
            journal.write()
        elif stored["config"] != _config_json(config):
            raise OutputError(
                f"{root} is an unfinished collection of another collect config "
                f"({_differences(stored['config'], _config_json(config))}); rerun its own command "
                "to resume it, or pass --overwrite to start over"
            )
        else:  # kept: what the journal lists, while the file is still the one written
            journal = cls(
                root,
                config,
                {
                    task: result
                    for task, result in stored["done"].items()
                    if task in config.tasks and _sha256(root / f"{task}.npz") == result.get("sha256")
                },
            )
        _sweep(root, config)
        return journal

    def record(self, task: str, result: dict[str, Any]) -> None:
        self.done[task] = result
        self.write()

    def write(self) -> None:
        text = json.dumps(
            {"format": JOURNAL_FORMAT, "config": _config_json(self.config), "done": self.done}, indent=2, sort_keys=True
        )
        write_text(self.root / JOURNAL, text + "\n")


def _config_json(config: CollectConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))  # as collect.json reads back: tuples are lists


def _differences(there: dict[str, Any], here: dict[str, Any]) -> str:
    keys = sorted(set(there) | set(here))
    return "; ".join(f"{k} {there.get(k)!r} there, {here.get(k)!r} here" for k in keys if there.get(k) != here.get(k))


def _read_journal(root: Path) -> dict[str, Any] | None:
    path = root / JOURNAL
    if not path.exists():
        return None
    try:
        stored = json.loads(path.read_text())
        ok = (
            stored.get("format") == JOURNAL_FORMAT
            and isinstance(stored.get("config"), dict)
            and isinstance(stored.get("done"), dict)
            and all(isinstance(r, dict) for r in stored["done"].values())
        )
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        ok = False
    if not ok:
        raise OutputError(f"{path} is not a {JOURNAL_FORMAT} journal; pass --overwrite to start the collection over")
    return stored


def _start_over(root: Path, config: CollectConfig) -> None:
    """--overwrite: forget what is there, meta.json first, so no step of this leaves a dataset that looks complete
    or a task file that a journal vouches for."""
    for name in ("meta.json", *(f"{task}.npz" for task in config.tasks), JOURNAL):
        refuse_link(root / name)
        (root / name).unlink(missing_ok=True)


def _sweep(root: Path, config: CollectConfig) -> None:
    """Remove the temporary files a killed collection of this directory left (``_io``'s ``.NAME.XXXXXXXX.tmp``)."""
    names = {"meta.json", JOURNAL, *(f"{task}.npz" for task in config.tasks)}
    pattern = re.compile(r"\.(.+)\.[0-9a-f]{8}\.tmp")
    for path in root.iterdir():
        match = pattern.fullmatch(path.name)
        if match and match.group(1) in names and not path.is_symlink() and path.is_file():
            path.unlink(missing_ok=True)


# ------------------------------------------------------------ collecting, here or in worker processes
class _Bar:
    """The progress display: a bar per task when collecting here, one for all tasks with workers."""

    def __init__(self, config: CollectConfig, journal: _Journal, enabled: bool) -> None:
        self.config, self.kept = config, len(journal.done)
        self.progress = progress_bar(enabled)
        self.overall: Any = None

    def __enter__(self) -> _Bar:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def episodes(self, task: str) -> Callable[[bool], None]:
        """A callback per finished episode of ``task``, collected here."""
        handle, done = self.progress.add_task(task, total=self.config.episodes, sr=""), {"n": 0, "ok": 0}

        def tick(ok: bool) -> None:
            done["n"] += 1
            done["ok"] += ok
            self.progress.update(handle, advance=1, sr=f"expert success {done['ok']}/{done['n']}")

        return tick

    def task_done(self, task: str, result: dict[str, Any]) -> None:
        if self.overall is None:
            return
        n = result["episodes"]
        ok = round(result["expert_success"] * n)
        self.progress.update(self.overall, advance=1, sr=f"{task}: expert success {ok}/{n}")

    def workers(self, workers: int) -> None:
        self.overall = self.progress.add_task(
            f"{len(self.config.tasks)} tasks, {workers} workers",
            total=len(self.config.tasks),
            completed=self.kept,
            sr="",
        )


def _collect_here(
    config: CollectConfig, out: Path, todo: list[str], record: Callable[[str, dict], None], interrupt: Any, bar: _Bar
) -> None:
    for task in todo:
        try:
            demos = collect_task(config, task, bar.episodes(task), interrupt.is_set)
        except CollectCancelled:
            return
        record(task, _write_task(out, demos))


def _collect_in_workers(
    config: CollectConfig, out: Path, todo: list[str], workers: int, record: Callable[[str, dict], None], interrupt: Any
) -> None:
    """``todo`` in ``workers`` spawned processes, fed over pipes; ``record`` runs here as each task is written."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    waiting = collections.deque(todo)
    slots: list[_Slot] = []
    interrupt.on_hard_stop(lambda: [s.process.kill() for s in slots])
    try:
        while len(slots) < min(workers, len(todo)):
            slots.append(_Slot(ctx, config, out))
        while not interrupt.is_set() and (waiting or any(s.task for s in slots)):
            for slot in slots:
                if slot.task is None and waiting:
                    slot.give(waiting.popleft())
            for task, result in _pump(slots, timeout=0.2):
                record(task, result)
            for slot in slots:
                if slot.conn.closed and slot.task is not None and not interrupt.is_set():
                    slot.process.join(1)
                    raise ChildProcessError(
                        f"the worker collecting {slot.task} died (exit code "
                        f"{slot.process.exitcode}); rerun the command to resume"
                    )
    finally:
        _stop(slots, record)


class _Slot(WorkerSlot):
    """One worker process, its pipe, and the task it is collecting (None: idle)."""

    def __init__(self, ctx: Any, config: CollectConfig, out: Path) -> None:
        super().__init__(ctx, _serve, config, out)
        self.task: str | None = None

    def give(self, task: str) -> None:
        self.task = task
        self.conn.send(("task", task))


def _pump(slots: Sequence[WorkerSlot], timeout: float, errors: bool = True) -> list[tuple[str, dict]]:
    """The tasks the workers finished, waiting up to ``timeout`` for a message; a worker's error is raised here
    (unless not ``errors``: while stopping, a task that fails is just not kept)."""
    from multiprocessing.connection import wait

    by_conn = {s.conn: s for s in slots if not s.conn.closed}
    finished = []
    for conn in wait(list(by_conn), timeout=timeout):
        slot = by_conn[conn]
        try:
            kind, *payload = conn.recv()
        except (EOFError, OSError):
            conn.close()
            continue
        if kind == "done":
            slot.task = None
            finished.append((payload[0], payload[1]))
        elif errors:
            raise _unpickle_error(*payload)
    return finished


def _stop(slots: list[_Slot], record: Callable[[str, dict], None]) -> None:
    """Tell every worker to stop (cancelling its task, if any), keep tasks finished meanwhile, kill what lingers."""
    for slot in slots:
        slot.tell("stop")

    def keep(some: Sequence[WorkerSlot], timeout: float) -> None:
        for task, result in _pump(some, timeout, errors=False):
            record(task, result)

    reap(slots, keep, STOP_GRACE_S)


def _pickle_error(err: BaseException) -> tuple[bytes | None, str]:
    try:
        data: bytes | None = pickle.dumps(err)
        pickle.loads(data)  # some exceptions pickle but cannot be rebuilt
    except Exception:  # noqa: BLE001 - then the text alone goes back
        data = None
    return data, f"{type(err).__name__}: {err}"


def _unpickle_error(data: bytes | None, text: str) -> BaseException:
    """The worker's exception as raised there (an OSError stays one, for the CLI's exit code)."""
    return pickle.loads(data) if data is not None else RuntimeError(f"a collect worker failed: {text}")


# ------------------------------------------------------------ inside a worker process
def _serve(conn: Any, config: CollectConfig, out: Path, parent: int) -> None:
    """A worker's loop. In: ("task", name) | ("stop",). Out: ("done", name, result) | ("error", pickled, text).

    "stop" cancels the task in flight at its next env step; the parent's death ends this process at once.
    """
    stop = threading.Event()
    worker_signals(stop)  # Ctrl-C: the parent decides; SIGTERM to the group: cancel, never stop mid-write
    die_with_parent(parent)
    inbox: queue.Queue = queue.Queue()
    threading.Thread(target=listen, args=(conn, inbox, stop, ("stop",)), daemon=True, name="parent-watch").start()
    while (msg := inbox.get())[0] == "task":
        try:
            demos = collect_task(config, msg[1], should_stop=stop.is_set)
            conn.send(("done", msg[1], _write_task(out, demos)))
        except CollectCancelled:
            return
        except Exception as err:  # noqa: BLE001 - raised again in the parent, through the CLI's error boundary
            conn.send(("error", *_pickle_error(err)))
            return
