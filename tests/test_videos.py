"""``run --videos N|all|failures`` and ``--video-format``: which episodes are filmed, the MP4 (H.264) each one
gets, its name, and what a bad value, a missing encoder or a failing one does.

Runs on the ``slots`` suite (numpy, no simulator) with the tiny policy of ``conftest.slots_policy``."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app

av = pytest.importorskip("av")
TASK = "two-slots"


def run(policy, out, *extra):
    args = ["run", "--suite", "slots", "--policy", str(policy), "--solver", "euler:n=2", "--solver", "euler:n=1",
            "--episodes", "4", "--seeds", "0,1", "--out", str(out), *extra]  # fmt: skip
    return CliRunner().invoke(app, args)


def records(out):
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def decoded(path):
    with av.open(str(path)) as clip:
        assert clip.streams.video[0].codec_context.name == "h264"
        return [f.to_ndarray(format="rgb24") for f in clip.decode(video=0)]


@pytest.fixture(scope="module")
def filmed(slots_policy, tmp_path_factory):
    """One run with every episode filmed (16 episodes: 2 solvers x 2 seeds x 4)."""
    out = tmp_path_factory.mktemp("all") / "run"
    res = run(slots_policy, out, "--videos", "all")
    assert res.exit_code == 0, res.output
    return out


def test_every_episode_gets_an_mp4_that_decodes_to_its_frames_named_by_its_outcome(filmed):
    recs = records(filmed)
    assert len(recs) == 16 and {r["success"] for r in recs} == {True, False}  # both outcomes, so names differ
    for r in recs:
        outcome = "success" if r["success"] else "failure"
        name = (
            f"{TASK}_seed{r['seed']}_ep{r['episode']}_{r['solver'].replace(':', '-').replace('=', '-')}_{outcome}.mp4"
        )
        assert r["video"] == f"videos/{name}"
        frames = decoded(filmed / r["video"])
        assert len(frames) == r["env_steps"] + 1  # the reset frame, then one per step
        assert frames[0].shape == (128, 128, 3)  # the slots camera at its image size
    assert sorted(p.name for p in (filmed / "videos").iterdir()) == sorted(r["video"][7:] for r in recs)


def test_a_frame_survives_the_encoding(filmed):
    """The first frame is the episode's reset scene as the env renders it, up to H.264's loss."""
    from probeflow_eval.envs import make_env
    from probeflow_eval.run.episode import episode_seed

    r = next(r for r in records(filmed) if (r["seed"], r["episode"]) == (1, 2))
    env = make_env("slots", TASK, render_mode="rgb_array")
    env.reset(seed=episode_seed(1, 2))
    expected, other = env.render().astype(int), decoded(filmed / r["video"])[-1].astype(int)
    first = decoded(filmed / r["video"])[0].astype(int)
    assert np.abs(first - expected).mean() < 2 < np.abs(other - expected).sum() / 1e3  # close; the last frame moved


def test_failures_films_only_the_failed_episodes(slots_policy, filmed, tmp_path):
    res = run(slots_policy, tmp_path / "run", "--videos", "failures")
    assert res.exit_code == 0, res.output
    recs = records(tmp_path / "run")
    assert all(("video" in r) is (not r["success"]) for r in recs)
    failed = sorted(r["video"] for r in records(filmed) if not r["success"])
    assert sorted(r["video"] for r in recs if "video" in r) == failed and failed
    assert len(list((tmp_path / "run" / "videos").iterdir())) == len(failed)
    assert "videos:" in res.output  # the progress line counts them


def test_a_count_films_the_first_episodes_of_the_first_seed_and_gif_stays_available(slots_policy, tmp_path):
    from PIL import Image

    res = run(slots_policy, tmp_path / "run", "--videos", "2", "--video-format", "gif")
    assert res.exit_code == 0, res.output
    filmed = [r for r in records(tmp_path / "run") if "video" in r]
    assert sorted((r["seed"], r["episode"]) for r in filmed) == [(0, 0), (0, 0), (0, 1), (0, 1)]  # 2 solvers each
    for r in filmed:
        assert r["video"].endswith(".gif")
        with Image.open(tmp_path / "run" / r["video"]) as gif:  # Pillow merges repeated frames, adding up their time
            shown = 0
            for i in range(gif.n_frames):
                gif.seek(i)
                shown += gif.info["duration"]
            assert shown == 50 * (r["env_steps"] + 1)  # every frame, at slots' 20 frames per second
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["config"]["videos"] == 2 and manifest["config"]["video_format"] == "gif"
    assert "--videos 2 --video-format gif" in manifest["command"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--videos", "-1"], "--videos must be a count in 0..1000"),
        (["--videos", "sometimes"], "'all' or 'failures', got 'sometimes'"),
        (["--videos", "all", "--video-format", "webm"], "unknown video format 'webm'"),
    ],
)
def test_a_bad_videos_value_is_one_line_exit_2_and_nothing_written(slots_policy, tmp_path, extra, message):
    res = run(slots_policy, tmp_path / "run", *extra)
    assert res.exit_code == 2, res.output
    assert message in res.stderr and res.stderr.strip().count("\n") == 0
    assert not (tmp_path / "run").exists()


def test_a_missing_encoder_is_refused_before_anything_is_written(slots_policy, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)  # import av now fails, as where the video extra is not installed
    res = run(slots_policy, tmp_path / "run", "--videos", "all")
    assert res.exit_code == 2, res.output
    assert "pip install 'probeflow-eval[video]'" in res.stderr and res.stderr.strip().count("\n") == 0
    assert not (tmp_path / "run").exists()


def test_an_encoder_that_fails_mid_run_makes_that_episode_an_error_and_the_run_goes_on(
    slots_policy, tmp_path, monkeypatch
):
    from probeflow_eval.run import video

    add, calls = video._Mp4.add, []

    def flaky(self, frame):
        calls.append(1)
        if len(calls) == 30:  # in the first episode, after the preflight's two frames
            raise av.error.ValueError(22, "encoder gave up")
        add(self, frame)

    monkeypatch.setattr(video._Mp4, "add", flaky)
    res = run(slots_policy, tmp_path / "run", "--videos", "all")
    assert res.exit_code == 1  # the run finished, one episode is an error (in no rate, rerun on resume)
    recs = records(tmp_path / "run")
    errors = [r for r in recs if r["error"]]
    assert (
        len(recs) == 16 and len(errors) == 1 and "writing its files: VideoError: encoding the mp4" in errors[0]["error"]
    )
    assert sum("video" in r for r in recs) == 15
    monkeypatch.setattr(video._Mp4, "add", add)
    res = run(slots_policy, tmp_path / "run", "--videos", "all")  # the resume films the rerun
    assert res.exit_code == 0, res.output
    assert sum("video" in r for r in records(tmp_path / "run")) == 16


def test_batched_episodes_are_filmed_the_same(slots_policy, filmed, tmp_path):
    res = run(slots_policy, tmp_path / "run", "--videos", "all", "--batch", "3")
    assert res.exit_code == 0, res.output
    mine = {r["video"]: r["env_steps"] for r in records(tmp_path / "run")}
    assert mine == {r["video"]: r["env_steps"] for r in records(filmed)}  # the same names, so the same outcomes
    for name, steps in mine.items():
        assert len(decoded(tmp_path / "run" / name)) == steps + 1
