"""The ACT adapter: reads the decoder's cross-attention from its action queries to the image tokens.

ACT (lerobot 0.6.1) builds an encoder sequence ``[latent, state?, env_state?, cam_0 tokens, cam_1 tokens, ...]``
where each camera contributes its ResNet feature map in raster order. Every decoder layer's
``multihead_attn`` (an ``nn.MultiheadAttention``) lets the ``chunk_size`` action queries attend to that
memory. A forward pre-hook on each decoder cross-attention (removed when the capture exits, also on error)
recomputes the softmax probabilities from the call's query and key inputs and the module's own projection
weights, and hands them to the kit's :class:`~afp.kit.AttentionRecord`. Why not use the weights the module returns: in training mode those are taken *after*
attention dropout (and rescaled), so they are not probabilities; recomputing gives the pre-dropout
distribution with gradients, at the cost of one small ``chunk x L`` matmul per layer. In eval mode the two
agree exactly (a test checks this).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, ContextManager, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from afp.kit import (
    AdapterBase,
    AdapterInfo,
    AttentionRecord,
    ImageFit,
    TokenGrid,
    ViewGrid,
    forward_pre_hooks,
    named_trainable,
    recording,
    require_package,
)
from afp.kit.lerobot import LeRobotPolicyIO

log = logging.getLogger(__name__)

# A small ACT that trains on two CPU cores; users override any field with --set policy.<field>=...
CPU_DEFAULTS: dict[str, Any] = {
    "chunk_size": 10,
    "n_action_steps": 10,
    "dim_model": 128,
    "n_heads": 4,
    "dim_feedforward": 512,
    "n_encoder_layers": 2,
    "n_decoder_layers": 1,
    "use_vae": False,
    "replace_final_stride_with_dilation": False,  # resnet18 BasicBlocks do not support dilation
    "device": "cpu",
}


def _resnet_weights(name: str) -> str | None:
    """ImageNet weights when torchvision already has them cached (no download here), else None."""
    try:
        from torchvision.models import get_model_weights

        weights = get_model_weights(name).DEFAULT
        cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
        if cached.exists():
            return f"{type(weights).__name__}.{weights.name}"
    except Exception:  # noqa: BLE001 - any failure means: no weights available offline
        pass
    return None


def _feature_size(n: int, dilated: bool) -> int:
    """Spatial size of a ResNet's final feature map: each stride-2 stage rounds up."""
    for _ in range(4 if dilated else 5):
        n = math.ceil(n / 2)
    return n


