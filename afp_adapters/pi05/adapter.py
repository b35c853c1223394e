"""pi0.5 (lerobot 0.6.1) adapter: AFP on the action (suffix) tokens' attention over every camera's image tokens.

Where the attention is read: see :mod:`afp_adapters.pi05.capture` (the probabilities gemma's eager
attention returns inside ``compute_layer_complete``, for the last ``chunk_size`` query rows).

Which layers count. Every layer whose action-row attention is trained: the expert's query or key
projection, or the VLM key projection of that layer, requires grad. pi0.5 fine-tunes fully by default
(all layers); with ``train_expert_only`` the expert queries are still trained, so all layers still count.
``PI05Adapter(layers=[...])`` restricts the set.

Token grid. Prefix = each camera's ``(image_resolution / patch_size)^2`` SigLIP tokens (16x16 at 224/14)
in raster order, then the prompt tokens (state is discretised into the prompt; there is no state token).
Images are fitted with ``resize_with_pad_torch`` to ``image_resolution``, padding centred.

Host attention. lerobot 0.6.1's pi0.5 runs gemma's eager attention. ``PI05Adapter(attention="sdpa")`` (the
default) switches every policy the adapter builds or loads to SDPA (:func:`afp_adapters.pi05.capture.use_sdpa`),
for direct and AFP runs alike, and the capture then reads the action rows through SDPA too (the values trick);
``attention="eager"`` keeps lerobot's eager attention and reads the probabilities it returns.

Loading. lerobot 0.6.1's ``PI05Policy.from_pretrained`` catches load errors, prints a warning and
returns a randomly initialised model; the kit's load compares the checkpoint's tensors (names after
pi0.5's own key fixes, shapes, a few values) with the model, for local folders and hub ids alike.
"""

from __future__ import annotations

from typing import Any, Callable, ContextManager, Iterable, Mapping

import torch
from torch import nn

from afp.kit import (
    AdapterInfo,
    AttentionRecord,
    ImageFit,
    TokenGrid,
    ViewGrid,
    recording,
    unwrap_policy,
)
from afp.kit.lerobot import LeRobotAdapter, SdpaHost, config_flags
from afp.kit.paligemma import centred_resolution_fit, siglip_tokens_per_side, trained_joint_layers
from afp_adapters.pi05.capture import host_attention, pi05_recorder, use_sdpa


class _Name(str):
    """A checkpoint tensor name standing in for its tensor, so pi0.5's key fixes can be replayed on names."""

    def clone(self) -> "_Name":
        return self


