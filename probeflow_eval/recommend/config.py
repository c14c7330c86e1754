"""What a ``recommend`` is, resolved and checked once: the policy, the tasks, the objective, the seeds of each
stage, and the :class:`~probeflow_eval.run.RunConfig` of every closed-loop stage built from it."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from probeflow_eval.core._command import command_line
from probeflow_eval.recommend.decide import Objective
from probeflow_eval.solvers import make_solver

DEFAULT_REFERENCE = "euler:n=50"
#: Calibration seeds (chunks for the offline screen) and confirmation seeds (the closed loop): never the same.
CALIBRATION_SEEDS, CONFIRM_SEEDS = (10, 11), (0, 1, 2)
#: shortlisted settings confirmed closed loop, at most (``--max-candidates``)
MAX_CANDIDATES = 4
#: ``--quick``: a smoke answer in minutes (these replace the defaults; flags given still win).
QUICK = {"tasks": 2, "episodes": 3, "calibration_seeds": (10,), "confirm_seeds": (0,)}


@dataclasses.dataclass(frozen=True)
class RecommendConfig:
    """Construct with :meth:`resolve` (raw CLI values); ``run`` is the resolved base run (policy, tasks, budget)."""

    policy: str
    suite: str
    tasks: tuple[str, ...]
    objective: Objective
    reference: str
    calibration_seeds: tuple[int, ...]
    confirm_seeds: tuple[int, ...]
    episodes: int
    max_steps: int
    protocol: str
    max_candidates: int = MAX_CANDIDATES
    quick: bool = False
    #: the real-time loop of every closed-loop confirmation (``--latency``/``--execution``/``--control-hz``, their
    #: RunConfig defaults: the synchronous loop); absent from requests made before them, which then resume as sync
    latency: str = "none"
    execution: str = "sync"
    control_hz: float | None = None

    @classmethod
    def resolve(
        cls,
        *,
        policy: str | None = None,
        suite: str | None = None,
        tasks: str | Sequence[str] | None = None,
        match: str | None = None,
        reference: str | None = None,
        nfe_budget: float | None = None,
        ms_budget: float | None = None,
        calibration_seeds: str | Sequence[int] | None = None,
        confirm_seeds: str | Sequence[int] | None = None,
        episodes: int | None = None,
        max_steps: int | None = None,
        protocol: str | None = None,
        max_candidates: int | None = None,
        quick: bool = False,
        latency: str | None = None,
        execution: str | None = None,
        control_hz: float | None = None,
    ) -> RecommendConfig:
        """Raw values -> a checked config; ValueError with one line saying what was expected."""
        from probeflow_eval.policies import describe_policy
        from probeflow_eval.run import RunConfig

        objective, reference = _objective(match, nfe_budget, ms_budget, reference)
        quick_defaults = QUICK if quick else {}
        base = RunConfig.resolve(
            suite=suite,
            tasks=tasks,
            policy=policy,
            solvers=["euler:n=1"],
            episodes=quick_defaults.get("episodes") if episodes is None else episodes,  # 0 is refused, not quick
            seeds="0",
            max_steps=max_steps,
            protocol=protocol,
            latency=latency,
            execution=execution,
            control_hz=control_hz,
        )
        if quick and tasks is None:
            base = dataclasses.replace(base, tasks=base.tasks[: QUICK["tasks"]])
        if not reference:
            reference = describe_policy(base.policy).native_solver or DEFAULT_REFERENCE
        calibration = _seeds(
            calibration_seeds, quick_defaults.get("calibration_seeds", CALIBRATION_SEEDS), "--calibration-seeds"
        )
        confirm = _seeds(confirm_seeds, quick_defaults.get("confirm_seeds", CONFIRM_SEEDS), "--confirm-seeds")
        if set(calibration) & set(confirm):
            raise ValueError(
                f"--calibration-seeds {','.join(map(str, calibration))} and --confirm-seeds "
                f"{','.join(map(str, confirm))} overlap: the closed loop must run on seeds the screen did not see"
            )
        limit = MAX_CANDIDATES if max_candidates is None else max_candidates
        if not 0 <= limit <= 16:
            raise ValueError(f"--max-candidates must be in 0..16, got {limit}")
        return cls(
            base.policy,
            base.suite,
            base.tasks,
            objective,
            make_solver(reference).spec,
            calibration,
            confirm,
            base.episodes,
            base.max_steps,
            base.protocol,
            limit,
            quick,
            base.latency,
            base.execution,
            base.control_hz,
        )

    def run_config(self, solvers: Sequence[str], seeds: Sequence[int], **overrides: Any) -> Any:
        """The RunConfig of one closed-loop stage: under the request's real-time loop, so the reference, E* and
        every candidate are measured under the same delay. A stage that records chunks for the offline screen
        (``record_chunks``) runs synchronously: the screen replays those chunks offline, where nothing is delayed,
        and under ``rtc`` a recorded chunk would carry guidance the replay does not apply."""
        from probeflow_eval.run import RunConfig

        settings = dict(
            suite=self.suite,
            tasks=self.tasks,
            policy=self.policy,
            solvers=list(solvers),
            episodes=self.episodes,
            seeds=list(seeds),
            max_steps=self.max_steps,
            protocol=self.protocol,
        )
        if not overrides.get("record_chunks"):
            settings.update(latency=self.latency, execution=self.execution, control_hz=self.control_hz)
        settings.update(overrides)
        return RunConfig.resolve(**settings)

    @property
    def realtime(self) -> bool:
        return self.latency != "none"

    def realtime_text(self) -> str:
        """The confirmation's real-time loop in words (empty for the synchronous loop)."""
        if not self.realtime:
            return ""
        rate = f" at --control-hz {self.control_hz:g}" if self.control_hz is not None else ""
        return f"--latency {self.latency} --execution {self.execution}{rate}"

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data.update(
            tasks=list(self.tasks),
            calibration_seeds=list(self.calibration_seeds),
            confirm_seeds=list(self.confirm_seeds),
            objective=dataclasses.asdict(self.objective),
        )
        for name, default in (("latency", "none"), ("execution", "sync"), ("control_hz", None)):
            if data[name] == default:
                del data[name]  # absent means synchronous, so requests made before real-time runs still resume
        return data

    def flags(self) -> list[tuple[str, Any]]:
        if self.objective.name == "match":
            objective = [("--match", self.reference)]
        else:
            objective = [
                (f"--{self.objective.name}-budget", f"{self.objective.budget:g}"),
                ("--reference", self.reference),
            ]
        return [
            ("--policy", self.policy),
            ("--suite", self.suite),
            ("--tasks", ",".join(self.tasks)),
            *objective,
            ("--calibration-seeds", ",".join(map(str, self.calibration_seeds))),
            ("--confirm-seeds", ",".join(map(str, self.confirm_seeds))),
            ("--episodes", self.episodes),
            ("--max-steps", self.max_steps),
            ("--protocol", self.protocol),
            ("--max-candidates", self.max_candidates),
            ("--quick", self.quick),
            ("--latency", self.latency if self.realtime else None),
            ("--execution", self.execution if self.execution != "sync" else None),
            ("--control-hz", self.control_hz),
        ]

    def command(self, out: Any, workers: int = 1) -> str:
        """The ``probeflow-eval recommend`` line that makes (or resumes) this recommendation into ``out``."""
        return command_line(
            "recommend", [*self.flags(), ("--workers", workers if workers > 1 else None), ("--out", out)]
        )

    def label(self) -> str:
        what = f"{len(self.tasks)} task(s) x {self.episodes} episode(s) x {len(self.confirm_seeds)} seed(s)"
        what += f", real time: {self.realtime_text()}" if self.realtime else ""
        return f"QUICK smoke answer ({what}), not evidence" if self.quick else what


