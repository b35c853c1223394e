"""SmolVLA attention capture: a recording copy of its eager attention, installed on one model instance.

Every attention call of lerobot 0.6.1's ``SmolVLMWithExpertModel`` goes through
``self.get_attention_interface()``, which returns its ``eager_attention_forward``. Self-attention layers
make one call over ``[prefix; suffix]``; cross-attention layers make a prefix-only call, then the action
expert's queries attend to the (re-projected) prefix keys. The action-expert query rows are the suffix
(``chunk_size`` action tokens). While the capture is open, three *instance* attributes
(:func:`afp.kit.patched_attributes`) shadow the class methods: ``forward_attn_layer`` and
``forward_cross_attn_layer`` to know the layer and which of its calls carries the expert rows,
``get_attention_interface`` to read the probabilities. They are deleted on exit, also on error, so nothing
global is patched and other SmolVLA instances are untouched.

The recording attention computes exactly the eager function's operations (the loss is bit-identical) and
hands the softmax output to :meth:`afp.kit.AttentionRecord.add_probs` with the expert rows, which reduces
it to ``[B, N_img]`` with slices and means only (and keeps a float64 reference when asked), so autograd
keeps nothing beyond what the eager path keeps.

Host on SDPA (the adapter's default, :func:`use_sdpa`): lerobot 0.6.1 runs eager attention; afp can give one
model instance :func:`sdpa_attention` instead (the eager function's semantics through
``scaled_dot_product_attention``, an instance attribute ``get_attention_interface`` that stays), for direct and
AFP runs alike. A capture on such a host keeps SDPA for the forward and reads the expert rows through the
fused kernel too (:meth:`afp.kit.AttentionRecord.add_qk` with ``kernel="sdpa"``, the values trick); it takes
the SDPA attribute off for the block and puts the same object back on exit.
"""

from __future__ import annotations

import contextlib
import inspect
from collections import deque
from typing import Any, Callable, ContextManager, Iterator

import torch
import torch.nn.functional as F
from torch import nn

from afp.kit import AttentionRecord, patched_attributes

__all__ = [
    "PATCHED", "SdpaInterface", "expert_layers", "host_attention", "recording_eager_attention", "sdpa_attention",
    "smolvla_recorder", "use_sdpa", "vlm_with_expert",
]

PATCHED = ("forward_attn_layer", "forward_cross_attn_layer", "get_attention_interface")
_ALL = slice(None)


def vlm_with_expert(policy: nn.Module) -> nn.Module:
    """The policy's ``SmolVLMWithExpertModel`` (a clear error for anything else)."""
    try:
        return policy.model.vlm_with_expert
    except AttributeError as e:
        raise TypeError(f"expected a lerobot SmolVLAPolicy, got {type(policy).__name__}") from e


def expert_layers(model: nn.Module) -> list[nn.Module | None]:
    """The action-expert layer used at each VLM layer index (None where the expert skips it)."""
    models = [model.get_vlm_model().text_model, model.lm_expert]
    return model.get_model_layers(models)[1]


def recording_eager_attention(model: nn.Module, on_probs: Callable[[torch.Tensor], None]) -> Any:
    """``SmolVLMWithExpertModel.eager_attention_forward``'s exact operations, handing the softmax to ``on_probs``.

    Same ops in the same order and dtypes as lerobot 0.6.1, so outputs are bit-identical (tested against
    the original on the same inputs).
    """

    def attention(attention_mask, batch_size, head_dim, query_states, key_states, value_states):  # noqa: ANN001
        num_att_heads = model.num_attention_heads
        num_key_value_heads = model.num_key_value_heads
        num_key_value_groups = num_att_heads // num_key_value_heads
        sequence_length = key_states.shape[1]
        key_states = key_states[:, :, :, None, :].expand(
            batch_size, sequence_length, num_key_value_heads, num_key_value_groups, head_dim
        )
        key_states = key_states.reshape(batch_size, sequence_length, num_key_value_heads * num_key_value_groups, head_dim)
        value_states = value_states[:, :, :, None, :].expand(
            batch_size, sequence_length, num_key_value_heads, num_key_value_groups, head_dim
        )
        value_states = value_states.reshape(
            batch_size, sequence_length, num_key_value_heads * num_key_value_groups, head_dim
        )
        query_states = query_states.to(dtype=torch.float32)
        key_states = key_states.to(dtype=torch.float32)
        query_states = query_states.transpose(1, 2)
        key_states = key_states.transpose(1, 2)
        att_weights = torch.matmul(query_states, key_states.transpose(2, 3))
        att_weights *= head_dim**-0.5
        att_weights = att_weights.to(dtype=torch.float32)
        big_neg = torch.finfo(att_weights.dtype).min
        masked_att_weights = torch.where(attention_mask[:, None, :, :], att_weights, big_neg)
        probs = nn.functional.softmax(masked_att_weights, dim=-1)
        on_probs(probs)
        probs = probs.to(dtype=value_states.dtype)
        att_output = torch.matmul(probs, value_states.permute(0, 2, 1, 3))
        att_output = att_output.permute(0, 2, 1, 3)
        att_output = att_output.reshape(batch_size, -1, num_key_value_heads * num_key_value_groups * head_dim)
        return att_output

    return attention


