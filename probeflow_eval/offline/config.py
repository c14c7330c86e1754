"""What ``probeflow-eval fidelity`` and ``calibrate`` replay, as configs: each setting's default once, here or in
the library function it comes from, and the reproducing line written by the config (``run`` has
:class:`~probeflow_eval.run.RunConfig`, ``collect`` :class:`~probeflow_eval.demos.collect.CollectConfig`).

The CLI passes None for "not given"; :meth:`resolve` parses comma lists and fills the defaults.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Any

from probeflow_eval.core._checks import check_number
from probeflow_eval.core._command import command_line
from probeflow_eval.offline.calibrate import calibrate
from probeflow_eval.offline.fidelity import DEFAULT_REFERENCE, DEFAULT_TOLERANCE
from probeflow_eval.solvers._base import MAX_STEPS


def ints(value: str, what: str) -> tuple[int, ...]:
    """``"0,1,2"`` -> ``(0, 1, 2)``; ValueError naming ``what`` (the flag) otherwise."""
    items = [v.strip() for v in value.split(",")]
    try:
        if not value.strip() or not all(items):
            raise ValueError
        return tuple(int(v) for v in items)
    except ValueError:
        raise ValueError(f"{what} must be comma-separated ints, got {value!r}") from None


def _refuse_empty_solver(recorded_under: str | None) -> None:
    """``--recorded-under ''`` is a mistake, not "any solver" (leaving the flag out is)."""
    if recorded_under is not None and not recorded_under.strip():
        raise ValueError("--recorded-under must be a solver spec the run recorded under (leave it out for all), got ''")


def _given(options: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in options.items() if v is not None}


@dataclasses.dataclass(frozen=True)
class FidelityConfig:
    """``probeflow-eval fidelity``: which recorded chunks are replayed under which solvers, against what."""

    run: Path
    solvers: tuple[str, ...] = ()  #: (): the run's own solvers
    reference: str = DEFAULT_REFERENCE
    tolerance: float = DEFAULT_TOLERANCE
    seeds: tuple[int, ...] | None = None  #: None: every seed recorded
    recorded_under: str | None = None  #: None: chunks recorded under any solver
    max_chunks: int | None = None

    def __post_init__(self) -> None:
        check_number(self.tolerance, "--tolerance", 0, open_low=True)
        _refuse_empty_solver(self.recorded_under)

    @classmethod
    def resolve(cls, run: Path, *, solvers: Any = None, seeds: str | None = None, **given: Any) -> FidelityConfig:
        return cls(
            run=run,
            solvers=tuple(solvers or ()),
            seeds=None if seeds is None else ints(seeds, "--seeds"),
            **_given(given),
        )

    def replay(self) -> Any:
        """The offline replay (:func:`probeflow_eval.offline.fidelity.fidelity`), which can take minutes."""
        from probeflow_eval.offline.fidelity import fidelity, labels_for

        specs = list(self.solvers) or list(labels_for(self.run).values())
        return fidelity(
            self.run,
            specs,
            reference=self.reference,
            tolerance=self.tolerance,
            max_chunks=self.max_chunks,
            seeds=None if self.seeds is None else list(self.seeds),
            source_solver=self.recorded_under,
        )

    def command(self, out: Any) -> str:
        """The ``probeflow-eval fidelity`` line that writes this report to ``out``."""
        return command_line(
            "fidelity",
            [
                *(("--solver", s) for s in self.solvers),
                ("--reference", self.reference),
                ("--tolerance", f"{self.tolerance:g}"),
                ("--seeds", None if self.seeds is None else ",".join(map(str, self.seeds))),
                ("--recorded-under", self.recorded_under or None),
                ("--max-chunks", self.max_chunks),
                ("--out", out),
            ],
            positional=[self.run],
        )


def _calibrate_default(name: str) -> Any:
    """A default :func:`~probeflow_eval.offline.calibrate.calibrate` declares: its signature stays the one source."""
    return inspect.signature(calibrate).parameters[name].default


@dataclasses.dataclass(frozen=True)
class CalibrateConfig:
    """``probeflow-eval calibrate``: the schedule family to fit, the rule it must meet, the fit and test seeds."""

    run: Path
    family: str
    tolerance: float | None = None
    nfe_budget: float | None = None
    statistic: str = _calibrate_default("statistic")
    base: str = _calibrate_default("base")
    fit_seeds: tuple[int, ...] | None = None  #: None: all but the last seed
    test_seeds: tuple[int, ...] | None = None  #: None: the others
    reference: str = _calibrate_default("reference")
    recorded_under: str | None = None

    def __post_init__(self) -> None:
        _refuse_empty_solver(self.recorded_under)
        if self.tolerance is not None:
            check_number(self.tolerance, "--tolerance", 0, open_low=True)
        if self.nfe_budget is not None:
            check_number(self.nfe_budget, "--nfe-budget", 1, MAX_STEPS, "NFE per chunk")

    @classmethod
    def resolve(
        cls, run: Path, family: str, *, fit_seeds: str | None = None, test_seeds: str | None = None, **given: Any
    ) -> CalibrateConfig:
        # An empty seed list is "not given", as it always was on the command line.
        return cls(
            run=run,
            family=family,
            fit_seeds=ints(fit_seeds, "--fit-seeds") if fit_seeds else None,
            test_seeds=ints(test_seeds, "--test-seeds") if test_seeds else None,
            **_given(given),
        )

    def calibrate(self) -> Any:
        """The calibration (:func:`probeflow_eval.offline.calibrate.calibrate`)."""
        return calibrate(
            self.run,
            self.family,
            tolerance=self.tolerance,
            nfe_budget=self.nfe_budget,
            statistic=self.statistic,
            base=self.base,
            fit_seeds=None if self.fit_seeds is None else list(self.fit_seeds),
            test_seeds=None if self.test_seeds is None else list(self.test_seeds),
            reference=self.reference,
            source_solver=self.recorded_under,
        )


def default_of(cls: type, name: str) -> Any:
    """The default of ``cls``'s field ``name`` (for the CLI's help)."""
    return {f.name: f.default for f in dataclasses.fields(cls)}[name]
