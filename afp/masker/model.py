"""AFP's task-conditioned mask predictor: frames ``I_1:T`` + instruction embedding -> masks ``M_1:T``.

Feature path: MobileNetV3 pyramid -> 1x1 conv + GroupNorm to width ``d`` -> deformable encoder per frame.
Query path: learned queries -> deformable decoder with VMFormer's query temporal module -> FiLM.
Mask: FPN head with the feature temporal module -> ``D_t``; ``M_t = sigmoid(q_primary . D_t)``
upsampled to the input size. The text encoder is *not* part of this module (it is frozen and its
embeddings are cached per instruction); the model takes the embedding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from afp.masker.backbone import MobileNetV3Pyramid
from afp.masker.config import MaskerConfig
from afp.masker.encoder_decoder import DeformableEncoder, QueryDecoder
from afp.masker.head import MaskHead, query_scores

ENCODER_LEVELS = ("s4", "s8", "s16")


class AFPMasker(nn.Module):
    def __init__(self, config: MaskerConfig) -> None:
        super().__init__()
        if config.text_dim is None:
            raise ValueError("MaskerConfig.text_dim must be set (build the model with build_masker, which fills it)")
        self.config = config
        d = config.d_model
        self.backbone = MobileNetV3Pyramid(config.backbone_width, config.backbone_pretrained)
        ch = self.backbone.channels
        self.input_proj = nn.ModuleDict(
            {k: nn.Sequential(nn.Conv2d(ch[k], d, 1), nn.GroupNorm(config.gn_groups, d)) for k in ENCODER_LEVELS}
        )
        n_levels = len(ENCODER_LEVELS)
        self.encoder = DeformableEncoder(d, config.ffn_dim, config.n_heads, config.n_points, n_levels,
                                         config.enc_layers, config.dropout)
        self.decoder = QueryDecoder(d, config.ffn_dim, config.n_heads, config.n_points, n_levels, config.dec_layers,
                                    config.dropout, config.num_queries, config.query_temporal, config.text_dim)
        self.head = MaskHead(d, ch["s2"], config.gn_groups, config.feature_temporal, config.head_fine_dim)

    @property
    def weights_source(self) -> str:
        return self.backbone.weights_source

    def forward(self, frames: torch.Tensor, text: torch.Tensor, has_text: torch.Tensor | None = None,
                all_queries: bool = False) -> torch.Tensor:
        """Mask logits.

        Args:
            frames: ``[B, T, 3, H, W]`` RGB in [0, 1] (``[B, 3, H, W]`` is read as T = 1).
            text: ``[B, text_dim]`` L2-normalised instruction embeddings.
            has_text: ``[B]`` 1 where the instruction is real, 0 where it is the default prompt.
            all_queries: return every query's logits ``[B, T, Nq, H, W]`` instead of the primary one's.

        Returns:
            ``[B, T, H, W]`` logits of the primary saliency query (``sigmoid`` gives the mask).
        """
        if frames.dim() == 4:
            frames = frames[:, None]
        if frames.dim() != 5 or frames.shape[2] != 3:
            raise ValueError(f"frames must be [B, T, 3, H, W], got {tuple(frames.shape)}")
        b, t, _, h, w = frames.shape
        if text.shape != (b, self.config.text_dim):
            raise ValueError(f"text must be [B={b}, text_dim={self.config.text_dim}], got {tuple(text.shape)}")
        if has_text is None:
            has_text = torch.ones(b, device=frames.device)
        feats = self.backbone(frames.flatten(0, 1))
        levels = [self.input_proj[k](feats[k]) for k in ENCODER_LEVELS]
        memory, shapes = self.encoder(levels)
        maps = [m.transpose(1, 2).reshape(m.shape[0], -1, hh, ww)
                for m, (hh, ww) in zip(memory.split([a * c for a, c in shapes], dim=1), shapes)]
        queries = self.decoder(memory, shapes, t, text.repeat_interleave(t, 0), has_text.repeat_interleave(t, 0))
        dense = self.head(maps, feats["s2"], t)
        if not all_queries:
            queries = queries[:, :1]
        logits = F.interpolate(query_scores(queries, dense), size=(h, w), mode="bilinear", align_corners=False)
        logits = logits.view(b, t, -1, h, w)
        return logits if all_queries else logits[:, :, 0]

    @torch.no_grad()
    def predict(self, frames: torch.Tensor, text: torch.Tensor, has_text: torch.Tensor | None = None) -> torch.Tensor:
        """Masks in [0, 1], ``[B, T, H, W]``."""
        return torch.sigmoid(self(frames, text, has_text))


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