class PI05Adapter(SdpaHost, LeRobotAdapter):
    """AFP adapter for ``lerobot.policies.pi05.PI05Policy``.

    ``build_policy(meta, {"tiny": True, ...})`` builds an offline tiny pi0.5 (see :mod:`afp_adapters.pi05.tiny`);
    ``{"tiny": {"depth": 3}}`` changes its sizes; other keys are ``PI05Config`` fields (or ``device``).
    ``load_policy(<pi0.5 checkpoint>, meta)`` is the real path (``lerobot/pi05_base`` and friends).
    """

    name = "pi05"
    policy_type = "pi05"

    host_label = "pi0.5"
    sdpa_host = staticmethod(use_sdpa)
    # PI05Pytorch: sample_noise / sample_time, drawn per sample under the trainer's seeds. No loss_weight:
    # pi0.5's loss is a plain mean over (sample, step, action dim), so each sample weighs the same.
    flow_model = "model"

    def build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any], Any]:
        from afp_adapters.pi05.tiny import tiny_pi05, tiny_pi05_overrides, tiny_spec_from

        return self.tiny_build_context(overrides, tiny_spec_from, tiny_pi05_overrides, tiny_pi05)

    def load_context(self, path: str) -> tuple[ContextManager[Any], Any]:
        from afp_adapters.pi05.tiny import load_tiny_sizes, tiny_pi05

        return self.tiny_load_context(path, load_tiny_sizes, tiny_pi05)

    def checkpoint_key_map(self, policy: nn.Module) -> Callable[[list[str]], Iterable[tuple[str, str]]]:
        """pi0.5's loader renames tensors (``_fix_pytorch_state_dict_keys``, then a ``model.`` prefix): replay it."""

        def pairs(names: list[str]) -> list[tuple[str, str]]:
            fix = getattr(policy, "_fix_pytorch_state_dict_keys", None)
            fixed = fix({n: _Name(n) for n in names}, policy.config) if fix is not None else {n: n for n in names}
            return [(str(src), k if k.startswith("model.") else f"model.{k}") for k, src in fixed.items()]

        return pairs

    def save_tiny_state(self, path: str, tiny: Any) -> None:
        from afp_adapters.pi05.tiny import save_tiny_sizes

        save_tiny_sizes(path, tiny)

    def loader_of(self, policy: nn.Module | None) -> dict[str, Any]:
        """LeRobot's own loader; a tiny build's sizes are fixed in lerobot's code, so it needs afp's."""
        if policy is not None and self.is_tiny(policy):
            return {"loader": "afp_adapters.pi05.tiny:from_pretrained", "loader_needs_afp": True}
        return {"loader": "lerobot.policies.pi05.modeling_pi05:PI05Policy.from_pretrained", "loader_needs_afp": False}

    # -- grid -------------------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        return centred_resolution_fit(policy)

    def tokens_per_side(self, policy: nn.Module) -> int:
        return siglip_tokens_per_side(policy)

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        side = self.tokens_per_side(policy)
        n = side * side
        fit = self.image_fit(policy)
        views = [ViewGrid(camera=k, offset=i * n, rows=side, cols=side, fit=fit)
                 for i, k in enumerate(self.present_cameras(policy, batch))]
        return TokenGrid(tuple(views))

    # -- capture ----------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        return self.select_layers(trained_joint_layers(policy), "action-row attention")

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        """Record the action rows of every counted layer over the image tokens (public: the lerobot-train
        integration calls it around the policy's own forward)."""
        policy = unwrap_policy(policy)
        grid = self.token_grid(policy, batch)
        layers = self.capture_layers(policy, "action-row attention")
        n_cams = len(policy.config.image_features)  # present and empty cameras all enter the prefix
        side = self.tokens_per_side(policy)
        tokens = batch.get("observation.language.tokens")
        q_len = None
        if isinstance(tokens, torch.Tensor):
            q_len = n_cams * side * side + tokens.shape[1] + int(policy.config.chunk_size)
        return recording(grid, reference, pi05_recorder(policy, layers, query_len=q_len))

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        extra: dict[str, Any] = {"tiny_option": "build_policy(meta, {'tiny': True}) or --set policy.tiny=true"}
        if policy is not None:
            info = self.policy_facts(policy)
            extra.update(config_flags(policy, "train_expert_only", "freeze_vision_encoder", "gradient_checkpointing"))
            extra["host_attention"] = host_attention(unwrap_policy(policy))
        return AdapterInfo(
            name=self.name,
            policy_class="lerobot.policies.pi05.modeling_pi05.PI05Policy",
            attention="the joint VLM + expert attention of compute_layer_complete (SDPA by default, lerobot's "
                      "gemma eager_attention_forward with attention='eager'); eager: the probabilities it returns, "
                      "SDPA: the action rows through the fused kernel (values trick)",
            query_rows="the last chunk_size query rows (the action/suffix tokens)",
            layers="layers whose action-row attention is trained (all layers by default); mean over layers, "
                   "heads and action rows",
            image_fit="resize_with_pad_torch to image_resolution, centred padding; per camera "
                      "(image_resolution / patch_size)^2 SigLIP tokens in raster order",
            checkpoint_format="lerobot",
            extra=extra,
            **info,
            **self.loader_of(policy),
        )