def _objective(
    match: str | None, nfe_budget: float | None, ms_budget: float | None, reference: str | None
) -> tuple[Objective, str]:
    """(objective, reference spec or "" for the policy's own) from the three exclusive flags.

    ``--match REF`` names the reference; with a budget, ``--reference`` may (default: the policy's own solver,
    else euler:n=50)."""
    from probeflow_eval.core._checks import check_number
    from probeflow_eval.solvers._base import MAX_STEPS

    max_ms = 60_000.0  # a minute per chunk: past any controller's deadline
    if match is not None and not match.strip():
        raise ValueError("--match must be a solver spec, e.g. euler:n=50 (leave it out for the policy's own), got ''")
    if match is not None and reference is not None:
        raise ValueError("--match REF names the reference; leave --reference out beside it")
    if reference is not None:
        make_solver(reference)
    given = [
        name
        for name, v in (("--match", match), ("--nfe-budget", nfe_budget), ("--ms-budget", ms_budget))
        if v is not None
    ]
    if len(given) > 1:
        raise ValueError(f"give one of --match REF, --nfe-budget B and --ms-budget M, got {' and '.join(given)}")
    if nfe_budget is not None:
        budget = check_number(nfe_budget, "--nfe-budget", 1, MAX_STEPS, "NFE per chunk")
        return Objective("nfe", budget), reference or ""
    if ms_budget is not None:
        budget = check_number(ms_budget, "--ms-budget", 0, max_ms, "ms per chunk", open_low=True)
        return Objective("ms", budget), reference or ""
    if match is not None:
        make_solver(match)  # a bad spec is named here
        return Objective("match"), match.strip()
    return Objective("match"), reference or ""


def _seeds(value: str | Sequence[int] | None, default: Sequence[int], flag: str) -> tuple[int, ...]:
    from probeflow_eval.offline.config import ints
    from probeflow_eval.offline.fidelity import unique_seeds
    from probeflow_eval.run.config import MAX_SEED

    seeds = default if value is None else ints(value, flag) if isinstance(value, str) else tuple(value)
    unique_seeds(seeds, flag)
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if not seeds or bad:
        raise ValueError(f"{flag} must be seeds in 0..{MAX_SEED}, got {','.join(map(str, seeds)) or 'none'}")
    return tuple(seeds)
