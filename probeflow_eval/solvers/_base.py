"""What every solver shares: the output record, typed options, input checks and the finiteness guard."""

from __future__ import annotations

import abc
import dataclasses
import math
import typing
from collections.abc import Callable
from typing import Any, ClassVar

import torch

from probeflow_eval.core import _tree
from probeflow_eval.core.errors import PolicyFailure

#: ``velocity(x, t, cond) -> v``: ``x`` is ``[b, ...]``, ``t`` a float tensor ``[b]`` (0 = noise, 1 = action).
Velocity = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]


#: The most velocity evaluations (steps) any solver option may ask for per chunk: 20x Euler-50, and 5x the
#: fidelity reference Euler-200. Beyond it a "step count" is a typo that would never finish a chunk.
MAX_STEPS = 1000


class NonFiniteVelocityError(FloatingPointError, PolicyFailure):
    """The velocity field returned NaN or inf; no actions are returned (the policy's failure, not an error)."""


@dataclasses.dataclass(frozen=True)
class SolverOutput:
    """Result of one batched solve.

    Bookkeeping tensors live on the CPU, so reading them never waits on the accelerator.
    """

    x1: torch.Tensor  #: the solution at t = 1, same shape/dtype/device as x0
    nfe: torch.Tensor  #: int64 [B]: velocity evaluations each sample needed
    steps: torch.Tensor  #: int64 [B]: integration steps N each sample used
    similarity: torch.Tensor  #: float32 [B]: ProbeFlow's probe cosine similarity S, NaN without a probe
    calls: int  #: sequential velocity calls (the latency-critical path; rows per call vary)


def option(default: Any, doc: str, *, omit_default: bool = False) -> Any:
    """A typed solver option: a dataclass field with a default and one line of help.

    ``omit_default=True`` leaves the option out of :attr:`Solver.spec` while it has its default, so adding an
    option to a solver does not change the canonical spec (the key of stored results) of its existing uses.
    """
    return dataclasses.field(default=default, metadata={"doc": doc, "omit_default": omit_default})


@dataclasses.dataclass(frozen=True)
class OptionInfo:
    name: str
    type: Any  #: a class (int, float, bool, str) or tuple[X, ...]
    default: Any
    doc: str
    omit_default: bool = False  #: left out of the spec while at its default

    @property
    def type_name(self) -> str:
        return str(self.type) if typing.get_origin(self.type) else self.type.__name__  # tuple[float, ...]

    @property
    def default_text(self) -> str:
        """The default as it is written in a spec string."""
        return format_value(self.default)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Solver(abc.ABC):
    """Integrates ``dx/dt = velocity(x, t, cond)`` from t = 0 (noise) to t = 1 (action).

    Subclasses are frozen keyword-only dataclasses whose fields are the solver's options, validated in
    ``__post_init__``; they implement :meth:`_solve`. Register them with ``@register_solver("name")``.
    """

    name: ClassVar[str] = ""
    #: global convergence order on smooth fields as its steps shrink (None: no such order, e.g. adaptive)
    order: ClassVar[int | None] = None
    #: step counts from which ``order`` shows (the registry's order test halves the step from these): solvers whose
    #: endpoint steps are long in their own variable (log-SNR multistep solvers) reach it later
    order_steps: ClassVar[tuple[int, ...]] = (8, 16, 32)

    check_finite: bool = option(
        True, "raise if the actions are NaN/inf (one host sync at the end of a solve)", omit_default=True
    )

    @property
    def batch_rule(self) -> str:
        """How the rows of one solve depend on each other: ``"per_sample"`` (each row's result is what it gets
        alone), ``"shared"`` (one ODE state for the batch, for speed: a batched evaluation solves each episode
        alone) or ``"min"`` (coupled by design, ProbeFlow ``batch=min``: solved together, and said so)."""
        return "per_sample"

    # ---------------------------------------------------------------- public
    def solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any = None) -> SolverOutput:
        """Solve a batch: every sample gets its own schedule where the solver is adaptive."""
        if not isinstance(x0, torch.Tensor) or not x0.is_floating_point() or x0.ndim < 1 or x0.shape[0] < 1:
            got = f"{type(x0).__name__} {tuple(x0.shape)} {x0.dtype}" if isinstance(x0, torch.Tensor) else repr(x0)
            raise ValueError(f"x0 must be a floating-point tensor [batch, ...] with batch >= 1, got {got}")
        _tree.check_batch(cond, x0.shape[0])
        out = self._solve(velocity, x0, cond)
        x1 = out.x1 if out.x1.dtype == x0.dtype else out.x1.to(x0.dtype)
        # The sum is non-finite iff an element is (or it overflows, which the exact check then rules out);
        # one reduction instead of isfinite + all, since this runs on every solve.
        if self.check_finite and not math.isfinite(float(x1.sum())) and not bool(torch.isfinite(x1).all()):
            self._raise_non_finite(velocity, x0, cond)
        return dataclasses.replace(out, x1=x1) if x1 is not out.x1 else out

    @property
    def spec(self) -> str:
        """Canonical spec string that :func:`make_solver` turns back into an equal solver."""
        values = [(info, getattr(self, info.name)) for info in self.options()]
        parts = [f"{o.name}={format_value(v)}" for o, v in values if not (o.omit_default and v == o.default)]
        return f"{self.name}:{','.join(parts)}" if parts else self.name

    @classmethod
    def options(cls) -> list[OptionInfo]:
        """The solver's own options first, then the shared ones."""
        fields = [f for f in dataclasses.fields(cls) if f.init]
        own = [f for f in fields if f.name != "check_finite"] + [f for f in fields if f.name == "check_finite"]
        hints = _resolved_types(cls)
        meta = [(f, f.metadata.get("doc", ""), f.metadata.get("omit_default", False)) for f in own]
        return [OptionInfo(f.name, hints[f.name], f.default, doc, omit) for f, doc, omit in meta]

    @classmethod
    def summary(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""

    # --------------------------------------------------------- for subclasses
    @abc.abstractmethod
    def _solve(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> SolverOutput: ...

    def _eval(self, velocity: Velocity, x: torch.Tensor, t: torch.Tensor, cond: Any) -> torch.Tensor:
        v = velocity(x, t, cond)
        if not isinstance(v, torch.Tensor) or v.shape != x.shape:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(
                f"{self.name}: velocity(x, t, cond) must return a tensor shaped like x {tuple(x.shape)}, got {got}"
            )
        return v

    @staticmethod
    def _time(value: float, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0],), value, dtype=time_dtype(x), device=x.device)

    def _fixed(self, x1: torch.Tensor, nfe: int, steps: int, calls: int) -> SolverOutput:
        """Output of a schedule shared by the whole batch."""
        b = x1.shape[0]
        return SolverOutput(
            x1=x1,
            nfe=torch.full((b,), nfe, dtype=torch.int64),
            steps=torch.full((b,), steps, dtype=torch.int64),
            similarity=torch.full((b,), math.nan, dtype=torch.float32),
            calls=calls,
        )

    def _raise_non_finite(self, velocity: Velocity, x0: torch.Tensor, cond: Any) -> None:
        """Error path only: replay the solve with a checking velocity to name the time it went wrong."""
        replay = dataclasses.replace(self, check_finite=False)
        replay._solve(checked_velocity(velocity, self.name), x0, cond)
        raise NonFiniteVelocityError(
            f"{self.name}: the solve produced non-finite actions, but a replay with per-call checks did not "
            "reproduce it (is the velocity non-deterministic?)"
        )


