"""``calibrate --family grid``: a calibrated K-step time grid per K, on recorded chunks of a bundled policy."""

from __future__ import annotations

from pathlib import Path

import pytest

from probeflow_eval.offline.calibrate import FAMILIES, GRID_STEPS, SeedChunks, optimise_grid, schedule_spec
from probeflow_eval.offline.fidelity import RecordedRun
from probeflow_eval.solvers import make_solver

RUN = Path(__file__).resolve().parents[1] / "reports" / "metaworld_wall" / "runs" / "recorded_seeds10_11"


@pytest.fixture(scope="module")
def chunks() -> SeedChunks:
    replay = RecordedRun.open(RUN).replay([10], None, flag="--fit-seeds")
    return SeedChunks(replay, "euler:n=50")


@pytest.mark.slow
@pytest.mark.parametrize("k", [2, 3, 5])
def test_the_calibrated_grid_is_never_above_the_uniform_grid_at_the_same_k(chunks, k):
    spec = optimise_grid(chunks, k, passes=1, shrink=(0.5, 0.25))
    grid = make_solver(spec)
    assert len(grid.times) == k + 1 and grid.times[0] == 0.0 and grid.times[-1] == 1.0  # K NFE, 0 to 1
    calibrated, uniform = chunks.measure(spec), chunks.measure(f"euler:n={k}")
    assert calibrated.nfe == uniform.nfe == k
    assert calibrated.error_mean <= uniform.error_mean  # uniform is a feasible point of the search
    if k <= 3:  # on this policy the few-step grids gain clearly (3 steps: about a quarter less error)
        assert calibrated.error_mean < 0.9 * uniform.error_mean


def test_the_family_proposes_one_grid_per_step_count_and_starts_from_uniform():
    assert "grid" in FAMILIES.names() and list(GRID_STEPS)[0] == 2
    assert schedule_spec([0, 0.5, 1]) == "schedule:times=0/0.5/1"
    assert (
        make_solver(schedule_spec([i / 4 for i in range(5)])).spec
        == make_solver("schedule:times=0/0.25/0.5/0.75/1").spec
    )
