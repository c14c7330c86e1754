"""Reference flow models: an observation encoder plus a velocity head, each built from a JSON-able config.

Heads are registered by name in :data:`ARCHITECTURES` (``film_mlp``, ``dit``); a new head is one class with a
``Config`` dataclass, a ``config_for`` recipe and ``@register_architecture("name")``. Encoders are picked by
:class:`EncoderConfig`: ``pixels=False`` gives :class:`StateEncoder`, ``pixels=True`` :class:`ImageEncoder`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import typing
from collections.abc import Iterator
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from probeflow_eval.core.registry import Registry

ARCHITECTURES: Registry[type[Head]] = Registry("architecture")


def register_architecture(name: str):
    def add(cls: type[Head]) -> type[Head]:
        cls.name = name
        return ARCHITECTURES.register(name)(cls)

    return add


# ------------------------------------------------------------------ configs
def _check(condition: bool, what: str, got: Any) -> None:
    if not condition:
        raise ValueError(f"{what}, got {got!r}")


def _positive_ints(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        _check(
            isinstance(value, int) and not isinstance(value, bool) and value >= 1, f"{name} must be an int >= 1", value
        )


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from its ``dataclasses.asdict`` form (lists back to tuples)."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__} must be a JSON object, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; expected some of: {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    values = {
        k: tuple(v) if isinstance(v, list) and typing.get_origin(hints[k]) is tuple else v for k, v in data.items()
    }
    return cls(**values)


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """Observation encoder: an MLP over the normalised state, a task embedding, optionally a conv net on pixels."""

    state_dim: int
    cond_dim: int = 256  #: size of the cond vector handed to the head
    hidden: int = 256
    layers: int = 2
    n_tasks: int = 0  #: > 0: a learned task embedding looked up by obs["task_index"] (use_task_id)
    task_dim: int = 32
    pixels: bool = False  #: True: also encode obs["pixels"] (uint8 [B, H, W, 3]) with a small conv net
    image_size: int = 64  #: the side of the square images the model expects (for warmup and checks)
    conv_channels: tuple[int, ...] = (32, 64, 128)

    def __post_init__(self) -> None:
        _positive_ints(self, "state_dim", "cond_dim", "hidden", "layers", "task_dim", "image_size")
        _check(isinstance(self.n_tasks, int) and self.n_tasks >= 0, "n_tasks must be an int >= 0", self.n_tasks)
        _check(isinstance(self.pixels, bool), "pixels must be a bool", self.pixels)
        _check(
            len(self.conv_channels) >= 1 and all(isinstance(c, int) and c >= 1 for c in self.conv_channels),
            "conv_channels must be a non-empty tuple of ints >= 1",
            self.conv_channels,
        )


@dataclasses.dataclass(frozen=True)
class FiLMMLPConfig:
    horizon: int = 16
    action_dim: int = 4
    cond_dim: int = 256
    width: int = 256
    blocks: int = 4
    time_dim: int = 128  #: sinusoidal embedding size of t

    def __post_init__(self) -> None:
        _positive_ints(self, "horizon", "action_dim", "cond_dim", "width", "blocks", "time_dim")
        _check(self.time_dim % 2 == 0, "time_dim must be even", self.time_dim)


@dataclasses.dataclass(frozen=True)
class DiTConfig:
    """Default: a small DiT for tests. :meth:`paper` gives the 8 x 1024, horizon-50 action head."""

    horizon: int = 16
    action_dim: int = 4
    cond_dim: int = 128
    width: int = 128
    layers: int = 2
    heads: int = 4
    mlp_ratio: float = 4.0
    time_dim: int = 256

    def __post_init__(self) -> None:
        _positive_ints(self, "horizon", "action_dim", "cond_dim", "width", "layers", "heads", "time_dim")
        _check(self.width % self.heads == 0, f"width must be divisible by heads={self.heads}", self.width)
        _check(self.time_dim % 2 == 0, "time_dim must be even", self.time_dim)
        _check(self.mlp_ratio > 0, "mlp_ratio must be > 0", self.mlp_ratio)

    @classmethod
    def paper(cls, action_dim: int = 4, cond_dim: int = 1024) -> DiTConfig:
        return cls(horizon=50, action_dim=action_dim, cond_dim=cond_dim, width=1024, layers=8, heads=16)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a :class:`ReferenceFlowModel` (stored in a checkpoint's config.json)."""

    arch: str
    encoder: EncoderConfig
    head: Any  #: the architecture's ``Config`` dataclass

    def __post_init__(self) -> None:
        head_cls = ARCHITECTURES.get(self.arch)
        _check(
            isinstance(self.head, head_cls.Config),
            f"head of arch {self.arch!r} must be a {head_cls.Config.__name__}",
            self.head,
        )
        _check(
            self.head.cond_dim == self.encoder.cond_dim,
            f"head.cond_dim must equal encoder.cond_dim={self.encoder.cond_dim}",
            self.head.cond_dim,
        )

    def to_dict(self) -> dict[str, Any]:
        return {"arch": self.arch, "encoder": dataclasses.asdict(self.encoder), "head": dataclasses.asdict(self.head)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        if not isinstance(data, dict) or set(data) != {"arch", "encoder", "head"}:
            raise ValueError(f"model config must have exactly the keys arch, encoder, head, got {data!r}")
        head_cls = ARCHITECTURES.get(data["arch"])
        return cls(
            data["arch"],
            config_from_dict(EncoderConfig, data["encoder"]),
            config_from_dict(head_cls.Config, data["head"]),
        )


# ----------------------------------------------------------------- layers
_ROW_INVARIANT = [True]


@contextlib.contextmanager
def batch_kernels() -> Iterator[None]:
    """Inside: :class:`RowLinear` uses torch's matrix-matrix kernel, about 3x faster on large offline batches
    (``fidelity`` and ``calibrate`` solve thousands of chunks at once), where a row's result may then move by
    float32 rounding (~1e-6) with its batch. Closed-loop runs never enter it."""
    _ROW_INVARIANT[0] = False
    try:
        yield
    finally:
        _ROW_INVARIANT[0] = True


class RowLinear(nn.Linear):
    """``nn.Linear`` whose result for a row does not depend on how many rows are in the batch.

    For a 2-d input torch computes one row with a matrix-vector kernel and several with a matrix-matrix one, whose
    float32 sums round differently (by ~1e-6), so an episode's actions would depend on which other episodes
    shared its batch. Here a 2-d input is multiplied row by row in one ``baddbmm`` (a batch of 1-row products,
    the same arithmetic as a batch of one), so a batched evaluation (``run --batch``) gives every episode the
    result it gets alone, and batch 1 is unchanged. Inputs with more dims (a chunk's ``[B, H, width]``) already
    run one matrix-matrix product per row block. Same parameters and state dict as ``nn.Linear``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 2 or x.shape[0] == 1 or not _ROW_INVARIANT[0]:
            return super().forward(x)
        rows, weight = x.shape[0], self.weight.t().expand(x.shape[0], -1, -1)
        if self.bias is None:
            return torch.bmm(x[:, None], weight)[:, 0]
        return torch.baddbmm(self.bias.expand(rows, 1, -1), x[:, None], weight)[:, 0]


# ----------------------------------------------------------------- encoders
def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
        layers.append(RowLinear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


class StateEncoder(nn.Module):
    """MLP over the normalised state (plus a learned task embedding when ``n_tasks > 0``) -> cond [B, C]."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.task_embedding = nn.Embedding(c.n_tasks, c.task_dim) if c.n_tasks else None
        extra = c.task_dim if c.n_tasks else 0
        self.mlp = _mlp([c.state_dim + extra] + [c.hidden] * c.layers + [c.cond_dim])

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        state = obs["state"]
        if state.ndim != 2 or state.shape[1] != self.config.state_dim:
            raise ValueError(f"obs['state'] must be [B, {self.config.state_dim}], got {tuple(state.shape)}")
        if self.task_embedding is None:
            return state
        index = obs.get("task_index")
        if index is None:
            raise ValueError("this model conditions on the task: obs needs 'task_index' (int64 [B])")
        if bool((index < 0).any() or (index >= self.config.n_tasks).any()):
            raise ValueError(f"obs['task_index'] must be in [0, {self.config.n_tasks}), got {index.tolist()}")
        return torch.cat([state, self.task_embedding(index)], dim=1)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.mlp(self.features(obs))


class ImageEncoder(nn.Module):
    """Small strided conv net over ``pixels`` (uint8 [B, H, W, 3] -> /255), fused with the state features."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.state = StateEncoder(config)
        convs: list[nn.Module] = []
        channels = (3,) + config.conv_channels
        for a, b in zip(channels, channels[1:]):
            convs += [nn.Conv2d(a, b, kernel_size=3, stride=2, padding=1), nn.GroupNorm(min(8, b), b), nn.SiLU()]
        self.conv = nn.Sequential(*convs, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.fuse = _mlp([config.cond_dim + channels[-1], config.hidden, config.cond_dim])

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        pixels = obs.get("pixels")
        if pixels is None or pixels.ndim != 4 or pixels.shape[-1] != 3 or pixels.dtype != torch.uint8:
            got = None if pixels is None else f"{tuple(pixels.shape)} {pixels.dtype}"
            raise ValueError(f"this model needs obs['pixels'] as uint8 [B, H, W, 3], got {got}")
        image = pixels.permute(0, 3, 1, 2).float().div_(255)
        return self.fuse(torch.cat([self.state(obs), self.conv(image)], dim=1))


def build_encoder(config: EncoderConfig) -> nn.Module:
    return ImageEncoder(config) if config.pixels else StateEncoder(config)


# -------------------------------------------------------------------- heads
def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of t in [0, 1] (scaled by 1000, as for diffusion timesteps) -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=1)


class Head(nn.Module):
    """A velocity head: ``forward(x [B, H, A], t [B], cond [B, C]) -> v [B, H, A]``."""

    name: ClassVar[str] = ""
    Config: ClassVar[type]

    @classmethod
    def config_for(cls, *, horizon: int, action_dim: int, cond_dim: int, width: int, blocks: int) -> Any:
        """The head's config from the few knobs TrainConfig exposes."""
        raise NotImplementedError


class _FiLMBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1, self.fc2 = RowLinear(width, width), RowLinear(width, width)
        self.film = RowLinear(width, 2 * width)
        nn.init.zeros_(self.film.weight)  # starts as the identity modulation
        nn.init.zeros_(self.film.bias)

    def forward(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(c).chunk(2, dim=1)
        y = self.fc1(self.norm(h)) * (1 + scale) + shift
        return h + self.fc2(F.silu(y))


@register_architecture("film_mlp")
class FiLMMLPHead(Head):
    """Residual MLP over the flattened chunk, each block FiLM-modulated by (t embedding + cond). CPU default."""

    Config = FiLMMLPConfig

    def __init__(self, config: FiLMMLPConfig) -> None:
        super().__init__()
        self.config = c = config
        flat = c.horizon * c.action_dim
        self.inp = RowLinear(flat, c.width)
        self.time = _mlp([c.time_dim, c.width, c.width])
        self.cond = RowLinear(c.cond_dim, c.width)
        self.blocks = nn.ModuleList(_FiLMBlock(c.width) for _ in range(c.blocks))
        self.out_norm = nn.LayerNorm(c.width)
        self.out = RowLinear(c.width, flat)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    @classmethod
    def config_for(cls, *, horizon, action_dim, cond_dim, width, blocks) -> FiLMMLPConfig:
        return FiLMMLPConfig(horizon=horizon, action_dim=action_dim, cond_dim=cond_dim, width=width, blocks=blocks)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = F.silu(self.time(timestep_embedding(t, self.config.time_dim).to(x.dtype)) + self.cond(cond))
        h = self.inp(x.flatten(1))
        for block in self.blocks:
            h = block(h, c)
        return self.out(self.out_norm(h)).view_as(x)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class _DiTBlock(nn.Module):
    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv, self.proj = RowLinear(width, 3 * width), RowLinear(width, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(RowLinear(width, hidden), nn.GELU(approximate="tanh"), RowLinear(hidden, width))
        self.ada = RowLinear(width, 6 * width)
        nn.init.zeros_(self.ada.weight)  # adaLN-Zero: every block starts as the identity
        nn.init.zeros_(self.ada.bias)

    def forward(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c).chunk(6, dim=1)
        b, n, w = h.shape
        q, k, v = (
            self.qkv(_modulate(self.norm1(h), shift1, scale1)).view(b, n, 3, self.heads, w // self.heads).unbind(2)
        )
        attn = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        h = h + gate1[:, None] * self.proj(attn.transpose(1, 2).reshape(b, n, w))
        return h + gate2[:, None] * self.mlp(_modulate(self.norm2(h), shift2, scale2))


@register_architecture("dit")
class DiTHead(Head):
    """Diffusion Transformer over the horizon steps as tokens, adaLN-Zero conditioned on (t embedding + cond)."""

    Config = DiTConfig

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.config = c = config
        self.inp = RowLinear(c.action_dim, c.width)
        self.pos = nn.Parameter(torch.randn(1, c.horizon, c.width) * 0.02)
        self.time = _mlp([c.time_dim, c.width, c.width])
        self.cond = RowLinear(c.cond_dim, c.width)
        self.blocks = nn.ModuleList(_DiTBlock(c.width, c.heads, c.mlp_ratio) for _ in range(c.layers))
        self.out_norm = nn.LayerNorm(c.width, elementwise_affine=False, eps=1e-6)
        self.out_ada = RowLinear(c.width, 2 * c.width)
        self.out = RowLinear(c.width, c.action_dim)
        for layer in (self.out_ada, self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    @classmethod
    def config_for(cls, *, horizon, action_dim, cond_dim, width, blocks) -> DiTConfig:
        heads = max(1, width // 64)  # heads of about 64 channels
        if width % heads:
            raise ValueError(f"dit: width must be divisible by width // 64 = {heads} attention heads, got {width}")
        return DiTConfig(
            horizon=horizon, action_dim=action_dim, cond_dim=cond_dim, width=width, layers=blocks, heads=heads
        )

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = F.silu(self.time(timestep_embedding(t, self.config.time_dim).to(x.dtype)) + self.cond(cond))
        h = self.inp(x) + self.pos
        for block in self.blocks:
            h = block(h, c)
        shift, scale = self.out_ada(c).chunk(2, dim=1)
        return self.out(_modulate(self.out_norm(h), shift, scale))


# -------------------------------------------------------------------- model
class ReferenceFlowModel(nn.Module):
    """Encoder + velocity head; satisfies :class:`~probeflow_eval.policies.FlowModel`."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = build_encoder(config.encoder)
        self.head = ARCHITECTURES.get(config.arch)(config.head)
        self.horizon: int = config.head.horizon
        self.action_dim: int = config.head.action_dim
        self.state_dim: int = config.encoder.state_dim
        #: read by FlowPolicy to fail early when no task is set
        self.requires_task_index: bool = config.encoder.n_tasks > 0

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.encoder(obs)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(f"x must be [B, {self.horizon}, {self.action_dim}], got {tuple(x.shape)}")
        return self.head(x, t, cond)

    def example_obs(self, batch: int = 1) -> dict[str, torch.Tensor]:
        """A zero observation of the right shapes (for warmup and latency runs)."""
        device = next(self.parameters()).device
        obs = {"state": torch.zeros(batch, self.state_dim, device=device)}
        if self.config.encoder.pixels:
            size = self.config.encoder.image_size
            obs["pixels"] = torch.zeros(batch, size, size, 3, dtype=torch.uint8, device=device)
        if self.requires_task_index:
            obs["task_index"] = torch.zeros(batch, dtype=torch.int64, device=device)
        return obs


def build_model(config: ModelConfig) -> ReferenceFlowModel:
    return ReferenceFlowModel(config)


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
