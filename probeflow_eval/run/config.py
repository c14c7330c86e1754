"""What a run evaluates, resolved and checked once, before anything runs or is written.

:class:`RunConfig` is the one owner of a run's settings: every field carries its command-line flag and help
(the CLI is built from them, and :meth:`RunConfig.command` writes them back), solvers are resolved to
:class:`~probeflow_eval.solvers.Solver` objects keyed by their canonical spec, and tasks, seeds, step limits and
``n_action_steps`` are checked against the suite and the policy. Workers receive the resolved config and never
re-parse anything.
"""

from __future__ import annotations

import dataclasses
import shlex
from collections.abc import Sequence
from typing import Any

from probeflow_eval._checks import is_int
from probeflow_eval.solvers import Solver, make_solver

#: The paper's comparison set (Table I): fixed Euler 50/20/10/3, AB2-10, RK45 and ProbeFlow's defaults.
DEFAULT_SOLVERS = ("euler:n=50", "euler:n=20", "euler:n=10", "euler:n=3", "ab2:n=10", "rk45", "probeflow")
MAX_EPISODES, MAX_SEED = 1000, 99  # scene seeds are seed * 1000 + episode (see run.episode.episode_seed)


def _field(default: Any, flag: str, help: str, **kwargs: Any) -> Any:
    return dataclasses.field(default=default, metadata={"flag": flag, "help": help}, **kwargs)


