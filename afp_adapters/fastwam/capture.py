"""Reading FastWAM's joint attention at ``MoTLayer._mixed_attention`` (SDPA: no weights).

Every MoT layer runs one joint attention over ``[video tokens | action tokens]`` through
``_mixed_attention(q_cat, k_cat, v_cat, attention_mask)``, with q/k already rotated and a boolean MoT
mask (action rows see the first latent frame and all action tokens). During capture each counted
layer's ``_mixed_attention`` is shadowed by an *instance* attribute (:func:`afp.kit.patched_attributes`)
that hands the same q, k and mask to :meth:`afp.kit.AttentionRecord.add_qk` for the action rows, then
calls the original; on exit the attribute is deleted, so the class is never patched.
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
                wrapper = _recording(layer._mixed_attention, int(layer.num_heads), idx, rec, rows, total)
                stack.enter_context(patched_attributes(layer, "afp attention capture", _mixed_attention=wrapper))
            yield

    return install


def _recording(inner: Callable[..., torch.Tensor], heads: int, idx: int, rec: AttentionRecord, rows: torch.Tensor,
               total: int) -> Callable[..., torch.Tensor]:
    def wrapper(q_cat: torch.Tensor, k_cat: torch.Tensor, v_cat: torch.Tensor, attention_mask: torch.Tensor
                ) -> torch.Tensor:
        if q_cat.shape[1] == total:  # the joint [video | action] call (not the cached-inference paths)
            b, s, _ = q_cat.shape
            q = q_cat.view(b, s, heads, -1).transpose(1, 2)
            k = k_cat.view(b, k_cat.shape[1], heads, -1).transpose(1, 2)
            with outside_checkpoint():  # FastWAM may checkpoint the mixed attention
                rec.add_qk(q, k, rows.to(q.device), idx, mask=attention_mask.to(device=q.device))
        return inner(q_cat=q_cat, k_cat=k_cat, v_cat=v_cat, attention_mask=attention_mask)

    return wrapper