def sdpa_attention(attention_mask: torch.Tensor, batch_size: int, head_dim: int, query_states: torch.Tensor,
                   key_states: torch.Tensor, value_states: torch.Tensor) -> torch.Tensor:
    """``SmolVLMWithExpertModel.eager_attention_forward`` through ``scaled_dot_product_attention``.

    Same inputs (``[B, L, H, d]`` states, a boolean ``[B, Lq, Lk]`` mask, True = attend) and output. The mask
    becomes the additive ``0 / finfo.min`` mask the eager function's ``torch.where`` stands for, so a query
    row with no allowed key is uniform over all keys there too (a boolean mask would give NaN or zeros), and
    CUDA gets the memory-efficient kernel (its flash kernel takes no arbitrary mask). Grouped-query attention
    without copying keys (``enable_gqa``). Equal to the eager function to float rounding (tested), values and
    gradients, except the gradient into q and k through a row with no allowed key (a padded token: eager's
    ``torch.where`` passes none, the additive mask does); nothing reads those rows, so training is the same.
    """
    dtype = value_states.dtype
    q = query_states.to(dtype).transpose(1, 2)
    k = key_states.to(dtype).transpose(1, 2)
    v = value_states.transpose(1, 2)
    mask = torch.where(attention_mask[:, None], 0.0, torch.finfo(dtype).min).to(dtype)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=head_dim**-0.5, enable_gqa=k.shape[1] != q.shape[1])
    return out.transpose(1, 2).reshape(batch_size, -1, q.shape[1] * head_dim)


class SdpaInterface:
    """What ``get_attention_interface`` is on a model given :func:`use_sdpa`: returns :func:`sdpa_attention`.

    A plain picklable object (not a closure), so ``deepcopy`` and ``torch.save`` of the policy keep working.
    """

    def __call__(self) -> Callable[..., torch.Tensor]:
        return sdpa_attention


def use_sdpa(policy_or_model: nn.Module) -> nn.Module:
    """Make one SmolVLA instance run :func:`sdpa_attention` (idempotent); returns the argument.

    An instance attribute, so other SmolVLA instances keep eager attention. Saved checkpoints are unchanged
    (LeRobot's loader gives an eager model; the adapter's ``load_policy`` applies this again).
    """
    model = policy_or_model if hasattr(policy_or_model, "eager_attention_forward") else vlm_with_expert(policy_or_model)
    current = model.__dict__.get("get_attention_interface")
    if current is not None and not isinstance(current, SdpaInterface):
        raise RuntimeError("this SmolVLA model's attention is patched already (an open capture?); "
                           "switch to SDPA outside a capture")
    if current is None:
        model.__dict__["get_attention_interface"] = SdpaInterface()
    return policy_or_model


def host_attention(model: nn.Module) -> str:
    """``"sdpa"`` where :func:`use_sdpa` switched this ``SmolVLMWithExpertModel``, else ``"eager"`` (lerobot's)."""
    return "sdpa" if isinstance(model.__dict__.get("get_attention_interface"), SdpaInterface) else "eager"