@dataclasses.dataclass(frozen=True)
class SolverChoice:
    """One ``--solver``: the resolved solver, and the spelling the user gave (what tables show)."""

    label: str
    solver: Solver

    @property
    def spec(self) -> str:
        return self.solver.spec

    @classmethod
    def parse(cls, spec: str) -> SolverChoice:
        return cls(spec.strip(), make_solver(spec))


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A fully checked run: construct it with :meth:`resolve` (raw values) or directly (typed values)."""

    suite: str = _field("metaworld_mt50", "--suite", "env suite")
    tasks: tuple[str, ...] = _field((), "--tasks", "comma-separated tasks or groups, or 'all' (default: the policy's "
                                    "tasks; all of the suite's for a language-conditioned policy)")
    policy: str = _field("", "--policy", "a bundled policy name or a checkpoint directory (default: the first of "
                         "the suite's bundled policies trained on every task asked for)")
    solvers: tuple[SolverChoice, ...] = _field((), "--solver", "solver spec, repeatable (default: the paper's set)")
    episodes: int = _field(10, "--episodes", "episodes per task per seed")
    seeds: tuple[int, ...] = _field((0, 1, 2, 3, 4), "--seeds", "comma-separated evaluation seeds")
    max_steps: int = _field(500, "--max-steps", "env step limit per episode (default: the suite's; MetaWorld 500, LIBERO 220-520)")
    n_action_steps: int | None = _field(None, "--n-action-steps", "actions executed per chunk (default: the policy's)")
    device: str = _field("cpu", "--device", "torch device")
    videos: int = _field(0, "--videos", "GIFs of the first N episodes of the first seed, per task and solver (renders: slow)")
    record_chunks: bool = _field(False, "--record-chunks", "store every chunk's encoder inputs and noise under chunks/, "
                                 "for offline replay (`probeflow-eval fidelity`, `calibrate`)")

    def __post_init__(self) -> None:
        _check_counts(self)
        _check_solvers(self.solvers)
        _check_against_suite_and_policy(self)

    # ------------------------------------------------------------------ build
    @classmethod
    def resolve(cls, *, suite: str = "metaworld_mt50", tasks: str | Sequence[str] | None = None, policy: str | None = None,
                solvers: Sequence[str] = DEFAULT_SOLVERS, episodes: int = 10, seeds: str | Sequence[int] = (0, 1, 2, 3, 4),
                max_steps: int | None = None, n_action_steps: int | None = None, device: str = "cpu",
                videos: int = 0, record_chunks: bool = False) -> RunConfig:
        """Raw values as a user gives them (comma lists, None for "the default") -> a checked config.

        ValueError (or FileNotFoundError for a missing policy) with one line saying what was expected.
        """
        from probeflow_eval.envs import get_suite
        from probeflow_eval.policies import default_policy, describe_policy

        suite_obj = get_suite(suite)  # an unknown suite is named before anything else
        if isinstance(tasks, str):
            tasks = suite_obj.resolve(tasks)
        policy = default_policy(suite, tasks or ()) if policy is None else policy  # the first that knows the tasks
        policy_tasks = describe_policy(policy).tasks
        task_list = tuple(tasks) if tasks else tuple(policy_tasks) or tuple(suite_obj.tasks())  # any-task policy: all
        return cls(suite=suite, tasks=task_list, policy=str(policy), solvers=tuple(SolverChoice.parse(s) for s in solvers),
                   episodes=episodes, seeds=_seeds(seeds), device=device, videos=videos, n_action_steps=n_action_steps,
                   record_chunks=record_chunks,
                   max_steps=suite_obj.default_max_steps() if max_steps is None else max_steps)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunConfig:
        """The config a manifest's ``config`` holds (what ``run --config manifest.json`` reruns)."""
        if not isinstance(data, dict):
            raise ValueError(f"a run config must be a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown run config field(s): {', '.join(unknown)}")
        return cls.resolve(**{k: v for k, v in data.items() if v is not None or k == "n_action_steps"})

    # ------------------------------------------------------------------ views
    def to_json(self) -> dict[str, Any]:
        """JSON of the settings, solvers as the user spelled them (``identity`` is what resuming compares)."""
        data: dict[str, Any] = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data.update(tasks=list(self.tasks), seeds=list(self.seeds), solvers=[c.label for c in self.solvers])
        for name in ("videos", "record_chunks"):
            if not data[name]:
                del data[name]  # absent means off, so run directories made before the option still resume
        return data

    def identity(self) -> dict[str, Any]:
        """What makes two configs the same run: ``to_json`` with canonical solver specs."""
        return canonical_identity(self.to_json())

    @property
    def specs(self) -> tuple[str, ...]:
        return tuple(c.spec for c in self.solvers)

    def to_args(self) -> list[str]:
        """The ``probeflow-eval run`` flags that give this config (defaults spelled out, so nothing drifts)."""
        args: list[str] = []
        for f in dataclasses.fields(self):
            value, flag = getattr(self, f.name), f.metadata["flag"]
            if f.name == "solvers":
                args += [a for c in self.solvers for a in (flag, c.label)]
            elif f.name == "tasks":
                args += [flag, _task_selection(self.suite, self.tasks)]
            elif f.name == "seeds":
                args += [flag, ",".join(map(str, value))]
            elif isinstance(value, bool):
                args += [flag] if value else []
            elif value is not None and not (f.name == "videos" and not value):
                args += [flag, str(value)]
        return args

    def command(self, out: Any) -> str:
        """The ``probeflow-eval run`` command that reproduces this run into ``out``."""
        return " ".join(shlex.quote(a) for a in ["probeflow-eval", "run", *self.to_args(), "--out", str(out)])


def _task_selection(suite: str, tasks: Sequence[str]) -> str:
    """``--tasks`` for ``tasks``: 'all' or a group's name where it is exactly that (in its order), else the list."""
    from probeflow_eval.envs import get_suite

    suite_obj = get_suite(suite)
    for name in ("all", *suite_obj.groups()):
        if tuple(suite_obj.resolve(name)) == tuple(tasks):
            return name
    return ",".join(tasks)


def flag_help(name: str) -> tuple[str, str]:
    """(flag, help) of a RunConfig field, for the CLI."""
    meta = {f.name: f.metadata for f in dataclasses.fields(RunConfig)}[name]
    return meta["flag"], meta["help"]


