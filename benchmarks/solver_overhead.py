"""Solver bookkeeping overhead, measured side by side in one run (CPU, one torch thread).

(a) Each solver at B=1: wall time of a solve / (its NFE x one bare forward at B=1). 1.00 means the solver adds
    nothing on top of the network; the goal for ProbeFlow is <= 1.05. On a noisy 2-core machine the direct
    ratio moves by about 5% between identical runs, so the solver's own bookkeeping is also timed alone, with
    a velocity that costs nothing, and turned into the same ratio.
(b) ProbeFlow at B=32 with mixed per-sample N, three ways: ours (finished samples drop out of the batch), the
    whole batch looped until every sample is done (AdaFlow-style masking), and one sample at a time. Each is
    divided by (max N + 1) bare forwards at B=32, the sequential calls ProbeFlow needs; goal: ours <= 1.1.

    python benchmarks/solver_overhead.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from torch import nn

from probeflow_eval.solvers import make_solver

HORIZON, ACTION_DIM, COND_DIM, WIDTH, BLOCKS = 16, 4, 64, 256, 4


class FiLMBlock(nn.Module):
    def __init__(self, width: int, emb: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(emb, 2 * width)
        self.fc1, self.fc2 = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, h, emb):
        scale, shift = self.film(emb).chunk(2, dim=-1)
        return h + self.fc2(torch.nn.functional.silu(self.fc1(self.norm(h)) * (1 + scale) + shift))


class MLPVelocity(nn.Module):
    """A fixed FiLM residual-MLP velocity head, the shape of the reference policy's head (~0.8M params)."""

    def __init__(self) -> None:
        super().__init__()
        self.inp = nn.Linear(HORIZON * ACTION_DIM, WIDTH)
        self.emb = nn.Sequential(nn.Linear(COND_DIM + 32, WIDTH), nn.SiLU())
        self.blocks = nn.ModuleList(FiLMBlock(WIDTH, WIDTH) for _ in range(BLOCKS))
        self.out = nn.Linear(WIDTH, HORIZON * ACTION_DIM)
        self.register_buffer("freqs", torch.exp(torch.linspace(0, math.log(1000), 16)))

    def forward(self, x, t, cond):
        ang = t[:, None] * self.freqs
        emb = self.emb(torch.cat([cond, torch.sin(ang), torch.cos(ang)], dim=-1))
        h = self.inp(x.flatten(1))
        for block in self.blocks:
            h = block(h, emb)
        return self.out(h).view_as(x)


def timed(fn, reps: int) -> float:
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps


def best_times(cases: dict, repeats: int, reps: int) -> dict[str, float]:
    """Interleave the cases round by round so that machine noise hits them alike; the best round per case.

    Noise on a shared machine only ever adds time, so the fastest round is the steadiest estimate of what a
    case costs (as ``timeit`` advises); every case, the bare forward included, is treated the same way.
    """
    samples: dict[str, list[float]] = {name: [] for name in cases}
    for fn in cases.values():
        fn()  # warm-up
    for _ in range(repeats):
        for name, fn in cases.items():
            samples[name].append(timed(fn, reps))
    return {name: min(v) for name, v in samples.items()}


def loop_whole_batch(solver, net, x0, cond):
    """AdaFlow-style: per-sample N, but every sample stays in every call until the slowest is done."""
    b = x0.shape[0]
    v_start = net(x0, torch.zeros(b), cond)
    x_probe = x0 + solver.probe_dt * v_start
    v_probe = net(x_probe, torch.full((b,), solver.probe_dt), cond)
    sims = torch.nn.functional.cosine_similarity(v_start.flatten(1), v_probe.flatten(1), dim=1).tolist()
    n = torch.tensor([solver.steps_for(s) for s in sims])
    dt = (1.0 / n.to(x0.dtype)).view(-1, 1, 1)
    x = x0 + v_start * dt
    for i in range(1, int(n.max())):
        v = net(x, (i * dt).flatten(), cond)
        x = torch.where((n > i).view(-1, 1, 1), x + v * dt, x)
    from_probe = (n == solver.n_min).view(-1, 1, 1)
    return torch.where(from_probe, x_probe + (1 - solver.probe_dt) * v_probe, x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = MLPVelocity().eval()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread, "
        f"velocity net {sum(p.numel() for p in net.parameters()) / 1e6:.2f}M params"
    )

    with torch.inference_mode():
        part_a(net, args.repeats)
        part_b(net, args.repeats)


