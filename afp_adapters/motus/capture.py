"""Reading Motus's joint attention: the action rows of ``[video | action | understanding]`` per layer.

Each MoT layer calls its video block's ``self_attn(x, seq_lens, grid_sizes, freqs, action_q=, action_k=,
action_v=, und_q=, und_k=, und_v=, attn_mask=)``, which RMS-norms and rotates (3-D RoPE) the video
q/k, concatenates the three modalities and runs flash attention (no weights). Three hooks per layer,
all removed when the capture exits (also on error), nothing patched:

- a pre-hook on ``self_attn`` keeps the call's arguments (action/understanding q/k, RoPE inputs, mask);
- a hook on ``self_attn.norm_k`` keeps the normed video keys, the very tensor the attention uses;
- a post-hook rotates those keys with the host module's own ``rope_apply`` and hands the action rows'
  queries and all keys to :meth:`afp.kit.AttentionRecord.add_qk` with ``kernel="sdpa"`` (full-key softmax
  through SDPA, the values trick; image columns kept). Motus's flash attention takes no arbitrary mask either,
  so a fused kernel that does (SDPA: CPU flash, CUDA memory-efficient) reads the rows.

``attn_mask`` may be a tensor (SDPA conventions) or one of Motus's dict masks (``"extended_prefix_isolation"``,
``"extended_chunk_causal"``, which Motus runs as several flash-attention calls over index sets);
:func:`dict_mask_allowed` turns a dict mask into the boolean "may attend" rows it stands for.
"""

from __future__ import annotations

import contextlib
import sys
from typing import Any, Callable, ContextManager, Iterator, Mapping, Sequence

import torch
from torch import nn

from afp.kit import AttentionRecord, forward_hooks, forward_pre_hooks, outside_checkpoint

DICT_MASK_TYPES = ("extended_prefix_isolation", "extended_chunk_causal")
_CALL_ARGS = ("x", "seq_lens", "grid_sizes", "freqs")


def _ranges(*pairs: tuple[int, int]) -> list[int]:
    out: list[int] = []
    for a, b in pairs:
        out.extend(range(int(a), int(b)))
    return out


def dict_mask_allowed(mask: Mapping[str, Any], rows: torch.Tensor, total: int) -> torch.Tensor:
    """Boolean ``[R, total]``: which keys each query row ``rows`` (joint positions) may attend to.

    The semantics are those of Motus's ``WanSelfAttention`` for its dict masks: prefix queries (the
    first ``prefix_video_token_len`` video tokens, the action tokens before ``future_action_start`` and all
    understanding tokens) see only prefix keys; future tokens see every key (``extended_prefix_isolation``)
    or the prefix, the earlier chunks and their own chunk (``extended_chunk_causal``). Without future
    tokens everything sees everything.
    """
    kind = mask.get("type")
    if kind not in DICT_MASK_TYPES:
        raise ValueError(f"unknown Motus attention mask type {kind!r}; afp reads {DICT_MASK_TYPES}")
    lv, la, lu = (int(mask[k]) for k in ("video_token_len", "action_token_len", "und_token_len"))
    if lv + la + lu != total:
        raise ValueError(f"Motus mask length {lv + la + lu} != joint sequence length {total}")
    pv = int(mask["prefix_video_token_len"])
    fa0, fa1 = int(mask["future_action_start"]), int(mask["future_action_end"])
    prefix = _ranges((0, min(pv, lv)), (lv, lv + fa0), (lv + la, total))
    future = _ranges((pv, lv), (lv + fa0, lv + fa1))
    allowed = torch.zeros(total, total, dtype=torch.bool)
    if not future:
        allowed[:] = True
    else:
        p = torch.tensor(prefix, dtype=torch.long)
        allowed[p.unsqueeze(1), p.unsqueeze(0)] = True
        chunks = (mask.get("future_chunk_ranges") or []) if kind == "extended_chunk_causal" else []
        seen, applied = list(prefix), False
        for cr in chunks:
            idx = _ranges((cr.get("video_start", 0), cr.get("video_end", 0)),
                          (cr.get("action_start", 0), cr.get("action_end", 0)))
            if not idx:
                continue
            seen, applied = seen + idx, True
            allowed[torch.tensor(idx).unsqueeze(1), torch.tensor(seen).unsqueeze(0)] = True
        if not applied:  # no chunk ranges: future tokens see every key
            allowed[torch.tensor(future, dtype=torch.long)] = True
    return allowed[rows.cpu()].to(rows.device)


