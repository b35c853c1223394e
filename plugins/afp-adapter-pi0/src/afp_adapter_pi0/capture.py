"""Attention capture for pi0: the action tokens' attention over every camera's image tokens.

Where pi0 computes it. In a training forward, ``PaliGemmaWithExpertModel.forward`` gets both streams
(``inputs_embeds=[prefix, suffix]``) and, per layer, ``compute_layer_complete`` projects the prefix with the
VLM layer and the suffix with the expert layer, concatenates queries and keys, applies RoPE with the joint
``position_ids`` and runs one eager attention over ``[images, language | state, actions]`` with the 4-D
additive mask pi0 built. The probabilities are dropped there (``att_output, _ = ...``).

How afp reads it, without patching anything global. Forward hooks on three ``nn.Linear`` instances per
counted layer (the VLM's ``k_proj``, the expert's ``q_proj`` and ``k_proj``) keep their outputs, and this
policy's ``PaliGemmaWithExpertModel`` instance gets a ``forward`` attribute that notes the call's mask and
position ids, then runs the class's own ``forward`` (pi0 calls ``paligemma_with_expert.forward(...)``
directly, so a module pre-hook would never fire; the instance attribute is deleted on exit). When the
expert's ``k_proj`` has run, the layer's keys and the action rows' queries are complete: RoPE is applied
with the model's own rotary module and ``apply_rotary_pos_emb``, and :meth:`afp.kit.AttentionRecord.add_qk`
recomputes softmax rows for the last ``chunk_size`` queries only (the action tokens; the state token and
the prefix rows are not read). The values equal the rows of pi0's eager probabilities (a test compares
them), the result keeps its graph into the q/k projections, and every hook is removed on exit.

Calls with one stream only (prefix-only or suffix-only, as in ``sample_actions``) pass unrecorded, and
so do recomputes inside backward (gradient checkpointing): the probe runs under
:func:`afp.kit.outside_checkpoint`, so a checkpointed layer saves what it saves without the capture.
"""

from __future__ import annotations

import inspect
from typing import Any, ContextManager

import torch
from torch import nn

from afp.kit import (
    AttentionRecord,
    TokenGrid,
    forward_hooks,
    in_backward,
    outside_checkpoint,
    patched_attributes,
    recording,
)
from afp.kit.paligemma import expert_layers, vlm_layers
from afp.kit.paligemma import paligemma_with_expert as kit_paligemma_with_expert

__all__ = ["capture_action_attention", "expert_layers", "paligemma_with_expert", "vlm_layers"]


def paligemma_with_expert(policy: nn.Module) -> nn.Module:
    return kit_paligemma_with_expert(policy, "PI0Policy")


def capture_action_attention(
    policy: nn.Module, grid: TokenGrid, layers: list[int], *, reference: bool = False
) -> ContextManager[AttentionRecord]:
    """Record a-bar of the action rows of ``layers`` for joint (training) passes run inside the block."""
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    pwe = paligemma_with_expert(policy)
    rotary = pwe.paligemma.model.language_model.rotary_emb
    chunk = int(policy.config.chunk_size)
    vlm, expert = vlm_layers(policy), expert_layers(policy)
    role: dict[int, tuple[str, int]] = {}
    for i in layers:
        role[id(vlm[i].self_attn.k_proj)] = ("k_prefix", i)
        role[id(expert[i].self_attn.q_proj)] = ("q_suffix", i)
        role[id(expert[i].self_attn.k_proj)] = ("k_suffix", i)
    projections = [m for i in layers for m in (vlm[i].self_attn.k_proj, expert[i].self_attn.q_proj,
                                               expert[i].self_attn.k_proj)]
    own_forward = pwe.forward  # the class's forward, bound to this instance
    signature = inspect.signature(own_forward)
    call: dict[Any, Any] = {}  # the joint call in flight: mask, position ids, per-layer projections

    def noting_forward(*args: Any, **kwargs: Any) -> Any:
        a = signature.bind(*args, **kwargs).arguments
        embeds = a.get("inputs_embeds")
        call.clear()
        if not in_backward() and embeds is not None and embeds[0] is not None and embeds[1] is not None:
            call.update(mask=a.get("attention_mask"), positions=a.get("position_ids"))
        try:  # one stream only (inference) or a checkpoint recompute leaves ``call`` empty: nothing recorded
            return own_forward(*args, **kwargs)
        finally:
            call.clear()

    def install(rec: AttentionRecord) -> ContextManager[None]:
        def on_projection(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
            if not call:
                return
            kind, i = role[id(module)]
            call[(kind, i)] = output
            if kind == "k_suffix":
                with outside_checkpoint():
                    record_layer(rec, i, call.pop(("q_suffix", i)), call.pop(("k_prefix", i)), call.pop((kind, i)))

        return forward_hooks(projections, on_projection)

    def record_layer(rec: AttentionRecord, i: int, q_suffix: torch.Tensor, k_prefix: torch.Tensor,
                     k_suffix: torch.Tensor) -> None:
        attn = vlm[i].self_attn  # compute_layer_complete scales with the VLM layer's ``scaling``
        hd = attn.head_dim
        b, ls = q_suffix.shape[:2]
        q = q_suffix.view(b, ls, -1, hd).transpose(1, 2)[:, :, ls - chunk:]  # [B, H, chunk, d]
        k = torch.cat([k_prefix.view(b, k_prefix.shape[1], -1, hd), k_suffix.view(b, ls, -1, hd)], dim=1)
        k = k.transpose(1, 2)  # [B, Hk, L, d]
        if "rope" not in call:
            call["rope"] = rotary(k, call["positions"])
        cos, sin = call["rope"]
        q, _ = apply_rotary_pos_emb(q, q, cos[:, -chunk:], sin[:, -chunk:])
        k, _ = apply_rotary_pos_emb(k, k, cos, sin)
        mask = call["mask"]
        if mask is not None:
            mask = mask[..., -chunk:, :]  # the action rows of pi0's additive [B, 1, L, L] mask
        rec.add_qk(q, k, None, i, mask=mask, scale=float(attn.scaling), rows_already_selected=True)

    return recording(grid, reference, patched_attributes(pwe, "pi0 attention capture", forward=noting_forward), install)
