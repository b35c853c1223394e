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
"""

from __future__ import annotations

import contextlib
import inspect
from collections import deque
from typing import Any, Callable, ContextManager, Iterator

import torch
from torch import nn

from afp.kit import AttentionRecord, patched_attributes

__all__ = ["PATCHED", "vlm_with_expert", "expert_layers", "recording_eager_attention", "smolvla_recorder"]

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

        cls = type(model)
        attention = recording_eager_attention(model, on_probs)
        with patched_attributes(
            model, "SmolVLA attention capture",
            forward_attn_layer=_wrap_layer(cls.forward_attn_layer.__get__(model), "self", plan, wanted),
            forward_cross_attn_layer=_wrap_layer(cls.forward_cross_attn_layer.__get__(model), "cross", plan, wanted),
            get_attention_interface=lambda: attention,
        ):
            yield

    return install

