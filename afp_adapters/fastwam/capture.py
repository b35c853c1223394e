"""Reading FastWAM's joint attention at ``MoTLayer._mixed_attention`` (SDPA: no weights).

Every MoT layer runs one joint attention over ``[video tokens | action tokens]`` through
``_mixed_attention(q_cat, k_cat, v_cat, attention_mask)``, with q/k already rotated and a boolean MoT
mask (action rows see the first latent frame and all action tokens), through
``scaled_dot_product_attention`` (``fastwam_masked_attention``, in float32 when ``fp32_attention``). During
capture each counted layer's ``_mixed_attention`` is shadowed by an *instance* attribute
(:func:`afp.kit.patched_attributes`) that hands the same q, k (in the dtype the host's attention uses) and mask
to :meth:`afp.kit.AttentionRecord.add_qk` for the action rows with ``kernel="sdpa"`` (the host's own kind of
kernel: the values trick), then calls the original; on exit the attribute is deleted, so the class is never
patched.
"""

from __future__ import annotations

import contextlib
from typing import Callable, ContextManager, Iterator, Sequence

import torch
from torch import nn

from afp.kit import AttentionRecord, outside_checkpoint, patched_attributes


def mixed_attention(layers: Sequence[tuple[int, nn.Module]], rows: torch.Tensor
                    ) -> Callable[[AttentionRecord], ContextManager[None]]:
    """An installer for :func:`afp.kit.recording`: wrappers on each ``(layer index, MoTLayer)``."""

    @contextlib.contextmanager
    def install(rec: AttentionRecord) -> Iterator[None]:
        total = int(rows[-1]) + 1
        with contextlib.ExitStack() as stack:
            for idx, layer in layers:
                fp32 = bool(getattr(layer, "fp32_attention", False))
                wrapper = _recording(layer._mixed_attention, int(layer.num_heads), idx, rec, rows, total, fp32)
                stack.enter_context(patched_attributes(layer, "afp attention capture", _mixed_attention=wrapper))
            yield

    return install


def _recording(inner: Callable[..., torch.Tensor], heads: int, idx: int, rec: AttentionRecord, rows: torch.Tensor,
               total: int, fp32: bool) -> Callable[..., torch.Tensor]:
    def wrapper(q_cat: torch.Tensor, k_cat: torch.Tensor, v_cat: torch.Tensor, attention_mask: torch.Tensor
                ) -> torch.Tensor:
        if q_cat.shape[1] == total:  # the joint [video | action] call (not the cached-inference paths)
            b, s, _ = q_cat.shape
            dtype = torch.float32 if fp32 else v_cat.dtype  # what fastwam_masked_attention computes in
            q = q_cat.view(b, s, heads, -1).transpose(1, 2).to(dtype)
            k = k_cat.view(b, k_cat.shape[1], heads, -1).transpose(1, 2).to(dtype)
            with outside_checkpoint():  # FastWAM may checkpoint the mixed attention
                rec.add_qk(q, k, rows.to(q.device), idx, mask=attention_mask.to(device=q.device), kernel="sdpa")
        return inner(q_cat=q_cat, k_cat=k_cat, v_cat=v_cat, attention_mask=attention_mask)

    return wrapper
