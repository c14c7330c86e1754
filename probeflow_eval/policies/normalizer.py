"""State standardisation and action scaling to [-1, 1], fitted on the training data and stored in checkpoints."""

from __future__ import annotations

import dataclasses

import torch

#: A state dim that barely moves is not blown up into noise.
STD_FLOOR = 1e-2
#: A constant action dim maps to 0 instead of dividing by zero.
RANGE_FLOOR = 1e-6

_FIELDS = ("state_mean", "state_std", "action_min", "action_max")


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """``state -> (state - mean) / std``; ``action`` in ``[min, max]`` per dim ``<-> [-1, 1]``."""

    state_mean: torch.Tensor  #: float32 [S]
    state_std: torch.Tensor  #: float32 [S], floored at STD_FLOOR
    action_min: torch.Tensor  #: float32 [A]
    action_max: torch.Tensor  #: float32 [A]

    def __post_init__(self) -> None:
        s, a = self.state_mean.shape, self.action_min.shape
        if len(s) != 1 or self.state_std.shape != s or len(a) != 1 or self.action_max.shape != a:
            shapes = {f: tuple(getattr(self, f).shape) for f in _FIELDS}
            raise ValueError(f"normalizer tensors must be 1-D, state [S] and action [A], got {shapes}")

    @classmethod
    def fit(cls, states: torch.Tensor, actions: torch.Tensor) -> Normalizer:
        """From training states ``[N, S]`` and actions ``[N, A]``."""
        states, actions = states.double(), actions.double()
        return cls(
            state_mean=states.mean(0).float(),
            state_std=states.std(0, correction=0).clamp_min(STD_FLOOR).float(),
            action_min=actions.amin(0).float(),
            action_max=actions.amax(0).float(),
        )

    @classmethod
    def identity(cls, state_dim: int, action_dim: int) -> Normalizer:
        return cls(torch.zeros(state_dim), torch.ones(state_dim), -torch.ones(action_dim), torch.ones(action_dim))

    @property
    def state_dim(self) -> int:
        return self.state_mean.shape[0]

    @property
    def action_dim(self) -> int:
        return self.action_min.shape[0]

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        center, half = self._action_affine()
        return (action - center) / half

    def unnormalize_action(self, x: torch.Tensor) -> torch.Tensor:
        center, half = self._action_affine()
        return x * half + center

    def _action_affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        center = (self.action_max + self.action_min) / 2
        half = ((self.action_max - self.action_min) / 2).clamp_min(RANGE_FLOOR)
        return center, half

    def to(self, device: torch.device | str) -> Normalizer:
        return Normalizer(**{f: getattr(self, f).to(device) for f in _FIELDS})

    def tensors(self, prefix: str = "normalizer.") -> dict[str, torch.Tensor]:
        return {prefix + f: getattr(self, f).detach().cpu().contiguous() for f in _FIELDS}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], prefix: str = "normalizer.") -> Normalizer:
        missing = [prefix + f for f in _FIELDS if prefix + f not in tensors]
        if missing:
            raise ValueError(f"normalizer tensors missing: {', '.join(missing)}")
        return cls(**{f: tensors[prefix + f].float() for f in _FIELDS})
