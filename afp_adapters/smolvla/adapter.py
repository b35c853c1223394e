"""SmolVLA (lerobot 0.6.1) adapter: AFP on the action expert's attention over every camera's image tokens.

Where the attention is read. Every attention call of ``SmolVLMWithExpertModel`` goes through
``self.get_attention_interface()``, which returns its ``eager_attention_forward``. Self-attention layers
make one call over ``[prefix; suffix]``; cross-attention layers make a prefix-only call, then the action
expert's queries attend to the (re-projected) prefix keys. The action-expert query rows are the suffix
(``chunk_size`` action tokens). During capture three *instance* attributes shadow the class methods
(``forward_attn_layer``/``forward_cross_attn_layer`` to know the layer and which call carries the expert
rows, ``get_attention_interface`` to read the probabilities); leaving the context deletes them, also on
error, so nothing global is ever patched and other SmolVLA instances are untouched.

The recording attention function computes exactly the eager function's operations (the loss is
bit-identical, see the tests) and reduces the softmax output to ``[B, N_img]`` per layer at once, with
slices and means only, so autograd keeps nothing beyond what the eager path keeps. lerobot 0.6.1's SmolVLA
has no gradient checkpointing; records made inside a backward pass would be ignored anyway.

Which layers count. a-bar averages the layers whose action-expert queries are *trained*: every layer
index that has an expert layer (``num_expert_layers`` may make some ``None``) whose query or key
projection requires grad. With the default ``train_expert_only=True`` that is every expert layer; the
frozen VLM layers' own queries are prefix rows and are never read. ``SmolVLAAdapter(layers=[...])``
restricts the set.

Token grid. Prefix = per camera ``[<fake><global>]? image tokens [<fake>]?`` (the bracketed special tokens
only with ``add_image_special_tokens``), then language, then one state token. A camera's image tokens are
the ``(image_size / patch_size / scale_factor)^2`` pixel-shuffled SigLIP patches in raster order (8x8 for
``smolvla_base``: 512 px, patch 16, scale 4). Images are fitted with ``resize_with_pad`` to
``resize_imgs_with_padding`` (stored as (width, height)), padding left and top.
"""

from __future__ import annotations

import contextlib
import inspect
from collections import deque
from typing import Any, ContextManager, Iterator, Mapping

import torch
from torch import nn

from afp.kit.probe import LayerProbes
from afp.protocol import ImageFit, TokenGrid, ViewGrid
from afp.kit.reduce import check_key_length, reduce_action_rows, requires_grad_any, view_column_slices
from afp.kit.lerobot_vla import LeRobotVLAAdapter

PATCHED = ("forward_attn_layer", "forward_cross_attn_layer", "get_attention_interface")
_ALL = slice(None)


def _vlm_with_expert(policy: nn.Module) -> nn.Module:
    try:
        return policy.model.vlm_with_expert
    except AttributeError as e:
        raise TypeError(f"expected a lerobot SmolVLAPolicy, got {type(policy).__name__}") from e


def expert_layers(model: nn.Module) -> list[nn.Module | None]:
    """The action-expert layer used at each VLM layer index (None where the expert skips it)."""
    models = [model.get_vlm_model().text_model, model.lm_expert]
    return model.get_model_layers(models)[1]


def recording_eager_attention(model: nn.Module, on_probs: Any) -> Any:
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


class SmolVLACapture:
    """Context manager recording a-bar of one SmolVLA model's forward passes into a :class:`LayerProbes`."""

    def __init__(self, policy: nn.Module, grid: TokenGrid, layers: list[int]) -> None:
        self.model = _vlm_with_expert(policy)
        self.grid = grid
        self.layers = set(layers)
        self.columns = view_column_slices(grid)
        self.probes = LayerProbes()
        self._plan: deque[slice | None] = deque()
        self._layer = -1

    def _wrap_layer(self, orig: Any, kind: str) -> Any:
        sig = inspect.signature(orig)

        def wrapped(*args: Any, **kwargs: Any) -> Any:
            bound = sig.bind(*args, **kwargs)
            bound.apply_defaults()
            a = bound.arguments
            layer_idx, embeds, model_layers = int(a["layer_idx"]), a["inputs_embeds"], a["model_layers"]
            has_suffix = len(embeds) > 1 and embeds[1] is not None and model_layers[1][layer_idx] is not None
            want = has_suffix and layer_idx in self.layers
            if kind == "self":
                # One call over the concatenated streams; the expert rows are the last len(suffix) rows.
                plan: list[slice | None] = [slice(-embeds[1].shape[1], None) if want else None]
            else:
                prefix_call = len(embeds) == 2 and not a["past_key_values"]
                plan = ([None] if prefix_call else []) + ([_ALL if want else None] if model_layers[1][layer_idx] is not None else [])
            self._plan = deque(plan)
            self._layer = layer_idx
            try:
                result = orig(*args, **kwargs)
                if self._plan:
                    raise RuntimeError(
                        f"SmolVLA layer {layer_idx} ({kind}) made fewer attention calls than expected; this lerobot "
                        "version's SmolVLMWithExpertModel differs from the one the adapter was written for"
                    )
                return result
            finally:
                self._plan.clear()

        return wrapped

    def _on_probs(self, probs: torch.Tensor) -> None:
        rows = self._plan.popleft() if self._plan else None
        if rows is None:
            return
        check_key_length(probs.shape[-1], self.grid, f"SmolVLA layer {self._layer}")
        self.probes.add(reduce_action_rows(probs, rows, self.columns), self._layer)

    def __enter__(self) -> LayerProbes:
        m = self.model
        if any(name in m.__dict__ for name in PATCHED):
            raise RuntimeError("attention capture is already active on this SmolVLA model (nested capture)")
        attention = recording_eager_attention(m, self._on_probs)
        try:
            m.forward_attn_layer = self._wrap_layer(type(m).forward_attn_layer.__get__(m), "self")
            m.forward_cross_attn_layer = self._wrap_layer(type(m).forward_cross_attn_layer.__get__(m), "cross")
            m.get_attention_interface = lambda: attention
        except BaseException:
            self._restore()
            raise
        return self.probes

    def _restore(self) -> None:
        for name in PATCHED:
            self.model.__dict__.pop(name, None)

    def __exit__(self, *exc: Any) -> None:
        self._restore()