def recording_sdpa_attention(on_qk: Callable[[torch.Tensor, torch.Tensor, torch.Tensor, int], None]) -> Any:
    """:func:`sdpa_attention` that first hands ``(q [B, L, H, d], k [B, L, Hk, d], mask, head_dim)`` to ``on_qk``."""

    def attention(attention_mask, batch_size, head_dim, query_states, key_states, value_states):  # noqa: ANN001
        on_qk(query_states.to(value_states.dtype), key_states.to(value_states.dtype), attention_mask, head_dim)
        return sdpa_attention(attention_mask, batch_size, head_dim, query_states, key_states, value_states)

    return attention


class _Plan:
    """Which attention calls of the running layer carry the expert rows (a queue of row slices or None)."""

    def __init__(self) -> None:
        self.rows: deque[slice | None] = deque()
        self.layer = -1


def _wrap_layer(orig: Callable[..., Any], kind: str, plan: _Plan, layers: set[int]) -> Callable[..., Any]:
    sig = inspect.signature(orig)

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        bound = sig.bind(*args, **kwargs)
        bound.apply_defaults()
        a = bound.arguments
        layer_idx, embeds, model_layers = int(a["layer_idx"]), a["inputs_embeds"], a["model_layers"]
        has_expert = model_layers[1][layer_idx] is not None
        has_suffix = len(embeds) > 1 and embeds[1] is not None and has_expert
        want = has_suffix and layer_idx in layers
        if kind == "self":
            # One call over the concatenated streams; the expert rows are the last len(suffix) rows.
            calls: list[slice | None] = [slice(-embeds[1].shape[1], None) if want else None]
        else:
            prefix_call = len(embeds) == 2 and not a["past_key_values"]
            calls = ([None] if prefix_call else []) + ([_ALL if want else None] if has_expert else [])
        plan.rows = deque(calls)
        plan.layer = layer_idx
        try:
            result = orig(*args, **kwargs)
            if plan.rows:
                raise RuntimeError(
                    f"SmolVLA layer {layer_idx} ({kind}) made fewer attention calls than expected; this lerobot "
                    "version's SmolVLMWithExpertModel differs from the one the adapter was written for"
                )
            return result
        finally:
            plan.rows.clear()

    return wrapped


def smolvla_recorder(policy: nn.Module, layers: list[int]) -> Callable[[AttentionRecord], ContextManager[None]]:
    """An installer for :func:`afp.kit.recording`: records ``layers``' expert rows of ``policy`` into the record."""
    model = vlm_with_expert(policy)
    wanted = set(layers)

    @contextlib.contextmanager
    def install(rec: AttentionRecord) -> Iterator[None]:
        plan = _Plan()

        def on_probs(probs: torch.Tensor) -> None:
            rows = plan.rows.popleft() if plan.rows else None
            if rows is not None:
                rec.add_probs(probs, rows, plan.layer, where=f"SmolVLA layer {plan.layer}")

        def on_qk(q: torch.Tensor, k: torch.Tensor, mask: torch.Tensor, head_dim: int) -> None:
            rows = plan.rows.popleft() if plan.rows else None
            if rows is None:
                return
            positions = torch.arange(q.shape[1], device=q.device)[rows]
            rec.add_qk(q.transpose(1, 2)[:, :, rows], k.transpose(1, 2), positions, plan.layer,
                       mask=mask[:, None, rows], scale=head_dim**-0.5, rows_already_selected=True, kernel="sdpa")

        cls = type(model)
        sdpa_host = host_attention(model) == "sdpa"
        attention = recording_sdpa_attention(on_qk) if sdpa_host else recording_eager_attention(model, on_probs)
        host = model.__dict__.pop("get_attention_interface") if sdpa_host else None
        try:
            with patched_attributes(
                model, "SmolVLA attention capture",
                forward_attn_layer=_wrap_layer(cls.forward_attn_layer.__get__(model), "self", plan, wanted),
                forward_cross_attn_layer=_wrap_layer(cls.forward_cross_attn_layer.__get__(model), "cross", plan,
                                                     wanted),
                get_attention_interface=lambda: attention,
            ):
                yield
        finally:
            if host is not None:
                model.__dict__["get_attention_interface"] = host

    return install

