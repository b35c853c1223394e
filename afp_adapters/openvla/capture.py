"""Attention capture for OpenVLA's Llama: q/k from each counted layer, recorded with ``rec.add_qk``.

The host runs fused (SDPA) attention and never materialises probabilities, so forward hooks on each
counted layer's ``q_proj``/``k_proj`` keep the query rows that predict an action token and all keys; a
pre-hook on the attention module takes the layer's own rotary ``(cos, sin)``; when the module finishes, q and
k are rotated with the host module's ``rotate_half`` and handed to :meth:`afp.kit.AttentionRecord.add_qk`
with the causal mask of those rows (padded keys masked) and ``kernel="sdpa"``: the rows are read through
SDPA, the host's own kind of kernel (the values trick), with gradients; ``reference=True`` also keeps the
kit's float64 reference from the same q and k.
Calls made while a gradient-checkpointing backward recomputes a layer are skipped.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import nn

from afp.kit import (
    AttentionRecord,
    causal_row_mask,
    forward_hooks,
    forward_pre_hooks,
    in_backward,
    outside_checkpoint,
)

__all__ = ["apply_rotary", "llama_capture"]


def apply_rotary(attn: nn.Module, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``x`` [B, H, L, d] as the host Llama does: ``x * cos + rotate_half(x) * sin``.

    The host module's own ``rotate_half`` is used (one tensor at a time: the probe's q rows and keys sit at
    different positions, so its pairwise ``apply_rotary_pos_emb`` does not fit).
    """
    rotate_half = getattr(sys.modules.get(type(attn).__module__), "rotate_half", None)
    c, s = cos.unsqueeze(1), sin.unsqueeze(1)
    if rotate_half is not None:
        return x * c + rotate_half(x) * s
    half = x.shape[-1] // 2
    return x * c + torch.cat([-x[..., half:], x[..., :half]], dim=-1) * s


def llama_capture(attentions: Sequence[tuple[int, nn.Module]], rows: torch.Tensor, key_padding: torch.Tensor):
    """An installer for :func:`afp.kit.recording`: hooks on each ``(layer_id, LlamaAttention)``.

    ``rows`` ``[B, R]`` are the multimodal positions whose next token is an action token; ``key_padding``
    ``[B, L]`` the multimodal attention mask (1 = real token).
    """
    for _, attn in attentions:
        for name in ("q_proj", "k_proj"):
            if not hasattr(attn, name):
                raise TypeError(f"{type(attn).__name__} has no {name}; cannot read q/k for the attention probe")

    @contextlib.contextmanager
    def install(rec: AttentionRecord) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            for layer_id, attn in attentions:
                _hook_one(stack, rec, layer_id, attn, rows, key_padding)
            yield

    return install


def _hook_one(stack: contextlib.ExitStack, rec: AttentionRecord, layer_id: int, attn: nn.Module,
              rows: torch.Tensor, key_padding: torch.Tensor) -> None:
    head_dim = int(attn.head_dim)
    cache: dict[str, Any] = {}

    def on_q(_m: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        if in_backward():
            return
        idx = rows.unsqueeze(-1).expand(-1, -1, out.shape[-1])
        with outside_checkpoint():
            cache["q"] = out.gather(1, idx)  # [B, R, H * d]

    def on_k(_m: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        if not in_backward():
            cache["k"] = out  # [B, L, Hk * d]

    def on_attn_pre(m: nn.Module, args: tuple, kwargs: dict) -> None:
        if in_backward():
            return
        pe = kwargs.get("position_embeddings")
        if pe is None and len(args) > 1 and isinstance(args[1], tuple):
            pe = args[1]
        if pe is None:
            raise RuntimeError(f"cannot find the rotary embedding passed to {type(m).__name__} (layer {layer_id})")
        cache["pe"] = pe

    def on_attn(_m: nn.Module, _args: tuple, _out: Any) -> None:
        if in_backward():
            cache.clear()
            return
        with outside_checkpoint():
            q, k, (cos, sin) = cache.pop("q"), cache.pop("k"), cache.pop("pe")
            b, r = q.shape[:2]
            q = q.view(b, r, -1, head_dim).transpose(1, 2)
            k = k.view(b, k.shape[1], -1, head_dim).transpose(1, 2)
            if cos.shape[0] == 1 and b > 1:
                cos, sin = cos.expand(b, -1, -1), sin.expand(b, -1, -1)
            gidx = rows.unsqueeze(-1).expand(-1, -1, cos.shape[-1])
            q = apply_rotary(attn, q, cos.gather(1, gidx).to(q.dtype), sin.gather(1, gidx).to(q.dtype))
            k = apply_rotary(attn, k, cos.to(k.dtype), sin.to(k.dtype))
            mask = causal_row_mask(rows, k.shape[2], key_padding)
            rec.add_qk(q, k, rows, layer_id, mask=mask, scale=getattr(attn, "scaling", None),
                       rows_already_selected=True, kernel="sdpa")

    stack.enter_context(forward_hooks([attn.q_proj], on_q))
    stack.enter_context(forward_hooks([attn.k_proj], on_k))
    stack.enter_context(forward_pre_hooks([attn], on_attn_pre, with_kwargs=True))
    stack.enter_context(forward_hooks([attn], on_attn))