class SmolVLAAdapter(LeRobotVLAAdapter):
    """AFP adapter for ``lerobot.policies.smolvla.SmolVLAPolicy``.

    ``build_policy(meta, {"tiny": True, ...})`` builds an offline tiny SmolVLA (see
    :mod:`afp_adapters.smolvla.tiny`); ``{"tiny": {"text_layers": 2, ...}}`` changes its sizes; any other key
    is a ``SmolVLAConfig`` field. ``load_policy("lerobot/smolvla_base", meta)`` is the real path.
    """

    name = "smolvla"
    policy_type = "smolvla"

    def _build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any]]:
        tiny = overrides.pop("tiny", None)
        if tiny:
            from afp_adapters.smolvla.tiny import TinySmolVLMSpec, tiny_smolvla_overrides

            if tiny is True:
                spec = TinySmolVLMSpec()
            elif isinstance(tiny, dict):
                bad = sorted(set(tiny) - set(TinySmolVLMSpec.__dataclass_fields__))
                if bad:
                    raise ValueError(f"unknown tiny SmolVLM sizes {bad}; known: {sorted(TinySmolVLMSpec.__dataclass_fields__)}")
                spec = TinySmolVLMSpec(**tiny)
            else:
                raise ValueError(f"policy.tiny must be true or a mapping of sizes, got {tiny!r}")
            overrides = {**tiny_smolvla_overrides(spec), **overrides}
        return overrides, contextlib.nullcontext()

    # -- grid -------------------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        r = policy.config.resize_imgs_with_padding
        if r is None:
            return ImageFit()
        return ImageFit(target_height=int(r[1]), target_width=int(r[0]), resize="keep_aspect", pad="left_top")

    def tokens_per_side(self, policy: nn.Module) -> int:
        cfg = _vlm_with_expert(policy).config
        vc = cfg.vision_config
        side = vc.image_size // vc.patch_size
        if side % cfg.scale_factor:
            raise ValueError(f"SigLIP grid {side} is not divisible by the pixel-shuffle scale {cfg.scale_factor}")
        return side // cfg.scale_factor

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        side = self.tokens_per_side(policy)
        n = side * side
        specials = bool(policy.config.add_image_special_tokens)
        start, end = (2, 1) if specials else (0, 0)
        fit = self.image_fit(policy)
        views = []
        for i, key in enumerate(self.present_cameras(policy, batch)):
            views.append(ViewGrid(camera=key, offset=i * (start + n + end) + start, rows=side, cols=side, fit=fit))
        return TokenGrid(tuple(views))

    # -- capture ----------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        model = _vlm_with_expert(policy)
        out = []
        for i, layer in enumerate(expert_layers(model)):
            if layer is None:
                continue
            attn = layer.self_attn
            if requires_grad_any(list(attn.q_proj.parameters()) + list(attn.k_proj.parameters())):
                out.append(i)
        if self.layers is not None:
            bad = sorted(set(self.layers) - set(out))
            if bad:
                raise ValueError(f"layers {bad} have no trained action-expert attention; trained layers are {out}")
            out = [i for i in out if i in set(self.layers)]
        return out

    def _capture(self, policy: nn.Module, grid: TokenGrid, batch: Mapping[str, Any]) -> ContextManager[LayerProbes]:
        layers = self.counted_layers(policy)
        if not layers:
            raise ValueError("no SmolVLA layer has trained action-expert attention; nothing for AFP to ground")
        return SmolVLACapture(policy, grid, layers)

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "policy": "lerobot.policies.smolvla.SmolVLAPolicy",
            "attention": "action-expert query rows (chunk_size action tokens) over each camera's image-token keys, "
            "read from SmolVLMWithExpertModel's eager attention (self- and cross-attention layers)",
            "layers": "layers whose action-expert attention is trained (all expert layers with train_expert_only)",
            "image_fit": "resize_with_pad to resize_imgs_with_padding, padding left/top",
            "tiny": "build_policy(meta, {'tiny': True}) or --set policy.tiny=true",
        }
        if policy is not None:
            side = self.tokens_per_side(policy)
            d.update({
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": f"{side}x{side}",
                "layers_counted": self.counted_layers(policy),
                "train_expert_only": bool(policy.config.train_expert_only),
                "freeze_vision_encoder": bool(policy.config.freeze_vision_encoder),
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
            })
        return d


@contextlib.contextmanager
def capture_smolvla_attention(policy: nn.Module, grid: TokenGrid, layers: list[int] | None = None) -> Iterator[LayerProbes]:
    """Library form: ``with capture_smolvla_attention(policy, grid) as probes: policy.forward(batch)``."""
    adapter = SmolVLAAdapter(layers)
    with SmolVLACapture(policy, grid, adapter.counted_layers(policy)) as probes:
        yield probes
