"""SmolVLA (lerobot 0.6.1) adapter: AFP on the action expert's attention over every camera's image tokens.

Where the attention is read: see :mod:`afp_adapters.smolvla.capture` (a recording copy of the host's
attention, installed as instance attributes of the one model while the capture is open).

Host attention. lerobot 0.6.1's SmolVLA runs eager attention. ``SmolVLAAdapter(attention="sdpa")`` (the
default) switches every policy the adapter builds or loads to SDPA (:func:`afp_adapters.smolvla.capture.use_sdpa`),
for direct and AFP runs alike, and the capture then reads the action rows through SDPA as well (the values
trick); ``attention="eager"`` keeps lerobot's eager attention and reads its probabilities. A policy made
elsewhere keeps whatever it runs; the capture follows it.

Which layers count. a-bar averages the layers whose action-expert queries are *trained*: every layer
index that has an expert layer (``num_expert_layers`` may make some ``None``) whose query or key
projection requires grad. With the default ``train_expert_only=True`` that is every expert layer; the
frozen VLM layers' own queries are prefix rows and are never read. ``SmolVLAAdapter(layers=[...])``
restricts the set. lerobot 0.6.1's SmolVLA has no gradient checkpointing; records made inside a backward
pass would be ignored anyway.

Token grid. Prefix = per camera ``[<fake><global>]? image tokens [<fake>]?`` (the bracketed special tokens
only with ``add_image_special_tokens``), then language, then one state token. A camera's image tokens are
the ``(image_size / patch_size / scale_factor)^2`` pixel-shuffled SigLIP patches in raster order (8x8 for
``smolvla_base``: 512 px, patch 16, scale 4). Images are fitted with ``resize_with_pad`` to
``resize_imgs_with_padding`` (stored as (width, height)), padding left and top.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, ContextManager, Mapping

import torch
from torch import nn

from afp.kit import (
    AdapterInfo,
    AttentionRecord,
    ImageFit,
    TokenGrid,
    ViewGrid,
    recording,
    requires_grad_any,
    unwrap_policy,
)
from afp.kit.lerobot import LeRobotAdapter, SdpaHost, config_flags
from afp_adapters.smolvla.capture import (
    expert_layers,
    host_attention,
    smolvla_recorder,
    use_sdpa,
    vlm_with_expert,
)


class SmolVLAAdapter(SdpaHost, LeRobotAdapter):
    """AFP adapter for ``lerobot.policies.smolvla.SmolVLAPolicy``.

    ``build_policy(meta, {"tiny": True, ...})`` builds an offline tiny SmolVLA (see
    :mod:`afp_adapters.smolvla.tiny`); ``{"tiny": {"text_layers": 2, ...}}`` changes its sizes; any other key
    is a ``SmolVLAConfig`` field (or ``device``). ``load_policy("lerobot/smolvla_base", meta)`` is the real path.
    """

    name = "smolvla"
    policy_type = "smolvla"

    host_label = "SmolVLA"
    sdpa_host = staticmethod(use_sdpa)
    flow_model = "model"  # VLAFlowMatching: sample_noise / sample_time

    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """SmolVLA's own loss, plus ``info["loss_weight"]``: the count it divides by.

        LeRobot's SmolVLA divides the summed flow-matching error by the non-padded action entries of the whole
        batch (``(~action_is_pad).sum() * action_dim``), which differs between samples near an episode's end;
        a multi-process run weights each rank's loss by it so the ranks' losses add up to the one-process loss.
        """
        loss, info = super().policy_loss(policy, batch)
        info = dict(info or {})
        info["loss_weight"] = self.loss_weight(policy, batch)
        return loss, info

    @staticmethod
    def loss_weight(policy: nn.Module, batch: Mapping[str, Any]) -> float:
        """What SmolVLA's loss divides by: non-padded (step, action-dim) entries, or all of them without padding."""
        cfg = unwrap_policy(policy).config
        action = batch["action"]
        dim = min(int(cfg.action_feature.shape[0]), int(cfg.max_action_dim))
        pad = batch.get("action_is_pad")
        if pad is None:
            return float(action.shape[0] * action.shape[1] * dim)
        return float(max(1, int((~pad).sum()) * dim))

    def build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any], Any]:
        from afp_adapters.smolvla.tiny import tiny_smolvla_overrides, tiny_spec_from

        return self.tiny_build_context(overrides, tiny_spec_from, tiny_smolvla_overrides)

    def load_context(self, path: str) -> tuple[ContextManager[Any], Any]:
        from afp_adapters.smolvla.tiny import tiny_spec_of

        config = Path(path) / "config.json"
        vlm = json.loads(config.read_text()).get("vlm_model_name", "") if config.is_file() else ""
        return contextlib.nullcontext(), tiny_spec_of(vlm) if vlm else None

    # -- grid -------------------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        r = unwrap_policy(policy).config.resize_imgs_with_padding
        if r is None:
            return ImageFit()
        return ImageFit(target_height=int(r[1]), target_width=int(r[0]), resize="keep_aspect", pad="left_top")

    def tokens_per_side(self, policy: nn.Module) -> int:
        cfg = vlm_with_expert(unwrap_policy(policy)).config
        vc = cfg.vision_config
        side = vc.image_size // vc.patch_size
        if side % cfg.scale_factor:
            raise ValueError(f"SigLIP grid {side} is not divisible by the pixel-shuffle scale {cfg.scale_factor}")
        return side // cfg.scale_factor

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        policy = unwrap_policy(policy)
        side = self.tokens_per_side(policy)
        n = side * side
        specials = bool(policy.config.add_image_special_tokens)
        start, end = (2, 1) if specials else (0, 0)
        fit = self.image_fit(policy)
        views = []
        for i, key in enumerate(self.present_cameras(policy, batch)):
            views.append(ViewGrid(camera=key, offset=i * (start + n + end) + start, rows=side, cols=side, fit=fit))
        return TokenGrid(tuple(views))

    # -- capture ----------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        model = vlm_with_expert(unwrap_policy(policy))
        trained = []
        for i, layer in enumerate(expert_layers(model)):
            if layer is None:
                continue
            attn = layer.self_attn
            if requires_grad_any(list(attn.q_proj.parameters()) + list(attn.k_proj.parameters())):
                trained.append(i)
        return self.select_layers(trained, "action-expert attention")

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        """Record the action-expert rows of every counted layer over the image tokens (public: the
        lerobot-train integration calls it around the policy's own forward)."""
        policy = unwrap_policy(policy)
        grid = self.token_grid(policy, batch)
        layers = self.capture_layers(policy, "action-expert attention")
        return recording(grid, reference, smolvla_recorder(policy, layers))

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        extra: dict[str, Any] = {"tiny_option": "build_policy(meta, {'tiny': True}) or --set policy.tiny=true"}
        if policy is not None:
            info = self.policy_facts(policy)
            extra.update(config_flags(policy, "train_expert_only", "freeze_vision_encoder"))
            extra["vlm_model_name"] = str(unwrap_policy(policy).config.vlm_model_name)
            extra["host_attention"] = host_attention(vlm_with_expert(unwrap_policy(policy)))
        return AdapterInfo(
            name=self.name,
            policy_class="lerobot.policies.smolvla.modeling_smolvla.SmolVLAPolicy",
            attention="SmolVLMWithExpertModel's attention (self- and cross-attention layers; SDPA by default, "
                      "lerobot's eager with attention='eager'), read by a recording copy installed on the model "
                      "instance (SDPA: the action rows through the fused kernel, values trick)",
            query_rows="the action expert's chunk_size action-token rows",
            layers="layers whose action-expert attention is trained (all expert layers with train_expert_only); "
                   "mean over layers, heads and action rows",
            image_fit="resize_with_pad to resize_imgs_with_padding, padding left/top; per camera "
                      "(image_size / patch_size / scale_factor)^2 pixel-shuffled tokens in raster order",
            checkpoint_format="lerobot",
            loader="lerobot.policies.smolvla.modeling_smolvla:SmolVLAPolicy.from_pretrained",
            loader_needs_afp=False,
            extra=extra,
            **info,
        )