def checked_velocity(velocity: Velocity, solver_name: str) -> Velocity:
    """Wrap ``velocity`` so that a NaN/inf output raises :class:`NonFiniteVelocityError` naming the time."""

    def check(x: torch.Tensor, t: torch.Tensor, cond: Any) -> torch.Tensor:
        v = velocity(x, t, cond)
        bad = ~torch.isfinite(v.reshape(v.shape[0], -1)).all(dim=1)
        if bool(bad.any()):
            times = sorted({round(float(s), 6) for s in t[bad.to(t.device)].tolist()})
            raise NonFiniteVelocityError(
                f"{solver_name}: velocity returned NaN/inf at t={', '.join(map(str, times))} "
                f"for {int(bad.sum())} of {v.shape[0]} samples"
            )
        return v

    return check


def time_dtype(x: torch.Tensor) -> torch.dtype:
    """Times are float32 for half/bfloat16 states (t = 0.3 is not representable in bf16), else x's dtype."""
    return torch.promote_types(x.dtype, torch.float32)


# -------------------------------------------------------------- option types
def _resolved_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


_SCALARS = {bool: "a bool (true/false)", int: "an int", float: "a float", str: "a string"}


def _item_type(kind: Any) -> Any:
    """X for ``tuple[X, ...]`` (written X/X/... in a spec, since commas separate options), else None."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis and args[0] in _SCALARS:
        return args[0]
    return None


def _describe(kind: Any) -> str:
    item = _item_type(kind)
    if item is not None:
        return f"'/'-separated values, each {_SCALARS[item]} (e.g. 0/0.5/1)"
    return _SCALARS.get(kind, getattr(kind, "__name__", str(kind)))


def coerce_option(solver: str, info: OptionInfo, value: Any) -> Any:
    """Turn a spec-string or keyword value into the option's type, or say what was expected."""
    try:
        return _coerce(info.type, value)
    except (TypeError, ValueError):
        expected = _describe(info.type)
        raise ValueError(f"option {info.name!r} of solver {solver!r} expects {expected}, got {value!r}") from None


def _coerce(kind: Any, value: Any) -> Any:
    """``value`` as ``kind``; TypeError or ValueError where it is not one."""
    item = _item_type(kind)
    if item is not None:
        if isinstance(value, str):
            value = value.split("/")
        if not isinstance(value, (tuple, list)):
            raise TypeError(value)
        return tuple(_coerce(item, v) for v in value)
    if isinstance(value, str):
        text = value.strip()
        if kind is bool:
            lowered = text.lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError(value)
        if kind in (int, float, str):
            return kind(text)
        raise TypeError(value)
    if isinstance(value, bool):  # bool is an int subclass; True is never a step count
        if kind is bool:
            return value
        raise TypeError(value)
    if kind is int and isinstance(value, int):
        return value
    if kind is float and isinstance(value, (int, float)):
        return float(value)
    raise TypeError(value)


def format_value(value: Any) -> str:
    """An option value as a spec writes it; :func:`coerce_option` reads it back to an equal value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "/".join(format_value(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


# ------------------------------------------------------------- validation
def require_steps(n: int, solver: str, name: str = "n", low: int = 1) -> None:
    """``low <= n <= MAX_STEPS``, or a ValueError that states the bound."""
    require(low <= n <= MAX_STEPS, solver, f"{name} (steps) must be in {low}..{MAX_STEPS}", n)


def require(condition: bool, solver: str, what: str, got: Any) -> None:
    if not condition:
        raise ValueError(f"{solver}: {what}, got {got!r}")
