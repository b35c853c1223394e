"""pi0.5 attention capture: the probabilities gemma's eager attention returns, read for the action rows.

In training, every layer of lerobot 0.6.1's ``PaliGemmaWithExpertModel`` runs ``compute_layer_complete``:
the VLM's and the expert's queries/keys are concatenated and one call to
``transformers.models.gemma.modeling_gemma.eager_attention_forward`` (looked up on that module at call
time) returns the output *and* the probabilities, which lerobot drops. While the capture is open, that
module attribute is a wrapper (restored in ``finally``, also on error): it calls the original unchanged
and hands the returned probabilities of the action rows (the last ``chunk_size`` query rows; pi0.5's
suffix tokens see the whole prefix and each other) to :meth:`afp.kit.AttentionRecord.add_probs`.
Calls from other modules (another Gemma, another pi0.5 instance), or with another query length
(prefix-only inference), pass through unrecorded. A module function cannot be shadowed per instance,
so the swap is process-wide while open: do not run another Gemma model in a second thread during a
captured forward.

Gradient checkpointing (``gradient_checkpointing=True``): only forward-pass records count (a recompute
inside backward is ignored by the record), and the reduction saves no tensors, so a recompute without
the capture matches the forward that had it.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, ContextManager, Iterator

import torch
from torch import nn

from afp.kit import AttentionRecord
from afp.kit.paligemma import expert_layers as expert_layers_of
from afp.kit.paligemma import paligemma_with_expert as kit_paligemma_with_expert
from afp.kit.paligemma import vlm_layers

__all__ = ["paligemma_with_expert", "vlm_layers", "expert_layers_of", "pi05_recorder"]

_MARK = "_afp_pi05_capture"


def paligemma_with_expert(policy: nn.Module) -> nn.Module:
    """The policy's ``PaliGemmaWithExpertModel`` (a clear error for anything else)."""
    return kit_paligemma_with_expert(policy, "PI05Policy")


def pi05_recorder(
    policy: nn.Module, layers: list[int], *, query_len: int | None = None
) -> Callable[[AttentionRecord], ContextManager[None]]:
    """An installer for :func:`afp.kit.recording`. ``query_len``: record only calls with that many queries."""
    chunk = int(policy.config.chunk_size)
    layer_of = {id(layer.self_attn): i for i, layer in enumerate(vlm_layers(policy))}
    wanted = set(layers)

    @contextlib.contextmanager
    def install(rec: AttentionRecord) -> Iterator[None]:
        from transformers.models.gemma import modeling_gemma

        orig = modeling_gemma.eager_attention_forward
        if getattr(orig, _MARK, False):
            raise RuntimeError("pi0.5 attention capture is already active (nested capture)")

        def recording_attention(module: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                                attention_mask: torch.Tensor | None, scaling: float, dropout: float = 0.0,
                                **kwargs: Any) -> Any:
            out, weights = orig(module, query, key, value, attention_mask, scaling, dropout=dropout, **kwargs)
            li = layer_of.get(id(module))
            q_len = query.shape[2]
            joint = q_len > chunk and key.shape[2] == q_len and (query_len is None or q_len == query_len)
            if li is not None and li in wanted and joint and weights is not None:
                rec.add_probs(weights, slice(q_len - chunk, q_len), li, where=f"pi0.5 layer {li}")
            return out, weights

        setattr(recording_attention, _MARK, True)
        modeling_gemma.eager_attention_forward = recording_attention
        try:
            yield
        finally:
            modeling_gemma.eager_attention_forward = orig

    return install
