"""``recommend``'s stages, each resumable from its output directory:

====================  ==========================================================================================
``timing/``           one episode under the reference, recording chunks: the estimate printed before the work
``record/``           the reference on the calibration seeds, ``--record-chunks`` (a normal run directory)
``screen.json``       the offline screen of every family on those chunks (:mod:`~probeflow_eval.recommend.screen`)
``confirm/reference`` the reference on the confirmation seeds
``confirm/euler_K`` the fixed Euler rungs the closed-loop search for E* tried (one run directory each)
``shortlist.json``    the settings the screen keeps at E*'s offline error (or within the budget)
``confirm/screened``  those settings on the confirmation seeds' episodes
``decision.json``     the decision (:func:`~probeflow_eval.recommend.decide.decide`), and ``report.md``
====================  ==========================================================================================

Every closed-loop stage is a run directory written by :func:`probeflow_eval.run.evaluate`, so Ctrl-C keeps what
finished and rerunning the same command picks up where it stopped; the JSON stages are written atomically once
complete. ``stages.json`` adds up each stage's wall time over every command that worked on it.

A resume trusts nothing it finds: every stage directory, finished or not, is checked as ``run`` checks one it
resumes (:func:`probeflow_eval.run.rundir.check_run`: the same config and protocol, and the checkpoint of its
pin unchanged and the one ``--policy`` names), read only when finished; every JSON stage is read against its
schema before any work (:func:`~probeflow_eval.recommend.evidence.read_stage`: a damaged one is named, with
what to do); and ``--out`` must be new, empty or a recommend directory.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import probeflow_eval.recommend.screen as screening
from probeflow_eval.core._io import OutputError, check_dir, check_output_dir, make_dir, refuse_link
from probeflow_eval.core._json import dumps, write_atomic
from probeflow_eval.recommend.config import RecommendConfig
from probeflow_eval.recommend.decide import Decision, decide, ladder_search
from probeflow_eval.recommend.evidence import (
    DECISION,
    REQUEST,
    SCREEN,
    SHORTLIST,
    STAGE_FILES,
    STAGES,
    TIMING_SUMMARY,
    evidence,
    read_stage,
)
from probeflow_eval.recommend.report import decision_to_json, write_report

Say = Callable[[str], None]


class StageInterrupted(Exception):
    """Ctrl-C or SIGTERM stopped an offline stage; nothing partial was written, rerunning resumes."""

    def __init__(self, signum: int, stage: str) -> None:
        import signal

        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name} during the {stage} stage")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class Recommendation:
    """One output directory: the request, each stage's results, and the decision."""

    def __init__(
        self, config: RecommendConfig, out: Path, *, workers: int = 1, progress: bool = True, say: Say = print
    ) -> None:
        self.config, self.out, self.workers, self.progress, self.say = config, Path(out), workers, progress, say
        self._pin: dict[str, Any] | None = None

    # ------------------------------------------------------------------ the request
    def open(self) -> None:
        """Make ``out`` and store the request; a directory holding another request, another kind of output or a
        damaged stage file is refused (nothing is written then)."""
        check_output_dir(self.out)
        refuse_other_kinds(self.out)
        path = refuse_link(self.out / REQUEST)
        request = {"version": 1, "config": self.config.to_json()}
        stored = read_stage(self.out, REQUEST)
        for name in STAGE_FILES:  # every JSON stage is read before any work, so damage never costs a stage's work
            read_stage(self.out, name)
        make_dir(self.out)
        if stored is not None:
            if stored["config"] != request["config"]:
                keys = request["config"].keys() | stored["config"].keys()  # a setting absent from one: its default
                changed = sorted(k for k in keys if stored["config"].get(k) != request["config"].get(k))
                raise ValueError(
                    f"{self.out} holds a recommendation with other settings ({', '.join(changed)} differ); "
                    f"resume it with its own command ({REQUEST}), or use another --out"
                )
        else:
            write_atomic(path, dumps(request, indent=2) + "\n")

    def _timed(self, stage: str, fn: Callable[[], Any]) -> Any:
        started = time.perf_counter()
        try:
            return fn()
        finally:
            times = read_stage(self.out, STAGES) or {}
            times[stage] = times.get(stage, 0.0) + time.perf_counter() - started
            write_atomic(self.out / STAGES, dumps(times, indent=2) + "\n")

    # ------------------------------------------------------------------ closed loop
    def closed_loop(
        self, name: str, solvers: list[str], seeds: tuple[int, ...], stage: str = "", **overrides: Any
    ) -> list[Any]:
        """Run (or read back) one closed-loop run directory; its summaries. ``stage``: where its wall time adds up
        in stages.json (default: ``name``)."""
        from probeflow_eval.results.aggregate import summarize
        from probeflow_eval.run import evaluate, read_run
        from probeflow_eval.run.rundir import MANIFEST, check_run
        from probeflow_eval.run.runner import work_remains

        run_config = self.config.run_config(solvers, seeds, **overrides)
        out = self.out / name
        check_dir(out, root=self.out)  # confirm/ or confirm/screened a link: refused, nothing written into it
        if (out / MANIFEST).exists():  # finished or not, a stage is the run it claims to be, on this checkpoint
            check_run(out, run_config, self.pin)
        if not work_remains(run_config, out):
            records = read_run(out)[1]
            return summarize(records, order=run_config.specs)
        episodes = len(run_config.tasks) * len(seeds) * run_config.episodes * len(solvers)
        self.say(
            f"[{name}] {', '.join(c.label for c in run_config.solvers)} on seeds {_seeds(seeds)}: {episodes} episodes"
        )
        return self._timed(
            stage or name, lambda: evaluate(run_config, out, workers=self.workers, progress=self.progress)
        )

    def timing(self) -> dict[str, float]:
        """One episode per task (up to three tasks, spread over the list) under the reference, recording chunks:
        seconds per episode of env and of policy per NFE, and the start-up a stage pays (workers, envs)."""
        import numpy as np

        from probeflow_eval.run import read_run

        c = self.config
        tasks = tuple(
            dict.fromkeys(c.tasks[i] for i in np.linspace(0, len(c.tasks) - 1, min(3, len(c.tasks))).astype(int))
        )
        self.closed_loop("timing", [c.reference], c.calibration_seeds[:1], tasks=tasks, episodes=1, record_chunks=True)
        records = read_run(self.out / "timing")[1]
        mean = {k: float(np.mean([getattr(r, k) for r in records])) for k in ("wall_s", "chunks", "nfe")}
        ms = {k: float(np.mean([getattr(r, k) for r in records])) for k in ("encoder_ms", "solver_ms", "total_ms")}
        summary = (read_stage(self.out, TIMING_SUMMARY) or {}).get("throughput") or {}
        startup = max((summary.get("wall_s") or 0.0) - sum(r.wall_s for r in records), 0.0)
        policy_s = mean["chunks"] * ms["total_ms"] / 1e3
        return {
            "episode_s": mean["wall_s"],
            "env_s": max(mean["wall_s"] - policy_s, 0.0),
            "encoder_s": mean["chunks"] * ms["encoder_ms"] / 1e3,
            "per_nfe_s": mean["chunks"] * ms["solver_ms"] / 1e3 / max(mean["nfe"], 1e-9),
            "startup_s": startup,
            "reference_nfe": mean["nfe"],
            "encoder_ms": ms["encoder_ms"],
            "solver_ms_per_nfe": ms["solver_ms"] / max(mean["nfe"], 1e-9),
        }

    def estimate(self, t: dict[str, float]) -> list[tuple[str, int, float]]:
        """(stage, episodes, seconds) ahead, from the timing episode; the ladder and shortlist are guesses."""
        c = self.config
        per_seed = len(c.tasks) * c.episodes

        def seconds(episodes: int, nfe: float, record: bool = False) -> float:
            one = t["episode_s"] if record else t["env_s"] + t["encoder_s"] + nfe * t["per_nfe_s"]
            return t["startup_s"] + episodes * one / self.workers

        confirm = per_seed * len(c.confirm_seeds)
        return [
            (
                "record (reference, calibration seeds)",
                per_seed * len(c.calibration_seeds),
                seconds(per_seed * len(c.calibration_seeds), t["reference_nfe"], record=True),
            ),
            ("screen (offline, no episodes: a few minutes)", 0, 0.0),
            ("confirm: reference", confirm, seconds(confirm, t["reference_nfe"])),
            ("confirm: Euler search (about 4 rungs)", 4 * confirm, 4 * seconds(confirm, 4)),
            (
                f"confirm: shortlist (up to {c.max_candidates})",
                c.max_candidates * confirm,
                c.max_candidates * seconds(confirm, 5),
            ),
        ]

    # ------------------------------------------------------------------ the stages
    def run(self) -> Decision:
        c = self.config
        self.open()
        self.say(
            f"recommend: {c.policy} on {c.suite}, {c.label()}; objective: {c.objective.describe()}; "
            f"reference {c.reference}"
        )
        self.say(f"resume with: {c.command(self.out, self.workers)}")
        timing = self.timing()
        rows = self.estimate(timing)
        self.say(
            "estimate ("
            + f"{self.workers} worker(s)): "
            + "; ".join(f"{name} {n} episodes ~{_minutes(s)}" if n else name for name, n, s in rows)
            + f"; about {_minutes(sum(s for _, _, s in rows))} of closed loop in all"
        )
        self.closed_loop("record", [c.reference], c.calibration_seeds, record_chunks=True)
        screened = self.screen()
        reference = self.closed_loop("confirm/reference", [c.reference], c.confirm_seeds, "confirm: reference")[0]
        best = self.search(reference)
        self.say(
            f"[search] the cheapest fixed Euler reaching {c.reference} is euler:n={best}"
            if best
            else f"[search] no fixed Euler below {c.reference} reaches it"
        )
        picks = self.shortlist(screened, best, timing)
        if picks:
            self.closed_loop("confirm/screened", [p.fit.spec for p in picks], c.confirm_seeds, "confirm: shortlist")
        if c.objective.name != "match":
            self.budget_euler(timing)
        return self.decide()

    def screen(self) -> dict[str, Any]:
        path = self.out / SCREEN
        stored = read_stage(self.out, SCREEN)
        if stored is not None:
            return dict(stored)
        c = self.config
        fit, test = list(c.calibration_seeds[:1]), list(c.calibration_seeds[1:] or c.calibration_seeds[:1])
        self.say(f"[screen] replaying the chunks of seeds {_seeds(fit)} under every family, offline")
        from probeflow_eval.run.interrupt import Interrupt

        with Interrupt() as interrupt:

            def check() -> None:
                if interrupt.signum is not None:
                    raise StageInterrupted(interrupt.signum, "screen")

            def run() -> dict[str, Any]:
                result = screening.screen(self.out / "record", fit, test, check, self.progress)
                write_atomic(path, dumps(result, indent=2) + "\n")  # before _timed reads stages.json
                return result

            return dict(self._timed("screen", run))

    def search(self, reference: Any) -> int:
        """E*'s step count: the ladder search, one closed-loop run directory per rung tried."""
        from probeflow_eval.recommend.decide import reaches
        from probeflow_eval.results.aggregate import euler_steps

        top = euler_steps(self.config.reference) or 51

        def reaches_at(n: int) -> bool:
            rung = self.closed_loop(
                f"confirm/euler_{n}", [f"euler:n={n}"], self.config.confirm_seeds, "confirm: search"
            )[0]
            ok = reaches(rung, reference)
            self.say(
                f"[search] euler:n={n}: {100 * rung.success_mean:.1f}% {'reaches' if ok else 'is below'} "
                f"{100 * reference.success_ci95[0]:.1f}%"
            )
            return ok

        found = ladder_search(reaches_at, top)
        return found if found < top or euler_steps(self.config.reference) else 0

    def nfe_budget(self, timing: dict[str, float]) -> float | None:
        """The objective's budget in NFE per chunk (an ms budget through the timing episode's ms per NFE)."""
        objective = self.config.objective
        if objective.name == "nfe":
            return objective.budget
        if objective.name == "ms":
            return max((objective.budget - timing["encoder_ms"]) / timing["solver_ms_per_nfe"], 0.0)
        return None

    def shortlist(self, screened: dict[str, Any], best: int, timing: dict[str, float]) -> list[screening.Pick]:
        path = self.out / SHORTLIST
        stored = read_stage(self.out, SHORTLIST)
        if stored is not None:
            return [screening.pick_from_json(p) for p in stored["picks"]]
        c = self.config
        budget = self.nfe_budget(timing)
        picks = screening.shortlist(screened, best or 50, budget, c.max_candidates)
        picks = screening.remeasure(self.out / "record", screened["test_seeds"], picks)
        for p in picks:
            self.say(f"[shortlist] {p.fit.spec}: {p.why} ({p.fit.nfe:.2f} NFE, error {p.fit.error_mean:.4g})")
        if not picks:
            self.say("[shortlist] no screened setting beats fixed Euler offline; the closed loop confirms none")
        write_atomic(
            path,
            dumps(
                {"euler_steps": best, "nfe_budget": budget, "picks": [screening.pick_to_json(p) for p in picks]},
                indent=2,
            )
            + "\n",
        )
        return picks

    def budget_euler(self, timing: dict[str, float]) -> None:
        """With a budget: the fixed Euler with the most steps within it, unless the search ran it."""
        from probeflow_eval.results.aggregate import euler_steps

        budget = self.nfe_budget(timing)
        n = int(budget) if budget is not None else 0
        if 1 <= n < (euler_steps(self.config.reference) or 51):  # a rung the search ran is read back, not rerun
            self.closed_loop(f"confirm/euler_{n}", [f"euler:n={n}"], self.config.confirm_seeds, "confirm: budget")

    def decide(self) -> Decision:
        records, summaries, roles = self.evidence()
        decision = decide(self.config.objective, summaries, records, self.config.reference, roles)
        write_atomic(self.out / DECISION, dumps(decision_to_json(decision), indent=2) + "\n")
        write_report(self.out)
        return decision

    def evidence(self) -> tuple[list[Any], list[Any], dict[str, str]]:
        return evidence(self.out)

    @property
    def pin(self) -> dict[str, Any]:
        """The checkpoint ``--policy`` names now (hashed once per command), which every stage must hold."""
        if self._pin is None:
            from probeflow_eval.policies import pin_policy

            self._pin = pin_policy(self.config.policy)
        return self._pin


def refuse_other_kinds(out: Path) -> None:
    """OutputError unless ``out`` is new, empty or a recommend directory: never write stages among the files of a
    run directory or anything else (names starting with "." are not counted: editors' and our own temp files)."""
    from probeflow_eval.run.rundir import MEMBERS

    if not out.is_dir():
        return
    members = [name for name in MEMBERS if (out / name).exists() or (out / name).is_symlink()]
    if members:
        raise OutputError(
            f"{out} is a run directory (it holds {', '.join(members)}); recommend writes its stages into a "
            "directory of its own: pass another --out"
        )
    held = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir() if not p.name.startswith("."))
    if held and REQUEST not in held:
        shown = ", ".join(held[:5]) + (f" and {len(held) - 5} more" if len(held) > 5 else "")
        raise OutputError(
            f"{out} is not empty and is not a recommend output directory (no {REQUEST}; it holds {shown}): "
            "pass a new or empty --out"
        )


def _seeds(seeds: tuple[int, ...]) -> str:
    return ",".join(map(str, seeds))


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"
