"""Deformable transformer encoder (per frame) and query decoder (Deformable DETR layout, post-norm).

The encoder refines the flattened s4/s8/s16 tokens with deformable self-attention (each token's
reference point is its own centre on every level). The decoder turns learned region queries into
per-frame region descriptors with deformable cross-attention into that memory; VMFormer's query
temporal module mixes each query with its summary over the window, and a FiLM adapter conditions the
queries on the instruction after every decoder layer.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from afp.masker.deformable import MultiScaleDeformableAttention, Shapes
from afp.masker.film import FiLMAdapter
from afp.masker.position import sine_position_embedding
from afp.masker.temporal import QueryTemporal


class FeedForward(nn.Module):
    def __init__(self, d: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn, d))
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.drop(self.net(x)))


class EncoderLayer(nn.Module):
    def __init__(self, d: int, ffn: int, n_heads: int, n_points: int, n_levels: int, dropout: float) -> None:
        super().__init__()
        self.attn = MultiScaleDeformableAttention(d, n_levels, n_heads, n_points)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d)
        self.ffn = FeedForward(d, ffn, dropout)

    def forward(self, src: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, shapes: Shapes) -> torch.Tensor:
        src = self.norm(src + self.drop(self.attn(src + pos, ref, src, shapes)))
        return self.ffn(src)


class DecoderLayer(nn.Module):
    """Self-attention among queries (skipped with one query: it would be a plain linear map of the
    value with dead query/key projections), deformable cross-attention, query temporal summary, FFN."""

    def __init__(self, d: int, ffn: int, n_heads: int, n_points: int, n_levels: int, dropout: float,
                 num_queries: int, query_temporal: str) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True) if num_queries > 1 else None
        self.norm_sa = nn.LayerNorm(d) if num_queries > 1 else None
        self.cross = MultiScaleDeformableAttention(d, n_levels, n_heads, n_points)
        self.temporal = QueryTemporal(d, query_temporal) if query_temporal != "none" else None
        self.drop = nn.Dropout(dropout)
        self.norm_ca = nn.LayerNorm(d)
        self.ffn = FeedForward(d, ffn, dropout)

    def forward(self, tgt: torch.Tensor, query_pos: torch.Tensor, ref: torch.Tensor, memory: torch.Tensor,
                shapes: Shapes, num_frames: int) -> torch.Tensor:
        if self.self_attn is not None:
            qk = tgt + query_pos
            tgt = self.norm_sa(tgt + self.drop(self.self_attn(qk, qk, tgt, need_weights=False)[0]))
        tgt = tgt + self.drop(self.cross(tgt + query_pos, ref, memory, shapes))
        if self.temporal is not None:
            tgt = tgt + self.temporal(tgt, num_frames)
        return self.ffn(self.norm_ca(tgt))


def _token_centres(shapes: Shapes, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[S, 2]`` normalised (x, y) centres of every token of every level, in flattening order."""
    out = []
    for h, w in shapes:
        y, x = torch.meshgrid(
            (torch.arange(h, device=device, dtype=dtype) + 0.5) / h,
            (torch.arange(w, device=device, dtype=dtype) + 0.5) / w,
            indexing="ij",
        )
        out.append(torch.stack([x.flatten(), y.flatten()], -1))
    return torch.cat(out, 0)


class DeformableEncoder(nn.Module):
    def __init__(self, d: int, ffn: int, n_heads: int, n_points: int, n_levels: int, n_layers: int, dropout: float) -> None:
        super().__init__()
        self.d = d
        self.level_embed = nn.Parameter(torch.randn(n_levels, d) * 0.02)
        self.layers = nn.ModuleList(EncoderLayer(d, ffn, n_heads, n_points, n_levels, dropout) for _ in range(n_layers))

    def forward(self, levels: Sequence[torch.Tensor]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
        """``levels``: ``[N, d, h_l, w_l]`` maps -> (memory ``[N, S, d]``, level shapes)."""
        shapes = [(int(x.shape[-2]), int(x.shape[-1])) for x in levels]
        src = torch.cat([x.flatten(2).transpose(1, 2) for x in levels], 1)
        dev, dt = src.device, src.dtype
        pos = torch.cat(
            [sine_position_embedding(h, w, self.d, device=dev, dtype=dt).flatten(1).t() + self.level_embed[i]
             for i, (h, w) in enumerate(shapes)], 0
        )[None]
        ref = _token_centres(shapes, dev, dt)[None, :, None, :].expand(src.shape[0], -1, len(shapes), -1)
        for layer in self.layers:
            src = layer(src, pos, ref, shapes)
        return src, shapes


class QueryDecoder(nn.Module):
    """Learned queries (content + position halves) -> per-frame, text-conditioned query states."""

    def __init__(self, d: int, ffn: int, n_heads: int, n_points: int, n_levels: int, n_layers: int, dropout: float,
                 num_queries: int, query_temporal: str, text_dim: int) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.query_embed = nn.Embedding(num_queries, 2 * d)
        self.reference_points = nn.Linear(d, 2)
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        self.layers = nn.ModuleList(
            DecoderLayer(d, ffn, n_heads, n_points, n_levels, dropout, num_queries, query_temporal) for _ in range(n_layers)
        )
        self.film = nn.ModuleList(FiLMAdapter(text_dim, d) for _ in range(n_layers))

    def forward(self, memory: torch.Tensor, shapes: Shapes, num_frames: int, text: torch.Tensor,
                has_text: torch.Tensor) -> torch.Tensor:
        """``memory [B*T, S, d]``, ``text [B*T, text_dim]``, ``has_text [B*T]`` -> ``[B*T, Nq, d]``."""
        n = memory.shape[0]
        query_pos, tgt = self.query_embed.weight.chunk(2, dim=-1)
        query_pos = query_pos[None].expand(n, -1, -1)
        tgt = tgt[None].expand(n, -1, -1)
        ref = self.reference_points(query_pos).sigmoid()[:, :, None, :].expand(-1, -1, self.n_levels, -1)
        for layer, film in zip(self.layers, self.film):
            tgt = layer(tgt, query_pos, ref, memory, shapes, num_frames)
            tgt = film(tgt, text, has_text)
        return tgt
