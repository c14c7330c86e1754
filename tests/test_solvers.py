"""Every registered solver, on analytic ODEs, batch semantics, NFE accounting and bad input."""

from __future__ import annotations

import math
import re
import typing

import pytest
import torch
import torch.nn.functional as F
from problems import PROBLEMS, ROTATION, CountingVelocity, _j, _tshape

from probeflow_eval.solvers import SOLVERS, NonFiniteVelocityError, list_solvers, make_solver

ALL = list_solvers()
ORDERED = [name for name in ALL if SOLVERS.get(name).order is not None]
#: non-default modes that change how a solver treats the batch; they also get the accounting and NaN tests
MODES = ["probeflow:n_max=20,batch=min", "rk45:per_sample=true"]


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ----------------------------------------------------------------- accuracy
def with_steps(name: str, n: int):
    """The solver on n steps: its ``n`` option, or for a grid you give, a fixed non-uniform grid of n steps."""
    options = {info.name for info in SOLVERS.get(name).options()}
    if "n" in options:
        return make_solver(name, n=n)
    if "times" in options:  # t = (s + s^2) / 2 on a uniform s: steps grow 3x from t = 0 to t = 1
        return make_solver(name, times=tuple((k / n + (k / n) ** 2) / 2 for k in range(n + 1)))
    pytest.fail(f"{name} declares an order but has no n or times option to refine")


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
@pytest.mark.parametrize("name", ORDERED)
def test_convergence_order(name, problem):
    """Halving the step must cut the error by 2^order (the measured order is within 0.3 of the claim)."""
    x0, cond = problem.make(8, gen())
    exact = problem.exact(x0, cond)
    ns = SOLVERS.get(name).order_steps
    errors = [(with_steps(name, n).solve(problem.velocity, x0, cond).x1 - exact).abs().max().item() for n in ns]
    orders = [math.log2(a / b) for a, b in zip(errors, errors[1:])]
    claimed = SOLVERS.get(name).order
    assert all(abs(o - claimed) < 0.3 for o in orders), f"{name}: errors {errors}, orders {orders}"


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
def test_rk45_meets_its_tolerance(problem):
    x0, cond = problem.make(8, gen())
    exact = problem.exact(x0, cond)
    loose, tight = (make_solver("rk45", rtol=tol, atol=tol) for tol in (1e-3, 1e-7))
    out_loose, out_tight = loose.solve(problem.velocity, x0, cond), tight.solve(problem.velocity, x0, cond)
    assert (out_loose.x1 - exact).abs().max() < 5e-2  # dopri5 grows steps ~6x at loose tolerances
    assert (out_tight.x1 - exact).abs().max() < 1e-5
    assert out_tight.nfe[0] > out_loose.nfe[0]
    # dopri5: 2 evaluations to start, 6 per attempted step (FSAL); at least one attempt per accepted step
    assert ((out_tight.nfe - 2) % 6 == 0).all() and ((out_tight.nfe - 2) // 6 >= out_tight.steps).all()
    assert out_tight.steps[0] >= 1


def test_fixed_euler_matches_hand_loop():
    x0, cond = ROTATION.make(4, gen())
    x = x0.clone()
    for k in range(7):
        x = x + ROTATION.velocity(x, torch.full((4,), k / 7, dtype=torch.float64), cond) / 7
    torch.testing.assert_close(make_solver("euler:n=7").solve(ROTATION.velocity, x0, cond).x1, x)


def test_ab2_bootstraps_with_one_euler_step():
    x0, cond = ROTATION.make(3, gen())
    f = ROTATION.velocity
    dt = 1 / 3
    t = lambda s: torch.full((3,), s, dtype=torch.float64)
    v0 = f(x0, t(0), cond)
    x1 = x0 + dt * v0
    v1 = f(x1, t(dt), cond)
    x2 = x1 + dt * (1.5 * v1 - 0.5 * v0)
    v2 = f(x2, t(2 * dt), cond)
    x3 = x2 + dt * (1.5 * v2 - 0.5 * v1)
    torch.testing.assert_close(make_solver("ab2:n=3").solve(f, x0, cond).x1, x3)


# --------------------------------------------------------------- ProbeFlow
def curved_velocity(x, t, cond):
    """Nonlinear field whose curvature grows with the per-sample ``omega``: spans every ProbeFlow branch."""
    omega = cond["omega"].view(-1, *([1] * (x.ndim - 1)))
    return omega * (1 + _tshape(t, x)) * _j(x) + 0.3 * torch.tanh(x) - 0.2 * omega * torch.sin(2 * x)


def curved_batch(batch: int = 48):
    x0 = torch.randn(batch, 8, 2, generator=gen(3), dtype=torch.float64)
    omega = torch.linspace(0.0, 0.15, batch, dtype=torch.float64)
    return x0, {"omega": omega}


def algorithm1(f, x0, cond, epsilon=0.008, probe_dt=0.5, n_min=2, n_max=10, n_step=2):
    """The paper's Algorithm 1, literally, for one sample (x0 [1, ...])."""
    t0 = torch.zeros(1, dtype=x0.dtype)
    v_start = f(x0, t0, cond)
    x_probe = x0 + v_start * probe_dt
    v_probe = f(x_probe, t0 + probe_dt, cond)
    s = (v_start.flatten() @ v_probe.flatten()) / (v_start.norm() * v_probe.norm())
    n = min(max(n_min + n_step * math.floor((1 - s.item()) / epsilon), n_min), n_max)
    if n == n_min:
        return x_probe + v_probe * (1 - probe_dt), n, 2, s.item()
    dt = 1.0 / n
    x, t = x0 + v_start * dt, dt
    for _ in range(n - 1):
        x = x + f(x, torch.full((1,), t, dtype=x0.dtype), cond) * dt
        t += dt
    return x, n, n + 1, s.item()


def per_sample_reference(x0, cond, **options):
    results = [
        algorithm1(curved_velocity, x0[i : i + 1], {"omega": cond["omega"][i : i + 1]}, **options)
        for i in range(len(x0))
    ]
    return (
        torch.cat([r[0] for r in results]),
        [r[1] for r in results],
        [r[2] for r in results],
        [r[3] for r in results],
    )


def test_probeflow_matches_algorithm1_on_every_branch():
    x0, cond = curved_batch()
    ref_x1, ref_n, ref_nfe, ref_s = per_sample_reference(x0, cond)
    assert set(ref_n) == {2, 4, 6, 8, 10}, f"the field must exercise every branch, got {sorted(set(ref_n))}"
    out = make_solver("probeflow").solve(curved_velocity, x0, cond)
    assert out.steps.tolist() == ref_n
    assert out.nfe.tolist() == ref_nfe
    torch.testing.assert_close(out.similarity, torch.tensor(ref_s, dtype=torch.float32))
    torch.testing.assert_close(out.x1, ref_x1, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "options",
    [dict(epsilon=0.002, n_max=20, n_step=3), dict(probe_dt=0.3, n_min=3, n_max=7, n_step=1), dict(epsilon=1.0)],
)
def test_probeflow_matches_algorithm1_for_other_settings(options):
    x0, cond = curved_batch(24)
    ref_x1, ref_n, ref_nfe, _ = per_sample_reference(x0, cond, **options)
    out = make_solver("probeflow", **options).solve(curved_velocity, x0, cond)
    assert out.steps.tolist() == ref_n and out.nfe.tolist() == ref_nfe
    torch.testing.assert_close(out.x1, ref_x1, rtol=1e-10, atol=1e-10)


def test_probeflow_evaluates_only_unfinished_samples():
    x0, cond = curved_batch()
    counter = CountingVelocity(curved_velocity)
    out = make_solver("probeflow").solve(counter, x0, cond)
    n = out.steps
    assert sum(counter.rows) == int(out.nfe.sum())
    assert out.calls == len(counter.rows) == int(n.max()) + 1  # sequential calls: about max N, not one loop per N
    # after the probe, call i sees exactly the samples with step i still to take
    expected = [len(x0), len(x0)] + [int(((n > i) & (n > 2)).sum()) for i in range(1, int(n.max()))]
    assert counter.rows == expected


def test_probeflow_n_min_finishes_from_probe_without_extra_call():
    x = torch.randn(5, 4, generator=gen(), dtype=torch.float64)
    const = lambda x, t, c: torch.ones_like(x)  # straight flow: S = 1
    counter = CountingVelocity(const)
    out = make_solver("probeflow").solve(counter, x)
    assert counter.rows == [5, 5] and out.nfe.tolist() == [2] * 5 and out.steps.tolist() == [2] * 5
    torch.testing.assert_close(out.x1, x + 1)


def test_probeflow_step_count_function():
    s = make_solver("probeflow")
    # 1 - S in [0, eps) -> n_min; each further eps adds n_step; clipped to n_max; S > 1 (rounding) -> n_min
    assert [s.steps_for(v) for v in (1.0, 1.0000001, 0.995, 0.99, 0.985, 0.975, 0.5, -1.0)] == [
        2,
        2,
        2,
        4,
        4,
        8,
        10,
        10,
    ]


def released_batch_min(f, x0, cond, epsilon=0.008, probe_dt=0.5, n_max=20):
    """The authors' released Evo-1 ``get_action``, restated: one N for the whole batch from its smallest S."""
    b = len(x0)
    at = lambda s: torch.full((b,), s, dtype=x0.dtype)
    v_start = f(x0, at(0.0), cond)
    x_mid = x0 + v_start * probe_dt
    v_mid = f(x_mid, at(probe_dt), cond)
    s = F.cosine_similarity(v_start.reshape(b, -1), v_mid.reshape(b, -1), dim=1).min().item()
    n = int(min(max(2 + 2 * math.floor((1.0 - s) / epsilon), 2), n_max))
    if n == 2:
        return x_mid + v_mid * (1.0 - probe_dt), n
    dt, t = 1.0 / n, 1.0 / n
    x = x0 + v_start * dt
    for _ in range(n - 1):  # their time accumulates, t += dt
        x = x + f(x, at(t), cond) * dt
        t += dt
    return x, n


def test_probeflow_batch_min_gives_everyone_the_least_similar_samples_n():
    x0, cond = curved_batch(24)
    own = make_solver("probeflow:n_max=20").solve(curved_velocity, x0, cond)
    assert len(set(own.steps.tolist())) > 2, "the batch must mix step counts for this test to mean anything"
    counter = CountingVelocity(curved_velocity)
    out = make_solver("probeflow:n_max=20,batch=min").solve(counter, x0, cond)
    n = int(own.steps[own.similarity.argmin()])
    assert n == int(own.steps.max()) > 2
    assert out.steps.tolist() == [n] * 24 and out.nfe.tolist() == [n + 1] * 24
    assert counter.rows == [24] * (n + 1) and out.calls == n + 1
    torch.testing.assert_close(out.similarity, own.similarity)  # each sample's own S is still reported
    # past the probe it is plain Euler on N steps: each sample alone under euler:n=N, bit for bit
    alone = solve_alone(make_solver("euler", n=n), curved_velocity, x0, cond)
    torch.testing.assert_close(out.x1, alone, rtol=0, atol=0)
    ref_x1, ref_n = released_batch_min(curved_velocity, x0, cond)
    assert ref_n == n
    torch.testing.assert_close(out.x1, ref_x1, rtol=1e-12, atol=1e-12)


def test_probeflow_batch_min_finishes_from_the_probe_when_every_sample_is_straight():
    x0, cond = curved_batch(8)
    cond = {"omega": torch.zeros_like(cond["omega"])}  # S close to 1 for every sample: N = n_min for all
    out = make_solver("probeflow:batch=min").solve(curved_velocity, x0, cond)
    own = make_solver("probeflow").solve(curved_velocity, x0, cond)
    assert out.steps.tolist() == [2] * 8 and out.nfe.tolist() == [2] * 8 and out.calls == 2
    torch.testing.assert_close(out.x1, own.x1, rtol=0, atol=0)
    released, _ = released_batch_min(curved_velocity, x0, cond, n_max=10)
    torch.testing.assert_close(out.x1, released, rtol=1e-12, atol=1e-12)


def test_probeflow_batch_modes_agree_at_batch_one():
    x0, cond = curved_batch(12)
    for i in range(12):
        xi, ci = x0[i : i + 1], {"omega": cond["omega"][i : i + 1]}
        a, b = (
            make_solver("probeflow", n_max=20, batch=m).solve(curved_velocity, xi, ci) for m in ("per_sample", "min")
        )
        assert a.nfe.tolist() == b.nfe.tolist() and torch.equal(a.x1, b.x1)


def test_adding_an_option_left_existing_canonical_specs_alone():
    """Stored results are keyed by the canonical spec: a new option at its default must not change it."""
    assert make_solver("probeflow").spec == "probeflow:epsilon=0.008,probe_dt=0.5,n_min=2,n_max=10,n_step=2"
    assert make_solver("probeflow:batch=per_sample") == make_solver("probeflow")
    assert make_solver("probeflow:batch=min").spec.endswith(",n_step=2,batch=min")
    assert make_solver("euler:check_finite=false").spec == "euler:n=10,check_finite=false"


# ---------------------------------------------------------- time grids
@pytest.mark.parametrize("n", [1, 4, 8, 10])
def test_schedule_on_a_uniform_grid_is_euler(n):
    x0, cond = curved_batch(6)
    times = tuple(k / n for k in range(n + 1))
    seen, ref = CountingVelocity(curved_velocity), CountingVelocity(curved_velocity)
    out = make_solver("schedule", times=times).solve(seen, x0, cond)
    euler = make_solver("euler", n=n).solve(ref, x0, cond)
    assert out.nfe.tolist() == euler.nfe.tolist() == [n] * 6 and out.steps.tolist() == [n] * 6 and out.calls == n
    exact = n & (n - 1) == 0  # k/n and their differences exact in binary: the same arithmetic, bit for bit
    tol = dict(rtol=0, atol=0) if exact else dict(rtol=1e-14, atol=1e-14)  # else k/n vs k * (1/n): rounding
    for a, b in zip(seen.times, ref.times, strict=True):
        torch.testing.assert_close(a, b, **tol)
    torch.testing.assert_close(out.x1, euler.x1, **tol)


def test_schedule_steps_on_the_grid_it_was_given():
    x0, cond = curved_batch(3)
    f, at = curved_velocity, lambda s: torch.full((3,), s, dtype=torch.float64)
    x = x0
    for t0, t1 in [(0.0, 0.1), (0.1, 0.5), (0.5, 1.0)]:
        x = x + (t1 - t0) * f(x, at(t0), cond)
    seen = CountingVelocity(f)
    out = make_solver("schedule:times=0/0.1/0.5/1").solve(seen, x0, cond)
    assert [t[0].item() for t in seen.times] == [0.0, 0.1, 0.5] and out.nfe.tolist() == [3] * 3
    torch.testing.assert_close(out.x1, x, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize(
    "n,t_jump,times",
    [
        (2, 0.5, (0.0, 0.5, 1.0)),
        (5, 0.8, (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)),
        (4, 0.75, (0.0, 0.25, 0.5, 0.75, 1.0)),
        (3, 0.9, (0.0, 0.45, 0.9, 1.0)),
    ],
)
def test_dense_jump_grid_is_the_explicit_time_list(n, t_jump, times):
    solver = make_solver("dense_jump", n=n, t_jump=t_jump)
    assert len(solver.grid) == n + 1 and solver.grid[-2:] == (t_jump, 1.0)  # the jump starts exactly at t_jump
    assert solver.grid == pytest.approx(times, abs=1e-15)
    x0, cond = curved_batch(5)
    seen = CountingVelocity(curved_velocity)
    out = solver.solve(seen, x0, cond)
    assert out.nfe.tolist() == out.steps.tolist() == [n] * 5 and out.calls == n
    assert [t[0].item() for t in seen.times] == pytest.approx(times[:-1], abs=1e-15)
    explicit = make_solver("schedule", times=solver.grid).solve(curved_velocity, x0, cond)
    torch.testing.assert_close(out.x1, explicit.x1, rtol=0, atol=0)


def test_dense_jump_does_not_converge_in_n():
    """The jump keeps its length: more dense steps cannot remove its error (why it declares no order)."""
    x0, cond = ROTATION.make(4, gen())
    exact = ROTATION.exact(x0, cond)
    solvers = [make_solver("dense_jump", n=n, t_jump=0.6) for n in (64, 256)]
    err = [(s.solve(ROTATION.velocity, x0, cond).x1 - exact).abs().max().item() for s in solvers]
    assert err[1] > 0.5 * err[0] > 1e-3, err
    assert SOLVERS.get("dense_jump").order is None


@pytest.mark.parametrize(
    "value,times",
    [
        ("0/0.5/1", (0.0, 0.5, 1.0)),
        (" 0 / 0.25/1 ", (0.0, 0.25, 1.0)),
        ([0, 0.5, 1], (0.0, 0.5, 1.0)),
        ((0.0, 1), (0.0, 1.0)),
    ],
)
def test_times_accepts_slashes_and_sequences(value, times):
    solver = make_solver("schedule", times=value)
    assert solver.times == times and all(type(t) is float for t in solver.times)
    assert make_solver(solver.spec) == solver


# --------------------------------------------------------- every solver
def solve_alone(solver, f, x0, cond):
    from probeflow_eval.core import _tree

    return torch.cat([solver.solve(f, x0[i : i + 1], _tree.take(cond, torch.tensor([i]))).x1 for i in range(len(x0))])


BATCH_SOLVERS = [name for name in ALL if name != "rk45"] + ["rk45:per_sample=true"]


@pytest.mark.parametrize("spec", BATCH_SOLVERS)
def test_batch_equals_each_sample_alone(spec):
    solver = make_solver(spec)
    x0, cond = curved_batch(12)
    batched = solver.solve(curved_velocity, x0, cond)
    torch.testing.assert_close(batched.x1, solve_alone(solver, curved_velocity, x0, cond), rtol=1e-9, atol=1e-9)
    alone_nfe = [
        int(solver.solve(curved_velocity, x0[i : i + 1], {"omega": cond["omega"][i : i + 1]}).nfe) for i in range(12)
    ]
    assert batched.nfe.tolist() == alone_nfe


def test_rk45_shares_its_step_size_across_the_batch_by_default():
    x0, cond = curved_batch(12)
    out = make_solver("rk45").solve(curved_velocity, x0, cond)
    assert len(set(out.nfe.tolist())) == 1
    per_sample = make_solver("rk45:per_sample=true").solve(curved_velocity, x0, cond)
    assert len(set(per_sample.nfe.tolist())) > 1 and per_sample.nfe.max() <= out.nfe[0]


@pytest.mark.parametrize("name", ALL + MODES)
def test_nfe_is_what_the_velocity_saw(name):
    x0, cond = curved_batch(16)
    counter = CountingVelocity(curved_velocity)
    out = make_solver(name).solve(counter, x0, cond)
    assert sum(counter.rows) == int(out.nfe.sum())
    assert out.calls == len(counter.rows)
    assert out.nfe.dtype == out.steps.dtype == torch.int64 and out.nfe.shape == out.steps.shape == (16,)
    assert out.similarity.shape == (16,)
    assert all(((t >= 0) & (t <= 1)).all() for t in counter.times)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ALL)
def test_output_like_x0_and_input_untouched(name, dtype):
    x0, cond = curved_batch(6)
    x0, cond = x0.to(dtype), {"omega": cond["omega"].to(dtype)}
    before = x0.clone()
    out = make_solver(name).solve(curved_velocity, x0, cond)
    assert out.x1.shape == x0.shape and out.x1.dtype == dtype and out.x1.device == x0.device
    assert torch.equal(x0, before)
    assert torch.isfinite(out.x1).all()


@pytest.mark.parametrize("name", ALL)
def test_gradients_flow_through_the_solve(name):
    x0, cond = curved_batch(4)
    x0 = x0.requires_grad_()
    make_solver(name).solve(curved_velocity, x0, cond).x1.sum().backward()
    assert x0.grad is not None and torch.isfinite(x0.grad).all() and x0.grad.abs().sum() > 0


@pytest.mark.parametrize("name", ALL + MODES)
def test_spec_round_trips(name):
    solver = make_solver(name)
    assert make_solver(solver.spec) == solver
    assert solver.spec.split(":")[0] == name.split(":")[0]


@pytest.mark.parametrize("name", ALL)
def test_every_solver_has_documented_typed_defaults(name):
    cls = SOLVERS.get(name)
    assert cls.summary()
    for info in cls.options():
        kind = typing.get_origin(info.type) or info.type  # tuple[float, ...] -> tuple
        assert info.doc and isinstance(info.default, kind)
        if kind is tuple:
            assert all(isinstance(v, typing.get_args(info.type)[0]) for v in info.default)


@pytest.mark.parametrize("name", ALL)
def test_defaults_written_as_a_spec_read_back_as_the_defaults(name):
    """``OptionInfo.default_text`` (what ``probeflow-eval solvers`` prints) is valid spec syntax."""
    infos = SOLVERS.get(name).options()
    assert make_solver(f"{name}:" + ",".join(f"{o.name}={o.default_text}" for o in infos)) == make_solver(name)
    scalars = ("bool", "int", "float", "str")
    assert all(o.type_name in (*scalars, *(f"tuple[{k}, ...]" for k in scalars)) for o in infos)


# ---------------------------------------------------------- non-finite
def nan_after(t_bad: float):
    def f(x, t, cond):
        v = curved_velocity(x, t, cond)
        return torch.where(_tshape(t, x) >= t_bad, torch.full_like(v, float("nan")), v)

    return f


@pytest.mark.parametrize("name", ALL + MODES)
def test_nan_velocity_raises_naming_solver_and_time(name):
    x0, cond = curved_batch(4)
    solver = make_solver(name)
    with pytest.raises(NonFiniteVelocityError, match=rf"^{solver.name}: velocity returned NaN/inf at t=0\.[5-9]"):
        solver.solve(nan_after(0.5), x0, cond)


@pytest.mark.parametrize("name", ALL + MODES)
def test_inf_at_start_raises(name):
    x0, cond = curved_batch(4)
    inf = lambda x, t, c: torch.full_like(x, float("inf"))
    solver = make_solver(name)
    with pytest.raises(NonFiniteVelocityError, match=rf"^{solver.name}: velocity returned NaN/inf at t=0\b"):
        solver.solve(inf, x0, cond)


def test_wrong_velocity_shape_is_reported():
    x0 = torch.randn(3, 4, 2)
    with pytest.raises(
        ValueError, match=r"euler: velocity\(x, t, cond\) must return a tensor shaped like x \(3, 4, 2\), got \(3, 8\)"
    ):
        make_solver("euler").solve(lambda x, t, c: x.reshape(3, 8), x0)


def test_cond_with_wrong_batch_is_reported():
    with pytest.raises(ValueError, match=r"cond\['omega'\] must have a leading batch dimension of 3"):
        make_solver("euler").solve(curved_velocity, torch.randn(3, 2), {"omega": torch.ones(4)})


@pytest.mark.parametrize("x0", [torch.zeros(0, 2), torch.zeros(3, dtype=torch.int64), torch.tensor(1.0), [1.0]])
def test_bad_x0_is_reported(x0):
    with pytest.raises(ValueError, match="x0 must be a floating-point tensor"):
        make_solver("euler").solve(curved_velocity, x0)


# ----------------------------------------------------------- bad input
BAD = [
    ("probeflow:epsilon=0", "epsilon must be > 0, got 0.0"),
    ("probeflow:epsilon=-0.1", "epsilon must be > 0, got -0.1"),
    ("probeflow:probe_dt=0", r"probe_dt must be in \(0, 1\), got 0.0"),
    ("probeflow:probe_dt=1", r"probe_dt must be in \(0, 1\), got 1.0"),
    ("probeflow:n_min=1", "n_min must be >= 2"),
    ("probeflow:n_min=6,n_max=4", "n_max must be >= n_min=6, got 4"),
    ("probeflow:n_step=0", "n_step must be >= 1, got 0"),
    ("euler:n=0", r"n \(steps\) must be in 1..1000, got 0"),
    ("ab2:n=-3", r"n \(steps\) must be in 1..1000, got -3"),
    ("heun:n=0", r"n \(steps\) must be in 1..1000"),
    ("euler:n=100000000", r"n \(steps\) must be in 1..1000, got 100000000"),
    ("ab2:n=1001", r"n \(steps\) must be in 1..1000, got 1001"),
    ("dense_jump:n=5000", r"n \(steps\) must be in 2..1000"),
    ("probeflow:n_max=1001", r"n_max \(steps\) must be in 2..1000"),
    ("probe_table:s=0.9,n=2000/2", r"every n must be <= 1000"),
    ("rk45:max_steps=1000000000", r"max_steps must be in 1..100000"),
    ("rk45:rtol=0", "rtol must be > 0, got 0.0"),
    ("rk45:atol=-1e-3", "atol must be > 0"),
    ("eulr:n=5", r"unknown solver 'eulr'; expected one of: ab2, .*euler, .* \(did you mean 'euler'\?\)"),
    ("euler:steps=5", r"unknown option 'steps' for solver 'euler'; expected one of: n, check_finite"),
    ("probeflow:epsilom=0.1", r"did you mean 'epsilon'\?"),
    ("euler:n=2.5", r"option 'n' of solver 'euler' expects an int, got '2.5'"),
    ("probeflow:epsilon=small", r"option 'epsilon' of solver 'probeflow' expects a float, got 'small'"),
    ("rk45:per_sample=maybe", r"expects a bool \(true/false\), got 'maybe'"),
    ("euler:", "malformed solver spec 'euler:': nothing after ':'"),
    (":n=3", "malformed solver spec ':n=3': missing solver name"),
    ("euler:n", r"malformed solver spec 'euler:n': 'n' is not key=value"),
    ("euler:n=", r"'n=' is not key=value"),
    ("euler:n=2,n=3", "option 'n' given twice"),
    ("", "malformed solver spec ''"),
    ("probeflow:batch=max", r"probeflow: batch must be 'per_sample' or 'min', got 'max'"),
    ("schedule:times=0.1/0.5/1", r"schedule: times must start at 0, got \(0.1, 0.5, 1.0\)"),
    ("schedule:times=0/0.5/0.9", r"schedule: times must end at 1, got \(0.0, 0.5, 0.9\)"),
    ("schedule:times=0/0.5/0.5/1", r"schedule: times must strictly increase, got \(0.0, 0.5, 0.5, 1.0\)"),
    ("schedule:times=0/0.7/0.3/1", "times must strictly increase"),
    ("schedule:times=0", r"times needs 2..1001 entries \(0, ..., 1\), got \(0.0,\)"),
    ("schedule:times=0/nan/1", "times must be finite"),
    (
        "schedule:times=0/half/1",
        r"option 'times' of solver 'schedule' expects '/'-separated values, each a float "
        r"\(e\.g\. 0/0\.5/1\), got '0/half/1'",
    ),
    ("schedule:times=0//1", "expects '/'-separated values"),
    ("dense_jump:n=1", r"dense_jump: n must be >= 2 .*, got 1"),
    ("dense_jump:t_jump=0", r"dense_jump: t_jump must be in \(0, 1\), got 0.0"),
    ("dense_jump:t_jump=1", r"t_jump must be in \(0, 1\), got 1.0"),
]


@pytest.mark.parametrize("spec,message", BAD, ids=[b[0] or "empty" for b in BAD])
def test_bad_spec_is_a_clear_value_error(spec, message):
    with pytest.raises(ValueError, match=message):
        make_solver(spec)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(n=True), "expects an int, got True"),
        (dict(n="ten"), "expects an int, got 'ten'"),
        (dict(n=2.0), "expects an int, got 2.0"),
        (dict(m=3), "unknown option 'm'"),
    ],
)
def test_bad_keyword_option(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_solver("euler", **kwargs)


@pytest.mark.parametrize("times", [0.5, "0,1", [0, True, 1], {0.0, 1.0}, [0, "x", 1]])
def test_bad_times_keyword(times):
    with pytest.raises(ValueError, match=r"option 'times' of solver 'schedule' expects '/'-separated values"):
        make_solver("schedule", times=times)


def test_spec_and_keyword_options_combine_but_do_not_collide():
    assert make_solver("probeflow:epsilon=0.004", n_max=12) == make_solver("probeflow", epsilon=0.004, n_max=12)
    assert make_solver(" probeflow : epsilon = 0.004 ") == make_solver("probeflow", epsilon=0.004)
    with pytest.raises(ValueError, match="given both in the spec and as a keyword"):
        make_solver("euler:n=3", n=4)


def test_int_accepted_for_float_option():
    assert make_solver("probeflow", epsilon=1).epsilon == 1.0


def test_probe_table_that_encodes_the_epsilon_rule_is_probeflow():
    eps = 0.004
    table = make_solver(f"probe_table:s={'/'.join(str(1 - k * eps) for k in (4, 3, 2, 1))},n=10/8/6/4/2")
    x0, cond = curved_batch()
    a, b = (
        table.solve(curved_velocity, x0, cond),
        make_solver("probeflow", epsilon=eps).solve(curved_velocity, x0, cond),
    )
    assert len(set(b.steps.tolist())) >= 3  # the batch really mixes bands
    assert torch.equal(a.steps, b.steps) and torch.equal(a.nfe, b.nfe) and torch.equal(a.x1, b.x1)


def test_probe_table_bands():
    solver = make_solver("probe_table:s=0.9/0.99,n=12/6/2")
    assert [solver.steps_for(s) for s in (-0.5, 0.899, 0.9, 0.95, 0.99, 1.0)] == [12, 12, 6, 6, 2, 2]


@pytest.mark.parametrize(
    "spec,message",
    [
        ("probe_table:s=0.99/0.9,n=6/4/2", "s must strictly increase"),
        ("probe_table:s=0.9/0.99,n=6/2", "n must list len(s) + 1 = 3 step counts"),
        ("probe_table:s=0.9,n=2/6", "n must not increase with S"),
        ("probe_table:s=0.9,n=4/1", "every n must be >= 2"),
        ("probe_table:s=1.5,n=4/2", "s thresholds must be in (-1, 1]"),
    ],
)
def test_probe_table_rejects_tables_that_make_no_sense(spec, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_solver(spec)
