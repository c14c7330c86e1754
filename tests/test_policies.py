"""Policy adapter, reference models, training, checkpoints and the ``train`` command, on tiny CPU problems."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.demos.data import TaskDemos, write_meta, write_task_demos
from probeflow_eval.demos.train import TrainConfig, train_policy
from probeflow_eval.policies import (
    ARCHITECTURES,
    ChunkStats,
    DiTConfig,
    DiTHead,
    EncoderConfig,
    FlowModel,
    FlowPolicy,
    ModelConfig,
    Normalizer,
    PolicyConfig,
    build_model,
    count_params,
    load_checkpoint,
    load_policy,
    save_policy,
)
from probeflow_eval.solvers import list_solvers, make_solver

TASKS = ("push-v3", "reach-v3")
STATE_DIM, ACTION_DIM, EP_LEN = 3, 1, 12


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _task_demos(task: str, episodes: int, rng: np.random.Generator) -> TaskDemos:
    """Bimodal 1-D actions: each successful episode pushes at +0.7 or -0.7 all along (the mode); the state
    carries no hint of the mode. One failed episode acts at 5.0 and must never be learned from."""
    states, actions, modes = [], [], []
    for e in range(episodes):
        mode = e % 2
        states.append(rng.normal(size=(EP_LEN, STATE_DIM)).astype(np.float32) * [1.0, 3.0, 0.0] + [0, 5, 2])
        actions.append(
            np.full((EP_LEN, ACTION_DIM), 0.7 if mode else -0.7, np.float32) + rng.normal(scale=0.02, size=(EP_LEN, 1))
        )
        modes.append(mode)
    states.append(np.zeros((EP_LEN, STATE_DIM), np.float32))
    actions.append(np.full((EP_LEN, ACTION_DIM), 5.0, np.float32))
    modes.append(0)
    n = len(modes)
    return TaskDemos(
        task=task,
        state=np.concatenate(states),
        action=np.concatenate(actions).astype(np.float32),
        episode_ends=np.arange(1, n + 1, dtype=np.int64) * EP_LEN,
        success=np.array([True] * episodes + [False]),
        mode=np.array(modes, dtype=np.int64),
        seed=np.arange(n, dtype=np.int64),
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    for task in TASKS:
        write_task_demos(root, _task_demos(task, episodes=8, rng=rng))
    write_meta(root, {"suite": "toy", "tasks": list(TASKS), "state_dim": STATE_DIM, "action_dim": ACTION_DIM})
    return root


def tiny(**overrides) -> TrainConfig:
    base = dict(
        horizon=4, n_action_steps=2, width=32, blocks=1, steps=20, batch_size=32, warmup_steps=2, progress=False
    )
    return TrainConfig(**{**base, **overrides})


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    torch.set_num_threads(1)
    return train_policy(dataset, tmp_path_factory.mktemp("ckpt") / "toy", tiny(steps=40))


def weights(path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path / "model.safetensors"))


# ------------------------------------------------------------------ toy models
class RecordingModel:
    """A plain (non-Module) FlowModel: counts encodes and records the x of every t = 0 velocity call."""

    horizon, action_dim = 5, 2

    def __init__(self) -> None:
        self.encodes = 0
        self.x_at_zero: list[torch.Tensor] = []

    def encode(self, obs):
        self.encodes += 1
        return {"s": obs["state"].sum(1, keepdim=True)}

    def velocity(self, x, t, cond):
        if bool((t == 0).all()):
            self.x_at_zero.append(x.clone())
        # curved enough that ProbeFlow does not always stop at its minimum
        return torch.sin(3 * x + 4 * t.view(-1, 1, 1)) + cond["s"].view(-1, 1, 1)


def toy_policy(**kwargs) -> tuple[FlowPolicy, RecordingModel]:
    model = RecordingModel()
    return FlowPolicy(model, **{"solver": "euler:n=4", "n_action_steps": 3, **kwargs}), model


OBS = {"state": np.array([0.1, -0.2, 0.3], np.float32)}


# -------------------------------------------------------------- architectures
@pytest.mark.parametrize("arch", ARCHITECTURES.names())
def test_every_architecture_is_a_flow_model_with_independent_rows(arch):
    config = tiny(arch=arch, width=64, blocks=2).model_config(STATE_DIM, ACTION_DIM + 2, n_tasks=3)
    torch.manual_seed(0)
    model = build_model(config).eval()
    assert isinstance(model, FlowModel) and (model.horizon, model.action_dim) == (4, 3)
    obs = {"state": torch.randn(5, STATE_DIM), "task_index": torch.tensor([0, 1, 2, 0, 1])}
    cond = model.encode(obs)
    x, t = torch.randn(5, 4, 3), torch.rand(5)
    assert torch.equal(model.velocity(x, t, cond), torch.zeros(5, 4, 3))  # zero-initialised output layer
    for p in model.head.parameters():  # leave the zero init so outputs depend on inputs
        p.data.normal_(0, 0.1)
    v = model.velocity(x, t, cond)
    assert v.shape == x.shape and v.abs().sum() > 0
    # solvers evaluate prefixes and reorderings of the batch: each row must only see its own inputs
    perm = torch.tensor([3, 0, 4])
    torch.testing.assert_close(model.velocity(x[perm], t[perm], cond[perm]), v[perm], rtol=1e-5, atol=1e-6)
    assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_dit_paper_config_builds_and_counts_over_100m_params():
    with torch.device("meta"):  # shapes only: no 600 MB allocation, no init time
        head = DiTHead(DiTConfig.paper())
    n = count_params(head)
    print(f"dit paper head: {n / 1e6:.1f}M params")
    assert 100e6 < n < 200e6
    assert (head.config.layers, head.config.width, head.config.horizon) == (8, 1024, 50)


def test_film_mlp_default_size():
    model = build_model(TrainConfig().model_config(39, 4, n_tasks=0))
    assert 1.1e6 < count_params(model.head) < 1.4e6


def test_image_encoder_uses_pixels():
    enc = EncoderConfig(state_dim=STATE_DIM, cond_dim=32, hidden=32, pixels=True, image_size=16, conv_channels=(8, 16))
    head = ARCHITECTURES.get("film_mlp").config_for(horizon=4, action_dim=2, cond_dim=32, width=32, blocks=1)
    torch.manual_seed(0)
    model = build_model(ModelConfig("film_mlp", enc, head))
    obs = model.example_obs(2)
    assert obs["pixels"].shape == (2, 16, 16, 3)
    blank = model.encode(obs)
    obs["pixels"][1] = 255
    lit = model.encode(obs)
    assert blank.shape == (2, 32) and torch.equal(blank[0], lit[0]) and not torch.equal(blank[1], lit[1])
    with pytest.raises(ValueError, match="needs obs\\['pixels'\\] as uint8"):
        model.encode({"state": obs["state"]})
    policy = FlowPolicy(model, "euler:n=2")
    policy.warmup()
    assert policy.chunk_stats == []
    assert policy.predict_chunk({"state": np.zeros(STATE_DIM), "pixels": np.zeros((16, 16, 3), np.uint8)}).shape == (
        4,
        2,
    )


def test_model_config_rejects_mismatched_cond_dims():
    head = ARCHITECTURES.get("film_mlp").config_for(horizon=4, action_dim=2, cond_dim=16, width=32, blocks=1)
    with pytest.raises(ValueError, match="head.cond_dim must equal encoder.cond_dim=32"):
        ModelConfig("film_mlp", EncoderConfig(state_dim=3, cond_dim=32), head)
    with pytest.raises(ValueError, match="unknown architecture 'filmmlp'.*did you mean 'film_mlp'"):
        ModelConfig("filmmlp", EncoderConfig(state_dim=3, cond_dim=16), head)


# ---------------------------------------------------------------- normaliser
def test_normalizer_round_trip_floors_and_constant_dims():
    states = torch.tensor([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]])
    actions = torch.tensor([[-2.0, 0.5], [0.0, 0.5], [6.0, 0.5]])
    norm = Normalizer.fit(states, actions)
    assert norm.state_std[1] == pytest.approx(1e-2)  # a constant state dim is not divided by ~0
    unit = norm.normalize_action(actions)
    assert unit[:, 0].tolist() == pytest.approx([-1.0, -0.5, 1.0]) and unit[:, 1].tolist() == [0.0, 0.0, 0.0]
    torch.testing.assert_close(norm.unnormalize_action(unit), actions)
    assert torch.isfinite(norm.normalize_state(states)).all()
    again = Normalizer.from_tensors(norm.tensors())
    assert all(torch.equal(a, b) for a, b in zip(again.tensors().values(), norm.tensors().values()))


# ------------------------------------------------------------------ policy
def test_plain_objects_satisfying_the_protocol_are_wrapped_and_others_refused():
    policy, _ = toy_policy()
    assert policy.predict_chunk(OBS).shape == (5, 2)
    assert policy.predict_chunk({"state": np.zeros((3, 3))}).shape == (3, 5, 2)

    class NoVelocity:
        horizon, action_dim = 5, 2

        def encode(self, obs): ...

    with pytest.raises(TypeError, match="FlowModel protocol"):
        FlowPolicy(NoVelocity())
    with pytest.raises(ValueError, match=r"n_action_steps must be an int in \[1, horizon=5\]"):
        toy_policy(n_action_steps=6)
    with pytest.raises(ValueError, match="unknown solver 'eulr'"):
        toy_policy(solver="eulr")


def test_normalizer_sits_at_the_policy_edges():
    """The model sees the standardised state and works in [-1, 1]; the caller gets action units."""
    norm = Normalizer(
        torch.tensor([1.0, 2.0, 3.0]),
        torch.tensor([2.0, 2.0, 2.0]),
        torch.tensor([10.0, -1.0]),
        torch.tensor([20.0, 1.0]),
    )
    model = RecordingModel()
    seen = []
    encode = model.encode
    model.encode = lambda obs: (seen.append(obs["state"].clone()), encode(obs))[1]
    policy = FlowPolicy(model, "euler:n=4", normalizer=norm)
    policy.reset(seed=2)
    chunk = policy.predict_chunk(OBS)
    torch.testing.assert_close(seen[0], (torch.from_numpy(OBS["state"])[None] - norm.state_mean) / 2)
    raw = FlowPolicy(RecordingModel(), "euler:n=4")  # same model, raw units
    raw.reset(seed=2)
    unit = raw.predict_chunk({"state": seen[0][0].numpy()})
    np.testing.assert_allclose(chunk, unit * np.array([5.0, 1.0]) + np.array([15.0, 0.0]), rtol=1e-6, atol=1e-6)


def test_act_replans_every_k_steps_and_replays_the_chunk():
    policy, model = toy_policy()
    policy.reset(seed=1)
    actions = [policy.act(OBS) for _ in range(7)]
    assert model.encodes == 3 and len(policy.chunk_stats) == 3  # ceil(7 / 3) chunks
    assert policy.pending_actions == 2
    policy.reset(seed=1)
    assert policy.pending_actions == 0 and policy.chunk_stats == []
    first = policy.predict_chunk(OBS)
    np.testing.assert_array_equal(np.stack(actions[:3]), first[:3])
    assert actions[0].shape == (2,) and actions[0].dtype == np.float32


@pytest.mark.parametrize("solver", list_solvers())
def test_one_seed_gives_one_noise_sequence_for_every_solver(solver):
    reference, ref_model = toy_policy(solver="euler:n=4")
    policy, model = toy_policy(solver=solver)
    for p in (reference, policy):
        p.reset(seed=7)
        for _ in range(2):
            p.predict_chunk(OBS)
    assert len(ref_model.x_at_zero) == len(model.x_at_zero) == 2  # every solver starts once per chunk at t = 0
    for a, b in zip(ref_model.x_at_zero, model.x_at_zero):
        assert torch.equal(a, b)
    assert not torch.equal(*model.x_at_zero)  # fresh noise per chunk
    policy.reset(seed=7)
    again = policy.predict_chunk(OBS)
    policy.reset(seed=7)
    np.testing.assert_array_equal(again, policy.predict_chunk(OBS))
    policy.reset(seed=8)
    assert not np.array_equal(again, policy.predict_chunk(OBS))


def test_solver_override_per_call_sets_nfe_and_leaves_the_default():
    policy, _ = toy_policy(solver="euler:n=4")
    policy.reset(seed=0)
    policy.predict_chunk(OBS, solver="euler:n=5")
    policy.predict_chunk(OBS, solver=make_solver("probeflow"))
    policy.predict_chunk(OBS)
    euler5, probe, default = policy.chunk_stats
    assert (euler5.nfe, euler5.steps, euler5.calls) == (5.0, 5.0, 5) and math.isnan(euler5.similarity)
    pf = make_solver("probeflow")
    assert probe.steps == pf.steps_for(probe.similarity)
    assert probe.nfe == (2 if probe.steps == pf.n_min else probe.steps + 1) and 2 <= probe.nfe <= pf.n_max + 1
    assert -1 <= probe.similarity <= 1
    assert default.nfe == 4 and policy.solver.spec == "euler:n=4"


def test_chunk_stats_are_positive_and_add_up():
    policy, _ = toy_policy(solver="heun:n=3")
    policy.reset(seed=0)
    policy.predict_chunk(OBS)
    (stats,) = policy.chunk_stats
    assert isinstance(stats, ChunkStats)
    assert stats.encoder_ms > 0 and stats.solver_ms > 0 and stats.total_ms > 0 and stats.nfe == 6 and stats.steps == 3
    assert stats.total_ms >= stats.encoder_ms + stats.solver_ms - 1e-6


def test_warmup_touches_neither_stats_queue_nor_noise():
    policy, _ = toy_policy()
    policy.reset(seed=3)
    expected = policy.predict_chunk(OBS)
    policy.reset(seed=3)
    policy.warmup(obs=OBS)
    assert policy.chunk_stats == [] and policy.pending_actions == 0
    np.testing.assert_array_equal(policy.predict_chunk(OBS), expected)
    with pytest.raises(ValueError, match="pass warmup\\(obs=...\\)"):
        policy.warmup()


def test_tasks_map_to_task_index_and_unknown_tasks_are_refused(checkpoint):
    policy = load_policy(checkpoint)
    assert policy.tasks == TASKS and policy.model.requires_task_index
    with pytest.raises(ValueError, match="unknown task 'pick-v3' for this policy; it knows: push-v3, reach-v3"):
        policy.reset(seed=0, task="pick-v3")
    policy.reset(seed=0)
    with pytest.raises(ValueError, match="call reset\\(task=...\\) with one of: push-v3, reach-v3"):
        policy.act(OBS)
    chunks = {}
    for task in TASKS:
        policy.reset(seed=0, task=task)
        chunks[task] = policy.predict_chunk(OBS)
    assert not np.array_equal(*chunks.values())  # the task embedding reaches the actions
    policy.reset(seed=0)
    np.testing.assert_array_equal(policy.predict_chunk({**OBS, "task_index": 1}), chunks["reach-v3"])


# ---------------------------------------------------------------- training
@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(horizon=0), "horizon must be an int >= 1, got 0"),
        (dict(n_action_steps=5), "n_action_steps must be <= horizon=4, got 5"),
        (dict(steps=2.5), "steps must be an int >= 1, got 2.5"),
        (dict(batch_size=True), "batch_size must be an int >= 1, got True"),
        (dict(lr=0.0), "lr must be > 0, got 0.0"),
        (dict(weight_decay=-1e-3), "weight_decay must be a finite number >= 0"),
        (dict(lr=float("nan")), "lr must be a finite number"),
        (dict(arch="unet"), "unknown architecture 'unet'; expected one of: dit, film_mlp"),
        (dict(t_sampling="normal"), "t_sampling must be one of uniform, beta, logit_normal"),
        (dict(tasks=()), "tasks must be None \\(all\\) or a non-empty list"),
        (dict(tasks=("a", "a")), "tasks must not repeat"),
        (dict(state_keys=()), "state_keys must be None \\(the whole state\\) or a non-empty list of regexes"),
        (dict(state_keys=("pos[",)), "state_keys: 'pos\\[' is not a regular expression"),
        (dict(use_task_id="yes"), "use_task_id must be a bool"),
        (dict(device="gpu0"), "device must be a torch device string"),
        (dict(arch="dit", width=129), "dit: width must be divisible by width // 64 = 2 attention heads, got 129"),
    ],
)
def test_train_config_rejects_bad_values(bad, message):
    with pytest.raises(ValueError, match=message):
        tiny(**bad)


def test_examples_pad_chunks_with_the_episodes_last_action(tmp_path):
    """Two episodes whose action is the step number: chunks never run into the next episode."""
    from probeflow_eval.demos.data import load_dataset
    from probeflow_eval.demos.train import Examples, collect_examples

    steps = np.array([0, 1, 2, 10, 11, 12, 13, 99], np.float32)[:, None]
    demos = TaskDemos(
        "t",
        np.zeros((8, 2), np.float32),
        steps,
        np.array([3, 7, 8]),
        np.array([True, True, False]),
        np.zeros(3, np.int64),
        np.zeros(3, np.int64),
    )
    write_task_demos(tmp_path, demos)
    write_meta(tmp_path, {"tasks": ["t"], "state_dim": 2, "action_dim": 1})
    states, actions, last, index, episodes = collect_examples(load_dataset(tmp_path), ("t",))
    assert episodes == 2 and len(states) == 7 and 99 not in actions
    data = Examples(*(torch.from_numpy(a) for a in (states, actions, last, index)), episodes=episodes)
    _, chunks = data.batch(torch.tensor([0, 1, 2, 3, 5, 6]), horizon=3)
    assert chunks[..., 0].tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [10, 11, 12], [12, 13, 13], [13, 13, 13]]


def test_one_task_trains_without_a_task_embedding(dataset, tmp_path):
    policy = load_policy(train_policy(dataset, tmp_path / "one", tiny(tasks=("reach-v3",), steps=2)))
    assert policy.model.encoder.task_embedding is None and not policy.model.requires_task_index
    policy.reset(seed=0)  # the only task is picked
    assert policy.task == "reach-v3" and policy.act(OBS).shape == (ACTION_DIM,)


def test_training_is_deterministic_given_the_seed(dataset, tmp_path):
    a = weights(train_policy(dataset, tmp_path / "a", tiny(seed=3)))
    torch.manual_seed(12345)  # the global RNG must not matter
    torch.rand(7)
    b = weights(train_policy(dataset, tmp_path / "b", tiny(seed=3)))
    c = weights(train_policy(dataset, tmp_path / "c", tiny(seed=4)))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    model_keys = [k for k in a if k.startswith("model.")]
    assert any(not torch.equal(a[k], c[k]) for k in model_keys)


def test_training_uses_only_successful_episodes_and_records_its_recipe(checkpoint):
    model, norm, config = load_checkpoint(checkpoint)
    assert norm.action_max.item() < 1.0  # the failed episode's 5.0 actions were dropped
    assert config.tasks == TASKS and config.n_action_steps == 2 and config.train["steps"] == 40
    assert config.training["episodes"] == 16 and config.training["examples"] == 16 * EP_LEN
    assert config.dataset["episodes"]["push-v3"] == {"total": 9, "successful": 8}
    raw = json.loads((checkpoint / "config.json").read_text())
    assert (raw["state_dim"], raw["action_dim"], raw["horizon"], raw["format"]) == (3, 1, 4, "probeflow-policy/1")
    assert "package_version" in raw and "probeflow-eval train" in (checkpoint / "MODEL_CARD.md").read_text()


@pytest.mark.slow
def test_training_lowers_the_loss_and_learns_both_modes(dataset, tmp_path):
    config = tiny(tasks=("push-v3",), steps=300, width=64, blocks=2, batch_size=64, lr=3e-3, warmup_steps=10)
    path = train_policy(dataset, tmp_path / "bimodal", config)
    summary = json.loads((path / "config.json").read_text())["training"]
    assert summary["final_train_loss"] < 0.5 * summary["initial_train_loss"]
    policy = load_policy(path, solver="euler:n=10")
    policy.reset(seed=0)
    chunks = policy.predict_chunk({"state": np.tile([0.0, 5.0, 2.0], (64, 1))})
    first = chunks[:, 0, 0]
    near_a_mode = np.minimum(abs(first - 0.7), abs(first + 0.7)) < 0.3
    assert near_a_mode.mean() > 0.8 and 0.15 < (first > 0).mean() < 0.85, first


@pytest.mark.parametrize("how", ["uniform", "beta", "logit_normal"])
def test_time_sampling_stays_in_the_unit_interval(how):
    from probeflow_eval.demos.train import sample_t

    t = sample_t(20_000, how, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert 0 <= t.min() and t.max() <= 1 and 0.3 < t.mean() < 0.7
    if how == "beta":  # pi0's schedule favours the noisy end
        assert (t < 0.5).float().mean() > 0.6


def test_train_refuses_to_overwrite_a_checkpoint(checkpoint, dataset):
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        train_policy(dataset, checkpoint, tiny())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message for a machine without CUDA")
def test_cuda_without_cuda_fails_before_training(dataset, tmp_path, checkpoint):
    with pytest.raises(ValueError, match="CUDA is not available"):
        train_policy(dataset, tmp_path / "x", tiny(device="cuda"))
    with pytest.raises(ValueError, match="CUDA is not available"):
        load_policy(checkpoint, device="cuda")


def test_train_rejects_unknown_tasks_and_missing_data(dataset, tmp_path):
    with pytest.raises(ValueError, match="tasks \\['pick-v3'\\] are not in the dataset .*it has: push-v3, reach-v3"):
        train_policy(dataset, tmp_path / "x", tiny(tasks=("pick-v3",)))
    with pytest.raises(FileNotFoundError, match="no meta.json"):
        train_policy(tmp_path / "nowhere", tmp_path / "x", tiny())


# -------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_gives_identical_actions(dataset, tmp_path):
    torch.manual_seed(0)
    model = build_model(tiny().model_config(STATE_DIM, ACTION_DIM, n_tasks=0))
    for p in model.parameters():
        p.data.normal_(0, 0.2)
    norm = Normalizer.fit(torch.randn(50, STATE_DIM), torch.rand(50, ACTION_DIM) * 2)
    path = save_policy(
        model, norm, PolicyConfig(model=model.config, tasks=("reach-v3",), n_action_steps=3), tmp_path / "p"
    )
    before = FlowPolicy(model, "probeflow", normalizer=norm, n_action_steps=3, tasks=("reach-v3",))
    after = load_policy(path, solver="probeflow")
    assert after.n_action_steps == 3 and after.tasks == ("reach-v3",)
    loaded, norm2, _ = load_checkpoint(path)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    for p in (before, after):
        p.reset(seed=5, task="reach-v3")
    for _ in range(4):
        np.testing.assert_array_equal(before.act(OBS), after.act(OBS))
    assert not list(tmp_path.glob("p/*.tmp"))


def test_bundled_policies_load_by_name_and_bad_checkpoints_fail_clearly(checkpoint, tmp_path, monkeypatch):
    bundled = tmp_path / "bundled"
    shutil.copytree(checkpoint, bundled / "toy_reach")
    monkeypatch.setenv("PROBEFLOW_POLICIES_DIR", str(bundled))
    policy = load_policy("toy_reach", solver="euler:n=3")
    policy.reset(seed=0, task="reach-v3")
    assert policy.act(OBS).shape == (ACTION_DIM,) and policy.chunk_stats[0].nfe == 3
    with pytest.raises(FileNotFoundError, match="bundled policies: toy_reach \\(did you mean 'toy_reach'"):
        load_policy("toy_raech")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="missing config.json, model.safetensors; bundled policies: toy_reach"):
        load_policy(tmp_path / "empty")
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    config = json.loads((broken / "config.json").read_text())
    config["model"]["head"]["width"] = 48
    (broken / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="does not fit its config.json"):
        load_policy(broken)
    (broken / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not a valid policy config"):
        load_policy(broken)
    (broken / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="expected a config.json of format 'probeflow-policy/1'"):
        load_policy(broken)


# ---------------------------------------------------------------------- CLI
def test_cli_train_writes_a_loadable_checkpoint(dataset, tmp_path):
    out = tmp_path / "cli_ckpt"
    args = [
        "train",
        "--data",
        str(dataset),
        "--out",
        str(out),
        "--tasks",
        "reach-v3",
        "--steps",
        "5",
        "--horizon",
        "4",
        "--n-action-steps",
        "2",
        "--width",
        "16",
        "--blocks",
        "1",
        "--batch-size",
        "16",
        "--no-task-id",
        "--seed",
        "1",
        "--no-progress",
    ]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "saved" in result.output and "train loss" in result.output
    config = load_checkpoint(out)[2]
    assert config.tasks == ("reach-v3",) and config.train["use_task_id"] is False and config.train["steps"] == 5
    assert torch.get_num_threads() == 1


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--tasks", "pick-v3"], "tasks ['pick-v3'] are not in the dataset"),
        (["--steps", "0"], "steps must be an int >= 1, got 0"),
        (["--arch", "unet"], "unknown architecture 'unet'"),
        (["--tasks", "reach-v3,"], "--tasks must be comma-separated task names"),
    ],
)
def test_cli_train_bad_input_exits_2_with_one_line(dataset, tmp_path, extra, message):
    result = CliRunner().invoke(
        app, ["train", "--data", str(dataset), "--out", str(tmp_path / "o"), "--no-progress", *extra]
    )
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and message in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / "o").exists()


def test_cli_train_missing_dataset_exits_2(tmp_path):
    result = CliRunner().invoke(app, ["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "no meta.json" in result.stderr


def test_state_keys_train_on_named_columns_and_the_policy_picks_them(dataset, tmp_path):
    """A policy trained on some state slices reads those columns of the env's full state, wherever they sit."""
    import json as _json

    root = tmp_path / "named"
    shutil.copytree(dataset, root)
    meta = _json.loads((root / "meta.json").read_text())
    layout = [["noise_pos", 1], ["junk_quat", 1], ["goal_pos", 1]]  # STATE_DIM columns, named
    meta["state_layout"] = {task: layout for task in TASKS}
    (root / "meta.json").write_text(_json.dumps(meta))
    path = train_policy(root, tmp_path / "ckpt", tiny(state_keys=(".*_pos",)))
    model, normalizer, config = load_checkpoint(path)
    assert config.state_index == (0, 2) and model.state_dim == 2 and normalizer.state_dim == 2
    assert config.train["state_keys"] == [".*_pos"]
    assert "--state-keys '.*_pos'" in (path / "MODEL_CARD.md").read_text()  # the recipe reproduces it
    policy = load_policy(path, solver="euler:n=2")
    policy.warmup()  # the model's own example obs is put back into the env's column order
    full = np.array([0.3, 123.0, 2.0], np.float32)
    policy.reset(seed=0, task=TASKS[0])
    a = policy.act({"state": full})
    policy.reset(seed=0, task=TASKS[0])
    b = policy.act({"state": full * [1.0, -50.0, 1.0]})  # the unselected column does not matter
    assert np.array_equal(a, b)
    policy.reset(seed=0, task=TASKS[0])  # (an empty queue: the next act predicts)
    with pytest.raises(ValueError, match="obs\\['state'\\] has 2 dims; the policy reads column 2"):
        policy.act({"state": full[:2]})
    # the same keys picking different columns per task, a key matching nothing, or no layout: refused
    meta["state_layout"][TASKS[1]] = [["junk_quat", 1], ["noise_pos", 1], ["goal_pos", 1]]
    (root / "meta.json").write_text(_json.dumps(meta))
    with pytest.raises(ValueError, match="pick different state columns in different tasks"):
        train_policy(root, tmp_path / "c2", tiny(state_keys=(".*_pos",)))
    with pytest.raises(ValueError, match="match no state slice; the names are: goal_pos, junk_quat, noise_pos"):
        train_policy(root, tmp_path / "c3", tiny(state_keys=("eef",)))
    with pytest.raises(ValueError, match="has no state_layout"):
        train_policy(dataset, tmp_path / "c4", tiny(state_keys=(".*_pos",)))


def test_training_uses_matrix_kernels_not_the_row_by_row_products(dataset, tmp_path, monkeypatch):
    """RowLinear's row-by-row products keep a closed-loop batch equal to batch 1; in training they made every
    step ~40x slower (1.3 s instead of 30 ms at batch 256), so training must run inside batch_kernels()."""
    from probeflow_eval.demos import train as train_module
    from probeflow_eval.policies import models

    seen: list[bool] = []
    loss = train_module.fm_loss

    def recording(*args, **kwargs):
        seen.append(models._ROW_INVARIANT[0])
        return loss(*args, **kwargs)

    monkeypatch.setattr(train_module, "fm_loss", recording)
    train_policy(dataset, tmp_path / "k", tiny(steps=3))
    assert seen and not any(seen)
    assert models._ROW_INVARIANT[0]  # restored for the closed loop
