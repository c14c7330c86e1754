"""The one interface a flow-matching model needs to be wrapped by :class:`~probeflow_eval.policies.FlowPolicy`."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from probeflow_eval.core._tree import Cond


@runtime_checkable
class FlowModel(Protocol):
    """A flow-matching action model: an observation encoder plus a velocity field over action chunks.

    ``encode(obs)`` runs once per chunk; ``velocity(x, t, cond)`` runs once per solver step, with ``x`` the
    (normalised) action chunk ``[B, horizon, action_dim]`` and ``t`` a float tensor ``[B]``
    (0 = noise, 1 = action). Solvers may call ``velocity`` on a prefix or a reordering of the batch, with
    ``cond`` sliced to match, so rows of ``cond`` must stay independent.
    """

    horizon: int
    action_dim: int

    def encode(self, obs: dict[str, torch.Tensor]) -> Cond: ...

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor: ...
