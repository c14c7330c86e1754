"""Where each LeRobot flow-matching policy splits into a prefix (once per chunk) and a velocity (once per step).

LeRobot's samplers run the prefix (images, language, state, the VLM pass that fills a KV cache) and then loop
``denoise_step`` under their own Euler. A hook does the same two halves as separate calls, with LeRobot's own
methods, so any solver of this project can drive the loop:

- ``prefix(batch) -> cond``: ``batch`` is what LeRobot's pre-processor returns; ``cond`` holds batch-first
  tensors only (the KV cache as per-layer ``(keys, values)`` pairs), so solvers can slice and reorder rows.
- ``velocity(x, t, cond)`` in this project's convention (t = 0 noise, t = 1 action). SmolVLA, pi0 and pi05
  integrate from noise at tau = 1 to actions at tau = 0, so ``v(x, t) = -denoise_step(x, tau=1 - t)``;
  multi_task_dit already runs noise t = 0 to action t = 1.
- ``decode(x1)``: the model's own un-padding / slicing of the solved chunk, before LeRobot's post-processor.

These mirror ``sample_actions`` of lerobot 0.7.1 (pinned in ``make lerobot``); ``tests/lerobot`` checks
``euler:n=10`` through them against LeRobot's own ``predict_action_chunk`` on the same noise.
"""

from __future__ import annotations

from typing import Any

import torch

#: LeRobot policy type -> its hook class (filled by ``_hook``); every one integrates a flow-matching ODE.
FLOW_MATCHING_TYPES = ("smolvla", "pi0", "pi05", "multi_task_dit")


class SmolVLAHook:
    """SmolVLA: its ``denoise_step`` appends the suffix K/V to a ``DynamicCache`` and crops it back in place,
    so every velocity call gets a fresh cache built from the (sliced) prefix tensors."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.model = policy, policy.model
        self.noise_dim = policy.config.max_action_dim
        self.action_dim = policy.config.action_feature.shape[0]

    def prefix(self, batch: dict[str, Any]) -> dict[str, Any]:
        from lerobot.policies.common.vla_utils import make_att_2d_masks
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        p, m = self.policy, self.model
        batch = p._prepare_batch(batch)
        images, img_masks = p.prepare_images(batch)
        state = p.prepare_state(batch)
        embs, pad_masks, att_masks = m.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state=state
        )
        _, cache = m.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=m.config.use_cache,
        )
        return {"pad_masks": pad_masks, "kv": _kv_pairs(cache)}

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: dict[str, Any]) -> torch.Tensor:
        from transformers import DynamicCache

        cache = DynamicCache(cond["kv"]) if cond["kv"] is not None else None  # copies: the step mutates it
        v = self.model.denoise_step(
            prefix_pad_masks=cond["pad_masks"], past_key_values=cache, x_t=x, timestep=(1.0 - t).to(torch.float32)
        )
        return -v

    def decode(self, x1: torch.Tensor) -> torch.Tensor:
        return x1[:, :, : self.action_dim]


class PI0Hook:
    """pi0: the prefix is images + language (the state enters the suffix); ``denoise_step`` clones the cache."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.model = policy, policy.model
        self.noise_dim = policy.config.max_action_dim
        self.action_dim = policy.config.output_features["action"].shape[0]

    def _inputs(self, batch: dict[str, Any]) -> tuple[list, list, Any, Any, dict[str, Any]]:
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        images, img_masks = self.policy._preprocess_images(batch)
        extra = {"state": self.policy.prepare_state(batch)}
        return images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], extra

    def _embed(self, images: list, img_masks: list, tokens: Any, masks: Any, extra: dict[str, Any]) -> tuple:
        return self.model.embed_prefix(images, img_masks, tokens, masks)

    def _masks_4d(self, att_2d: torch.Tensor, embs: torch.Tensor) -> torch.Tensor:
        from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

        return prepare_attention_masks_4d(att_2d)

    def prefix(self, batch: dict[str, Any]) -> dict[str, Any]:
        from lerobot.policies.common.vla_utils import make_att_2d_masks

        m = self.model
        images, img_masks, tokens, masks, extra = self._inputs(batch)
        embs, pad_masks, att_masks = self._embed(images, img_masks, tokens, masks, extra)
        att_4d = self._masks_4d(make_att_2d_masks(pad_masks, att_masks), embs)
        m.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # as LeRobot
        _, cache = m.paligemma_with_expert.forward(
            attention_mask=att_4d,
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
        )
        cond = {"pad_masks": pad_masks, "kv": _kv_pairs(cache)}
        if "state" in extra:
            cond["state"] = extra["state"]
        return cond

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: dict[str, Any]) -> torch.Tensor:
        # denoise_step clones whatever it is given (``clone_past_key_values`` iterates (keys, values, window)
        # triples), so the stored tensors are handed over without another copy.
        cache = tuple((k, v, None) for k, v in cond["kv"])
        kwargs = {"state": cond["state"]} if "state" in cond else {}
        v = self.model.denoise_step(
            prefix_pad_masks=cond["pad_masks"],
            past_key_values=cache,
            x_t=x,
            timestep=(1.0 - t).to(torch.float32),
            **kwargs,
        )
        return -v

    def decode(self, x1: torch.Tensor) -> torch.Tensor:
        return x1[:, :, : self.action_dim]


