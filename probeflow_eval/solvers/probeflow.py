from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
import torch.nn.functional as F

from probeflow_eval.core import _tree
from probeflow_eval.solvers._base import (
    NonFiniteVelocityError,
    Solver,
    SolverOutput,
    Velocity,
    option,
    require,
    require_steps,
    time_dtype,
)
from probeflow_eval.solvers._registry import register_solver


def _is_plain_cpu_float(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and t.dtype == torch.float32 and not t.requires_grad


class ProbeMixin:
    """The probe and the integration after it, shared by every solver that picks N from the probe's S.

    A subclass is a frozen Solver dataclass with ``probe_dt``, ``n_min`` (N == n_min finishes from the probe)
    and ``batch`` options, and a ``steps_for(S) -> N`` method; this mixin does the rest.
    """

    @property
    def batch_rule(self) -> str:
        return self.batch  # "per_sample" or "min" (one N for the batch, by design)

    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput:
        b, pdt = x0.shape[0], self.probe_dt
        v_start = self._eval(velocity, x0, self._time(0.0, x0), cond)
        x_probe = torch.add(x0, v_start, alpha=pdt)
        v_probe = self._eval(velocity, x_probe, self._time(pdt, x0), cond)
        sim = F.cosine_similarity(v_start.reshape(b, -1), v_probe.reshape(b, -1), dim=1)

        sims = sim.tolist()  # the one host sync: N is decided here
        if any(math.isnan(s) for s in sims):
            bad = sum(math.isnan(s) for s in sims)
            when = "0" if not bool(torch.isfinite(v_start).all()) else str(pdt)
            raise NonFiniteVelocityError(f"{self.name}: velocity returned NaN/inf at t={when} for {bad} of {b} samples")
        n = [self.steps_for(s) for s in sims] if self.batch == "per_sample" else [self.steps_for(min(sims))] * b
        nfe = [2 if k == self.n_min else k + 1 for k in n]
        x1, calls = self._integrate(velocity, x0, cond, v_start, x_probe, v_probe, n)
        nfe_steps = torch.tensor([nfe, n], dtype=torch.int64)  # one small tensor: bookkeeping is hot at B=1
        return SolverOutput(
            x1=x1,
            nfe=nfe_steps[0],
            steps=nfe_steps[1],
            similarity=sim if _is_plain_cpu_float(sim) else sim.detach().to(device="cpu", dtype=torch.float32),
            calls=calls,
        )

    def _integrate(self, velocity, x0, cond, v_start, x_probe, v_probe, n: list[int]) -> tuple[torch.Tensor, int]:
        """Finish every sample given its N; returns x1 in the input order and the sequential call count."""
        b, n_min, pdt = x0.shape[0], self.n_min, self.probe_dt
        if all(k == n_min for k in n):
            return torch.add(x_probe, v_probe, alpha=1.0 - pdt), 2
        if all(k == n[0] for k in n):  # one shared grid (always at B=1): plain Euler, scalar step
            dt = 1.0 / n[0]
            x = torch.add(x0, v_start, alpha=dt)
            for i in range(1, n[0]):
                x = torch.add(x, self._eval(velocity, x, self._time(i * dt, x), cond), alpha=dt)
            return x, n[0] + 1
        # mixed N: reorder by N, descending, so the samples still integrating are always a prefix
        order = sorted(range(b), key=lambda i: -n[i])
        n = [n[i] for i in order]
        perm = torch.tensor(order, device=x0.device)
        x0, v_start, x_probe, v_probe = (t.index_select(0, perm) for t in (x0, v_start, x_probe, v_probe))
        cond = _tree.take(cond, perm)

        restart = sum(k > n_min for k in n)  # the prefix that does not finish from the probe
        shape = (-1,) + (1,) * (x0.ndim - 1)
        n_dev = torch.tensor(n[:restart], dtype=time_dtype(x0), device=x0.device)
        dt = n_dev.reciprocal()
        x = torch.addcmul(x0[:restart], v_start[:restart], dt.view(shape))
        done = [torch.add(x_probe[restart:], v_probe[restart:], alpha=1.0 - pdt)] if restart < b else []
        active, active_cond, calls = restart, _tree.head(cond, restart), 2
        for i in range(1, max(n)):
            k = sum(m > i for m in n[:restart])  # restarted samples with step i still to take
            if k < active:
                done.append(x[k:])
                x, active, active_cond = x[:k], k, _tree.head(cond, k)
            # each row's time i / N as a sample alone gets it (i * (1 / N) in double, then cast), so a row's
            # result does not depend on the batch it is solved in (run --batch)
            t = torch.tensor([i * (1.0 / m) for m in n[:k]], dtype=time_dtype(x), device=x.device)
            v = self._eval(velocity, x, t, active_cond)
            x = torch.addcmul(x, v, dt[:k].view(shape))
            calls += 1
        done.append(x)
        x1 = torch.cat(done[::-1]) if len(done) > 1 else done[0]  # back to descending-N row order
        return x1.index_select(0, torch.argsort(perm)), calls


@register_solver("probeflow")
@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeFlowSolver(ProbeMixin, Solver):
    """ProbeFlow (Algorithm 1): a lookahead linearity probe picks each sample's Euler step count.

    Per sample: ``v_start = v(x0, 0)``, ``x_probe = x0 + probe_dt * v_start``, ``v_probe = v(x_probe, probe_dt)``,
    ``S = cos(v_start, v_probe)`` over the whole flattened sample, and
    ``N = clip(n_min + floor((1 - S) / epsilon) * n_step, n_min, n_max)``.
    If ``N == n_min`` the sample finishes from the probe, ``x1 = x_probe + (1 - probe_dt) * v_probe``
    (NFE 2). Otherwise it restarts on a uniform grid of N Euler steps that reuses ``v_start`` for its first
    step (NFE N + 1).

    Batching (``batch=per_sample``, the default): every sample gets its own N and the same result as solving
    it alone. After the probe the samples are ordered by N (descending, on the device), so the samples still
    integrating are always a prefix of the batch; each later call evaluates only that prefix, finished
    samples cost nothing, and the number of sequential calls is ``max N + 1``. There is exactly one host
    sync, where S is read to decide N (plus the end-of-solve finiteness check unless ``check_finite=false``).

    ``batch=min`` is the authors' released code (Evo-1 ``get_action``; with ``n_max=20`` as they ship it):
    one N for the whole batch, from the smallest S in it, so every sample takes the steps of the least
    linear one (NFE N + 1 each, or 2 if that N is n_min). ``similarity`` still reports each sample's own S.
    At batch 1 the two modes are the same solver.
    """

    epsilon: float = option(0.008, "tolerance on 1 - S per step increment (smaller: more steps)")
    probe_dt: float = option(0.5, "length of the Euler probe step, in (0, 1)")
    n_min: int = option(2, "fewest steps; N == n_min finishes from the probe")
    n_max: int = option(10, "most steps")
    n_step: int = option(2, "step increment dN per epsilon of 1 - S")
    batch: str = option(
        "per_sample",
        "per_sample: each sample its own N; min: one N for all, from the batch's smallest S",
        omit_default=True,  # added after results were stored: the default's canonical spec stays as it was
    )

    def __post_init__(self) -> None:
        require(self.epsilon > 0, self.name, "epsilon must be > 0", self.epsilon)
        require(0 < self.probe_dt < 1, self.name, "probe_dt must be in (0, 1)", self.probe_dt)
        require(self.n_min >= 2, self.name, "n_min must be >= 2 (the probe already costs two evaluations)", self.n_min)
        require(self.n_min <= self.n_max, self.name, f"n_max must be >= n_min={self.n_min}", self.n_max)
        require_steps(self.n_max, self.name, "n_max", low=2)
        require(self.n_step >= 1, self.name, "n_step must be >= 1", self.n_step)
        require(self.batch in ("per_sample", "min"), self.name, "batch must be 'per_sample' or 'min'", self.batch)

    def steps_for(self, similarity: float) -> int:
        """N for one probe similarity S (the paper's scaling function)."""
        n = self.n_min + math.floor((1.0 - similarity) / self.epsilon) * self.n_step
        return min(max(n, self.n_min), self.n_max)
