"""The ACT adapter: reads the decoder's cross-attention from its action queries to the image tokens.

ACT (lerobot 0.6.1) builds an encoder sequence ``[latent, state?, env_state?, cam_0 tokens, cam_1 tokens, ...]``
where each camera contributes its ResNet feature map in raster order. Every decoder layer's
``multihead_attn`` (an ``nn.MultiheadAttention``) lets the ``chunk_size`` action queries attend to that
memory. We record, with forward hooks that the context manager always removes, the query and key inputs
of each decoder cross-attention, and recompute the softmax probabilities from the module's own
projection weights. Why not use the weights the module returns: in training mode those are taken *after*
attention dropout (and rescaled), so they are not probabilities; recomputing gives the pre-dropout
distribution with gradients, at the cost of one small ``chunk x L`` matmul per layer. In eval mode the two
agree exactly (a test checks this).
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from afp.extras import require_package
from afp.lerobot_support import LeRobotPolicyIO
from afp.protocol import AdapterOutput, ImageFit, TokenGrid, ViewGrid, named_trainable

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


class ACTAdapter:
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

    # -- attention ------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def capture(self, policy: nn.Module) -> Iterator[list[tuple[nn.MultiheadAttention, torch.Tensor, torch.Tensor]]]:
        """Record (module, query, key) of every decoder cross-attention call; hooks removed on exit."""
        records: list[tuple[nn.MultiheadAttention, torch.Tensor, torch.Tensor]] = []
        handles = []

        def hook(module: nn.MultiheadAttention, args: tuple, kwargs: dict) -> None:
            query = kwargs.get("query", args[0] if args else None)
            key = kwargs.get("key", args[1] if len(args) > 1 else None)
            records.append((module, query, key))

        try:
            for m in self._decoder_cross_attn(policy):
                handles.append(m.register_forward_pre_hook(hook, with_kwargs=True))
            yield records
        finally:
            for h in handles:
                h.remove()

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

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        grid = self.token_grid(policy, batch)
        if not capture:
            loss, info = policy.forward(dict(batch))
            return AdapterOutput(loss, None, grid, info=_floats(info))
        cols = grid.key_indices()
        with self.capture(policy) as records:
            loss, info = policy.forward(dict(batch))
        if not records:
            raise RuntimeError("ACT capture recorded no decoder cross-attention calls")
        per_layer = []
        for module, query, key in records:
            probs = self.attention_probs(module, query, key)  # [B, h, chunk, L]
            per_layer.append(probs[..., cols.to(probs.device)].mean(dim=(1, 2)))  # [B, N_img]
        layers = torch.stack(per_layer)
        return AdapterOutput(loss, layers.mean(0), grid, layer_attention=layers, info=_floats(info))

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        return {
            "policy": "lerobot.policies.act.ACTPolicy (lerobot 0.6.1)",
            "token_grid": "per camera: ResNet final feature map, rows x cols = ceil(H/32) x ceil(W/32) "
                          "(ceil(H/16) with replace_final_stride_with_dilation), raster order; offset after the "
                          "latent, state and env-state tokens; images enter unresized (fit: none)",
            "trainable": "all parameters that require grad (full fine-tuning; FrozenBatchNorm in the backbone)",
            "attention": "decoder layers' multihead_attn (cross-attention): chunk_size action queries over the "
                         "encoder memory; softmax recomputed pre-dropout from the layer's in_proj weights; mean "
                         "over decoder layers, heads and action queries",
            "cpu_defaults": CPU_DEFAULTS,
        }


def _floats(info: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in (info or {}).items() if isinstance(v, (int, float))}
