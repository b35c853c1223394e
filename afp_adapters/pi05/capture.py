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

Host on SDPA (the adapter's default, :func:`use_sdpa`). ``compute_layer_complete`` calls the gemma module's
``eager_attention_forward`` by name, so one instance cannot be given another function; instead
:func:`use_sdpa` marks that policy's VLM attention modules (``_afp_attention = "sdpa"``) and installs, once per
process, a dispatcher under that name which runs :func:`gemma_sdpa_attention` for marked modules and the
original eager function, unchanged, for every other module (other Gemmas, other pi0.5 instances, pi0). A
capture on a marked policy gets no probabilities back (SDPA returns none) and reads the action rows through
SDPA as well (:meth:`afp.kit.AttentionRecord.add_qk` with ``kernel="sdpa"``, the values trick), under
:func:`afp.kit.outside_checkpoint` so a checkpoint's capture-free recompute saves what the forward saved.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, ContextManager, Iterator

import torch
import torch.nn.functional as F
from torch import nn

from afp.kit import AttentionRecord, outside_checkpoint
from afp.kit.paligemma import expert_layers as expert_layers_of
from afp.kit.paligemma import paligemma_with_expert as kit_paligemma_with_expert
from afp.kit.paligemma import vlm_layers

__all__ = [
    "expert_layers_of", "gemma_sdpa_attention", "host_attention", "paligemma_with_expert", "pi05_recorder",
    "use_sdpa", "vlm_layers",
]

_MARK = "_afp_pi05_capture"
_DISPATCH = "_afp_gemma_dispatch"  # on the dispatcher: the eager function it wraps
HOST_MARK = "_afp_attention"  # on a marked attention module: "sdpa"


def paligemma_with_expert(policy: nn.Module) -> nn.Module:
    """The policy's ``PaliGemmaWithExpertModel`` (a clear error for anything else)."""
    return kit_paligemma_with_expert(policy, "PI05Policy")


def gemma_sdpa_attention(module: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                         attention_mask: torch.Tensor | None, scaling: float, dropout: float = 0.0,
                         **kwargs: Any) -> tuple[torch.Tensor, None]:
    """gemma's ``eager_attention_forward`` through ``scaled_dot_product_attention``: ``(out [B, L, H, d], None)``.

    pi0.5's mask is additive (0 / about ``-2.4e38``), which every SDPA backend takes except CUDA flash, so a
    CUDA host gets the memory-efficient kernel; a row with no allowed key is uniform, as in eager.
    Grouped-query attention without copying keys (``enable_gqa``). Equal to the eager function to float
    rounding, values and gradients (tested; as in eager, a row with no allowed key passes its gradient into q
    and k through the additive mask).
    """
    mask = attention_mask
    if mask is not None:
        mask = mask[:, :, :, : key.shape[-2]]
        if mask.dtype != torch.bool:
            mask = mask.to(query.dtype)
    out = F.scaled_dot_product_attention(
        query, key, value, attn_mask=mask, dropout_p=dropout if module.training else 0.0, scale=scaling,
        enable_gqa=key.shape[1] != query.shape[1],
    )
    return out.transpose(1, 2).contiguous(), None


def _install_dispatch() -> None:
    """Put the marker-reading dispatcher under ``modeling_gemma.eager_attention_forward`` (once per process)."""
    from transformers.models.gemma import modeling_gemma

    current = modeling_gemma.eager_attention_forward
    if getattr(current, _DISPATCH, None) is not None:
        return
    if getattr(current, _MARK, False):
        raise RuntimeError("switch pi0.5 to SDPA outside an open attention capture")

    def eager_attention_forward(module: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                                attention_mask: torch.Tensor | None, scaling: float, dropout: float = 0.0,
                                **kwargs: Any) -> Any:
        if getattr(module, HOST_MARK, None) == "sdpa":
            return gemma_sdpa_attention(module, query, key, value, attention_mask, scaling, dropout, **kwargs)
        return current(module, query, key, value, attention_mask, scaling, dropout=dropout, **kwargs)

    eager_attention_forward.__doc__ = current.__doc__
    setattr(eager_attention_forward, _DISPATCH, current)
    modeling_gemma.eager_attention_forward = eager_attention_forward


def use_sdpa(policy: nn.Module) -> nn.Module:
    """Make this pi0.5 policy's joint attention run :func:`gemma_sdpa_attention` (idempotent); returns it.

    Marks the VLM layers' attention modules (``compute_layer_complete`` passes those), so other policies keep
    eager attention; saved checkpoints are unchanged (the adapter's ``load_policy`` marks a loaded one again).
    """
    _install_dispatch()
    for layer in vlm_layers(policy):
        setattr(layer.self_attn, HOST_MARK, "sdpa")
    return policy


def host_attention(policy: nn.Module) -> str:
    """``"sdpa"`` where :func:`use_sdpa` marked every VLM attention module of this policy, else ``"eager"``."""
    from transformers.models.gemma import modeling_gemma

    if not all(getattr(layer.self_attn, HOST_MARK, None) == "sdpa" for layer in vlm_layers(policy)):
        return "eager"
    fn = modeling_gemma.eager_attention_forward  # during a capture: its recording wrapper around the dispatcher
    while fn is not None and getattr(fn, _DISPATCH, None) is None:
        fn = getattr(fn, "_afp_wrapped", None)
    return "sdpa" if fn is not None else "eager"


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
            if li is None or li not in wanted or not joint:
                return out, weights
            if weights is not None:  # eager host: its probabilities
                rec.add_probs(weights, slice(q_len - chunk, q_len), li, where=f"pi0.5 layer {li}")
            else:  # SDPA host: the action rows through SDPA too
                rows = slice(q_len - chunk, q_len)
                mask = None if attention_mask is None else attention_mask[:, :, rows, : key.shape[2]]
                with outside_checkpoint():
                    rec.add_qk(query[:, :, rows], key, torch.arange(q_len - chunk, q_len, device=query.device), li,
                               mask=mask, scale=scaling, rows_already_selected=True, kernel="sdpa")
            return out, weights

        setattr(recording_attention, _MARK, True)
        setattr(recording_attention, "_afp_wrapped", orig)
        modeling_gemma.eager_attention_forward = recording_attention
        try:
            yield
        finally:
            modeling_gemma.eager_attention_forward = orig

    return install