class FreeVelocity:
    """A velocity that costs (almost) nothing: precomputed outputs, one direction at t = 0 and another after.

    Solving with it times the solver's own bookkeeping, in microseconds and with little noise; the two
    directions make ProbeFlow see S < 1, so its N = n_max branch runs too.
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        gen = torch.Generator().manual_seed(2)
        self.start, self.later = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)

    def __call__(self, x, t, cond):
        return self.start if t[0].item() == 0.0 else self.later  # the .item() is charged to the solver


def part_a(net, repeats: int) -> None:
    x0, cond = torch.randn(1, HORIZON, ACTION_DIM), torch.randn(1, COND_DIM)
    t = torch.zeros(1)
    free = FreeVelocity(tuple(x0.shape))
    specs = [
        "euler:n=1",
        "euler:n=10",
        "euler:n=50",
        "heun:n=5",
        "midpoint:n=5",
        "rk4:n=3",
        "ab2:n=10",
        "rk45",
        "probeflow:epsilon=1000",
        "probeflow:epsilon=1e-9",
        "probeflow",
    ]
    solvers = {spec: make_solver(spec) for spec in specs}
    nfe = {spec: int(s.solve(net, x0, cond).nfe[0]) for spec, s in solvers.items()}

    def hand_euler10():  # the floor: the Euler loop a policy writes by hand, no checks, no bookkeeping
        x = x0
        for k in range(10):
            x = torch.add(x, net(x, torch.full((1,), k / 10), cond), alpha=0.1)

    cases = {"forward": lambda: net(x0, t, cond), "hand_euler10": hand_euler10}
    cases.update({spec: (lambda s=s: s.solve(net, x0, cond)) for spec, s in solvers.items()})
    times = best_times(cases, repeats, reps=20)
    # the free velocity's NFE can differ from the net's (rk45 adapts, probeflow picks N): charge per evaluation
    free_nfe = {spec: int(s.solve(free, x0, cond).nfe[0]) for spec, s in solvers.items()}
    books = best_times({spec: (lambda s=s: s.solve(free, x0, cond)) for spec, s in solvers.items()}, repeats, reps=200)
    fwd = times["forward"]
    print(
        f"\n(a) B=1: one bare forward = {fwd * 1e3:.3f} ms. 'direct' divides the measured solve by NFE forwards "
        "(noise on this machine: about +-5%); 'bookkeeping' is the solve with a free velocity, per evaluation, "
        "and 'ratio from bookkeeping' = 1 + bookkeeping per evaluation / forward."
    )
    print(
        "| solver | NFE | solve ms | NFE x forward ms | direct ratio | bookkeeping us (free NFE) "
        "| ratio from bookkeeping |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(
        f"| hand-written Euler loop, n=10 (the floor) | 10 | {times['hand_euler10'] * 1e3:.3f} | {10 * fwd * 1e3:.3f} "
        f"| {times['hand_euler10'] / (10 * fwd):.3f} | - | - |"
    )
    for spec in specs:
        note = {"probeflow:epsilon=1000": " (N=n_min branch)", "probeflow:epsilon=1e-9": " (N=n_max branch)"}.get(
            spec, ""
        )
        per_eval = books[spec] / free_nfe[spec]
        print(
            f"| {spec}{note} | {nfe[spec]} | {times[spec] * 1e3:.3f} | {nfe[spec] * fwd * 1e3:.3f} "
            f"| {times[spec] / (nfe[spec] * fwd):.3f} | {books[spec] * 1e6:.1f} ({free_nfe[spec]}) "
            f"| {1 + per_eval / fwd:.3f} |"
        )


def part_b(net, repeats: int) -> None:
    b = 32
    gen = torch.Generator().manual_seed(1)
    x0, cond = torch.randn(b, HORIZON, ACTION_DIM, generator=gen), torch.randn(b, COND_DIM, generator=gen)
    # A random net has no trained geometry; pick epsilon from its S spread so that N covers 2..10.
    probe = make_solver("probeflow").solve(net, x0, cond)
    gap = sorted((1 - probe.similarity).tolist())
    epsilon = max(gap[int(0.8 * (b - 1))] / 4, 1e-6)
    solver = make_solver("probeflow", epsilon=epsilon)
    out = solver.solve(net, x0, cond)
    n = out.steps
    hist = {k: int((n == k).sum()) for k in range(solver.n_min, solver.n_max + 1, solver.n_step)}
    alone = lambda: [solver.solve(net, x0[i : i + 1], cond[i : i + 1]) for i in range(b)]
    t = torch.zeros(b)
    cases = {
        "forward B=32": lambda: net(x0, t, cond),
        "ours (finished samples drop out)": lambda: solver.solve(net, x0, cond),
        "whole batch until all done": lambda: loop_whole_batch(solver, net, x0, cond),
        "one sample at a time": alone,
    }
    times = best_times(cases, max(3, repeats // 3), reps=3)
    calls = int(n.max()) + 1
    budget = calls * times["forward B=32"]
    torch.testing.assert_close(loop_whole_batch(solver, net, x0, cond), out.x1, rtol=1e-4, atol=1e-5)
    print(
        f"\n(b) ProbeFlow B=32, epsilon={epsilon:.3g}: N histogram {hist}, mean N {n.float().mean():.2f}, "
        f"NFE {int(out.nfe.sum())} rows in {out.calls} calls; "
        f"one bare forward B=32 = {times['forward B=32'] * 1e3:.3f} ms"
    )
    print("| way | ms | / ((max N + 1) x forward B=32) |")
    print("|---|---:|---:|")
    for name in list(cases)[1:]:
        print(f"| {name} | {times[name] * 1e3:.3f} | {times[name] / budget:.3f} |")


if __name__ == "__main__":
    main()