class PI05Hook(PI0Hook):
    """pi05: the state is tokenised into the language prefix (by its pre-processor); no state in the suffix."""

    def _inputs(self, batch: dict[str, Any]) -> tuple[list, list, Any, Any, dict[str, Any]]:
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        images, img_masks = self.policy._preprocess_images(batch)
        states, state_masks = self.policy._prepare_memory_states(batch)
        extra = {"states": states, "state_masks": state_masks}
        return images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], extra

    def _embed(self, images: list, img_masks: list, tokens: Any, masks: Any, extra: dict[str, Any]) -> tuple:
        return self.model.embed_prefix(images, img_masks, tokens, masks, extra["states"], extra["state_masks"])

    def _masks_4d(self, att_2d: torch.Tensor, embs: torch.Tensor) -> torch.Tensor:
        m = self.model
        return m._prepare_attention_masks_4d(att_2d, dtype=embs.dtype if m.use_typed_attention_masks else None)


class MultiTaskDiTHook:
    """multi_task_dit (objective ``flow_matching``): one conditioning vector from CLIP image/text features and the
    state history, then the DiT velocity; it already integrates noise t = 0 to action t = 1."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        config = policy.config
        self.noise_dim = config.action_feature.shape[0]
        self.n_obs_steps = config.n_obs_steps

    def prefix(self, batch: dict[str, Any]) -> torch.Tensor:
        from lerobot.utils.constants import OBS_IMAGES, OBS_STATE

        p = self.policy
        batch = dict(batch)
        for key in (OBS_STATE, *p.config.image_features):  # LeRobot keeps a time axis even for one step
            if key in batch and batch[key].ndim == (2 if key == OBS_STATE else 4):
                batch[key] = batch[key][:, None]
        if batch[OBS_STATE].shape[1] != self.n_obs_steps:
            raise ValueError(
                f"multi_task_dit conditions on the last {self.n_obs_steps} observations; got "
                f"{batch[OBS_STATE].shape[1]} (FlowPolicy stacks them when model.n_obs_steps > 1)"
            )
        if p.config.image_features:
            batch[OBS_IMAGES] = torch.stack([batch[k] for k in p.config.image_features], dim=-4)
        return p.observation_encoder.encode(batch)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.policy.noise_predictor(x, t.to(x.dtype), conditioning_vec=cond)

    def decode(self, x1: torch.Tensor) -> torch.Tensor:
        return x1[:, self.n_obs_steps - 1 :]  # the actions from the current observation on, as LeRobot executes


HOOKS = {"smolvla": SmolVLAHook, "pi0": PI0Hook, "pi05": PI05Hook, "multi_task_dit": MultiTaskDiTHook}


def _kv_pairs(cache: Any) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
    """A transformers ``DynamicCache`` as per-layer ``(keys, values)``, each ``[B, heads, seq, head_dim]``."""
    if cache is None:
        return None
    return [(layer.keys, layer.values) for layer in cache.layers]