def canonical_identity(config_json: dict[str, Any]) -> dict[str, Any]:
    """A stored config with its solvers canonical (old manifests hold the user's spelling)."""
    out = dict(config_json)
    out["solvers"] = [canonical_spec(s) for s in config_json.get("solvers", [])]
    return out


def canonical_spec(spec: str) -> str:
    """``make_solver(spec).spec``, or ``spec`` itself for a stored spec this version no longer parses."""
    try:
        return make_solver(spec).spec
    except ValueError:
        return spec


# ------------------------------------------------------------------ checks
def _seeds(seeds: str | Sequence[int]) -> tuple[int, ...]:
    if not isinstance(seeds, str):
        return tuple(seeds)
    items = [s.strip() for s in seeds.split(",")]
    if not seeds.strip() or not all(items):
        raise ValueError(f"--seeds must be a comma-separated list, got {seeds!r}")
    try:
        return tuple(int(s) for s in items)
    except ValueError:
        raise ValueError(f"--seeds must be a comma-separated list of ints, got {seeds!r}") from None


def _check_counts(c: RunConfig) -> None:
    if not is_int(c.episodes) or not 1 <= c.episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 1..{MAX_EPISODES} (per task and seed), got {c.episodes}")
    if not c.seeds:
        raise ValueError("seeds must list at least one seed, e.g. 0,1,2,3,4")
    if len(set(c.seeds)) != len(c.seeds) or any(not is_int(s) or not 0 <= s <= MAX_SEED for s in c.seeds):
        raise ValueError(f"seeds must be distinct ints in 0..{MAX_SEED}, got {list(c.seeds)}")
    if not is_int(c.max_steps) or c.max_steps < 1:
        raise ValueError(f"--max-steps must be an int >= 1, got {c.max_steps!r}")
    if not isinstance(c.record_chunks, bool):
        raise ValueError(f"record_chunks must be true or false, got {c.record_chunks!r}")
    if not is_int(c.videos) or c.videos < 0:
        raise ValueError(f"--videos must be an int >= 0, got {c.videos!r}")
    if not c.tasks:
        raise ValueError("give at least one task (--tasks), or a policy that lists its tasks")


def _check_solvers(solvers: tuple[SolverChoice, ...]) -> None:
    if not solvers:
        raise ValueError("give at least one --solver spec, e.g. euler:n=10")
    seen: dict[str, str] = {}
    for choice in solvers:
        if choice.spec in seen:
            raise ValueError(f"--solver {seen[choice.spec]} and --solver {choice.label} are the same solver "
                             f"({choice.spec}); give each solver once")
        seen[choice.spec] = choice.label


def _check_against_suite_and_policy(c: RunConfig) -> None:
    from probeflow_eval.envs import get_suite
    from probeflow_eval.policies import check_device, describe_policy

    suite = get_suite(c.suite)
    policy = describe_policy(c.policy)
    policy.env_options_for(c.suite)  # a suite whose observations the policy cannot be fed is refused here
    if policy.suite is not None and policy.suite != c.suite:
        raise ValueError(f"policy {c.policy!r} was trained on suite {policy.suite!r}, not {c.suite!r}; "
                         f"pass --suite {policy.suite} or another --policy")
    for task in c.tasks:
        suite.check_task(task)
    check_device(c.device)
    unknown = [t for t in c.tasks if policy.tasks and t not in policy.tasks]
    if unknown:
        raise ValueError(f"policy {c.policy!r} was not trained on {', '.join(unknown)}; it knows: {', '.join(policy.tasks)}")
    if c.n_action_steps is not None and (not is_int(c.n_action_steps) or not 1 <= c.n_action_steps <= policy.horizon):
        raise ValueError(f"--n-action-steps must be an int in 1..{policy.horizon} (the policy's chunk length), "
                         f"got {c.n_action_steps!r}")