def mask_rows(mask: Any, rows: torch.Tensor, total: int) -> torch.Tensor | None:
    """The rows ``rows`` of a joint-attention mask (tensor or Motus dict), shaped ``[..., R, L]``."""
    if mask is None:
        return None
    if isinstance(mask, Mapping):
        return dict_mask_allowed(mask, rows, total)
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"Motus attn_mask must be None, a tensor or a dict mask, got {type(mask).__name__}")
    if mask.dim() >= 2 and mask.shape[-2] == total:
        return mask.index_select(-2, rows.to(mask.device))
    return mask  # a single broadcast row


def joint_attention(attns: Sequence[tuple[int, nn.Module]], segment_rows: torch.Tensor
                    ) -> Callable[[AttentionRecord], ContextManager[None]]:
    """An installer for :func:`afp.kit.recording`: hooks on each ``(layer index, self_attn)``."""

    def install(rec: AttentionRecord) -> ContextManager[None]:
        return _hooks(attns, segment_rows, rec)

    return install


@contextlib.contextmanager
def _hooks(attns: Sequence[tuple[int, nn.Module]], segment_rows: torch.Tensor, rec: AttentionRecord) -> Iterator[None]:
    layer_of = {id(m): i for i, m in attns}
    owner = {id(m.norm_k): m for _, m in attns}
    ropes = {id(m): _rope_of(m) for _, m in attns}
    caches: dict[int, dict[str, Any]] = {id(m): {} for _, m in attns}

    def pre(m: nn.Module, args: tuple, kwargs: dict) -> None:
        cache = caches[id(m)]
        cache.clear()
        cache.update(zip(_CALL_ARGS, args))
        cache.update(kwargs)

    def on_norm_k(norm: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        caches[id(owner[id(norm)])]["k_video"] = out

    def post(m: nn.Module, _args: tuple, _kwargs: dict, _out: Any) -> None:
        with outside_checkpoint():  # Motus may checkpoint whole MoT layers (activation_checkpointing)
            _record(m, caches[id(m)], ropes[id(m)], layer_of[id(m)], segment_rows, rec)

    modules = [m for _, m in attns]
    with forward_pre_hooks(modules, pre, with_kwargs=True), \
            forward_hooks([m.norm_k for m in modules], on_norm_k), \
            forward_hooks(modules, post, with_kwargs=True):
        yield


def _rope_of(attn: nn.Module) -> Callable[..., torch.Tensor]:
    rope = getattr(sys.modules.get(type(attn).__module__), "rope_apply", None)
    if rope is None:
        raise TypeError(f"cannot find rope_apply next to {type(attn).__name__} ({type(attn).__module__}); "
                        "the probe rotates the video keys with the host's own RoPE")
    return rope


def _record(m: nn.Module, cache: dict[str, Any], rope: Callable[..., torch.Tensor], idx: int,
            segment_rows: torch.Tensor, rec: AttentionRecord) -> None:
    aq, ak = cache.get("action_q"), cache.get("action_k")
    if aq is None or "k_video" not in cache:  # a call without action tokens (video-only inference)
        cache.clear()
        return
    b, s = cache["x"].shape[:2]
    n = int(m.num_heads)
    k_video = rope(cache["k_video"].view(b, s, n, -1), cache["grid_sizes"], cache["freqs"])
    keys = [k_video, ak]
    if cache.get("und_k") is not None:
        keys.append(cache["und_k"])
    k = torch.cat([t.to(k_video.dtype) for t in keys], dim=1).transpose(1, 2)  # [B, n, L, d]
    rows = segment_rows.to(aq.device)
    q = aq.transpose(1, 2)[:, :, rows].to(k.dtype)  # the action tokens' queries, [B, n, R, d]
    mask = mask_rows(cache.get("attn_mask"), rows + s, k.shape[2])
    rec.add_qk(q, k, rows + s, idx, mask=mask, rows_already_selected=True, kernel="sdpa")
    cache.clear()
