"""recommend's shortlist, on hand-made screens: what it keeps per family, and that ProbeFlow is always judged."""

from __future__ import annotations

from probeflow_eval.recommend.screen import shortlist


def point(spec: str, nfe: float, error: float) -> dict:
    return {"spec": spec, "nfe": nfe, "error_mean": error, "error_p95": 2 * error}


def screened(probeflow: list[dict], **families: list[dict]) -> dict:
    euler = [point(f"euler:n={n}", n, 0.1 / n) for n in range(1, 51)]
    return {"euler_fit": euler, "euler_test": euler, "families": {"probeflow": probeflow, **families}}


PROBEFLOW = [point("probeflow:epsilon=0.01", 3.0, 0.04), point("probeflow:epsilon=0.001", 4.5, 0.012)]


def test_a_family_setting_that_meets_e_stars_error_for_fewer_nfe_is_kept():
    picks = shortlist(screened(PROBEFLOW, ab2=[point("ab2:n=6", 6.0, 0.009), point("ab2:n=3", 3.0, 0.05)]), 10, None, 4)
    # E* = Euler-10 (error 0.01): ab2:n=6 meets it for fewer NFE; ProbeFlow's best (0.012) never does
    assert [p.fit.spec for p in picks][0] == "ab2:n=6"


def test_probeflow_is_judged_closed_loop_at_its_most_accurate_epsilon_when_none_meets_e_stars_error():
    others = {
        f: [point(f"{f}:n={k}", k, 0.009 - k * 1e-4)] for f, k in zip(("ab2", "unipc", "dpmpp2m", "heun"), range(5, 9))
    }
    picks = shortlist(screened(PROBEFLOW, **others), 10, None, 4)
    assert len(picks) == 5  # the four cheapest, and ProbeFlow beyond the limit
    assert picks[-1].family == "probeflow" and picks[-1].fit.spec == "probeflow:epsilon=0.001"
    assert "none meets Euler-10's offline error" in picks[-1].why


def test_probeflow_at_its_cheapest_epsilon_meeting_e_stars_error():
    meets = [*PROBEFLOW, point("probeflow:epsilon=0.0005", 5.0, 0.0099), point("probeflow:epsilon=0.0001", 7.0, 0.005)]
    picks = shortlist(screened(meets), 10, None, 4)
    # the cheapest meeting E*'s error, and the most accurate within E*'s NFE; no third "for comparison"
    assert [p.fit.spec for p in picks] == ["probeflow:epsilon=0.0005", "probeflow:epsilon=0.0001"]


def test_under_an_nfe_budget_each_family_gives_its_most_accurate_setting_within_it_and_nothing_is_added():
    picks = shortlist(screened(PROBEFLOW, ab2=[point("ab2:n=4", 4.0, 0.02), point("ab2:n=6", 6.0, 0.01)]), 10, 4.0, 4)
    assert sorted(p.fit.spec for p in picks) == ["ab2:n=4", "probeflow:epsilon=0.01"]


def test_probeflow_as_published_and_as_released_are_both_judged():
    released = [point("probeflow:epsilon=0.001,n_max=20", 6.5, 0.011)]
    picks = shortlist({**screened(PROBEFLOW), "families": {"probeflow": PROBEFLOW,
                       "probeflow (probeflow:n_max=20)": released}}, 10, None, 4)  # fmt: skip
    assert [p.fit.spec for p in picks] == ["probeflow:epsilon=0.001", "probeflow:epsilon=0.001,n_max=20"]