class ACTAdapter(AdapterBase):
    """PolicyAdapter for ``lerobot.policies.act.ACTPolicy`` (wraps it; does not subclass)."""

    name = "act"

    def __init__(self) -> None:
        require_package("lerobot", "lerobot")
        self.io = LeRobotPolicyIO("act")

    # -- construction ---------------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        cfg = {**CPU_DEFAULTS, **dict(overrides or {})}
        if "pretrained_backbone_weights" not in cfg:
            cfg["pretrained_backbone_weights"] = _resnet_weights(cfg.get("vision_backbone", "resnet18"))
        log.warning("ACT backbone: %s", cfg["pretrained_backbone_weights"] or "random init (no ImageNet weights cached offline)")
        return self.io.build(dataset_meta, cfg)

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        return self.io.load(path, dataset_meta, **kwargs)

    def save_policy(self, policy: nn.Module, path: str) -> None:
        self.io.save(policy, path)

    # -- structure ------------------------------------------------------------------------------------
    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        return named_trainable(policy)

    def camera_keys(self, policy: nn.Module) -> list[str]:
        return list(policy.config.image_features)

    def _decoder_cross_attn(self, policy: nn.Module) -> list[nn.MultiheadAttention]:
        return [layer.multihead_attn for layer in policy.model.decoder.layers]

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        cfg = policy.config
        offset = 1 + int(bool(cfg.robot_state_feature)) + int(bool(cfg.env_state_feature))
        views = []
        for key in self.camera_keys(policy):
            h, w = batch[key].shape[-2:]
            dil = bool(cfg.replace_final_stride_with_dilation)
            rows, cols = _feature_size(h, dil), _feature_size(w, dil)
            views.append(ViewGrid(key, offset, rows, cols, ImageFit()))
            offset += rows * cols
        return TokenGrid(tuple(views))

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        return self.io.delta_timestamps(policy, dataset_meta)

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        return self.io.preprocess(policy, batch)

    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """ACT's own loss, plus ``info["loss_weight"]``: the count its L1 loss divides by.

        LeRobot's ACT averages the L1 error over the *non-padded* action entries of the whole batch, a count
        that differs between samples near an episode's end; a multi-process run weights each rank's loss
        by it so that the ranks' losses add up to the one-process loss exactly (see docs/distributed.md).
        With ``use_vae`` the KL term is a mean over samples instead, so no single weight is exact and none
        is reported (the trainer then weights by samples).
        """
        loss, info = policy.forward(dict(batch))
        info = dict(info or {})
        weight = self.loss_weight(policy, batch)
        if weight is not None:
            info["loss_weight"] = weight
        return loss, info

    @staticmethod
    def loss_weight(policy: nn.Module, batch: Mapping[str, Any]) -> float | None:
        """Non-padded action entries of ``batch`` (what ACT's L1 loss divides by); None under ``use_vae``."""
        if policy.config.use_vae or "action_is_pad" not in batch:
            return None
        # Never 0: a sample's first action (the current frame's) is never padding.
        return float(int((~batch["action_is_pad"]).sum()) * batch["action"].shape[-1])

    # -- attention ------------------------------------------------------------------------------------
    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        """Record every decoder cross-attention call's action-query rows over the image tokens."""
        grid = self.token_grid(policy, batch)
        modules = self._decoder_cross_attn(policy)
        layer_of = {id(m): i for i, m in enumerate(modules)}

        def install(rec: AttentionRecord) -> ContextManager[None]:
            def hook(module: nn.MultiheadAttention, args: tuple, kwargs: dict) -> None:
                query = kwargs.get("query", args[0] if args else None)
                key = kwargs.get("key", args[1] if len(args) > 1 else None)
                i = layer_of[id(module)]
                rec.add_probs(self.attention_probs(module, query, key), slice(None), i, where=f"ACT decoder layer {i}")

            return forward_pre_hooks(modules, hook)

        return recording(grid, reference, install)

    @staticmethod
    def attention_probs(module: nn.MultiheadAttention, query: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        """Pre-dropout attention probabilities ``[B, heads, Lq, Lk]`` from ``(L, B, D)`` query/key inputs."""
        d = module.embed_dim
        w_q, w_k, _ = module.in_proj_weight.split(d, dim=0)
        b_q, b_k, _ = module.in_proj_bias.split(d, dim=0) if module.in_proj_bias is not None else (None, None, None)
        q = F.linear(query, w_q, b_q)  # (Lq, B, D)
        k = F.linear(key, w_k, b_k)
        h, hd = module.num_heads, d // module.num_heads
        q = q.reshape(q.shape[0], q.shape[1], h, hd).permute(1, 2, 0, 3)  # (B, h, Lq, hd)
        k = k.reshape(k.shape[0], k.shape[1], h, hd).permute(1, 2, 0, 3)
        return torch.softmax((q @ k.transpose(-1, -2)) / math.sqrt(hd), dim=-1)

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        if policy is not None:
            info = {
                "trained_layers": list(range(len(self._decoder_cross_attn(policy)))),
                "cameras": self.camera_keys(policy),
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
                "tiny": False,
            }
        return AdapterInfo(
            name=self.name,
            policy_class="lerobot.policies.act.modeling_act.ACTPolicy",
            attention="decoder layers' multihead_attn (cross-attention) over the encoder memory; softmax "
                      "recomputed pre-dropout from the layer's in_proj weights",
            query_rows="the chunk_size action queries",
            layers="every decoder layer (mean over decoder layers, heads and action queries)",
            image_fit="none: images enter unresized; per camera the ResNet final feature map, "
                      "ceil(H/32) x ceil(W/32) (ceil(H/16) with replace_final_stride_with_dilation), raster order, "
                      "after the latent, state and env-state tokens",
            checkpoint_format="lerobot",
            loader="lerobot.policies.act.modeling_act:ACTPolicy.from_pretrained",
            loader_needs_afp=False,
            extra={"cpu_defaults": CPU_DEFAULTS},
            **info,
        )

    def tiny_case(self, workdir: Any) -> Any:
        """ACT has no separate tiny build: a small config of the real class is its CPU size already."""
        from afp.kit import toy_case

        return toy_case(self, workdir, {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1,
                                        "n_decoder_layers": 2, "chunk_size": 4, "n_action_steps": 4})

