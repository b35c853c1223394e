"""afp's own OpenVLA model: reads and writes the ``openvla/openvla-7b`` checkpoint layout, no remote code.

The published checkpoint ships ``modeling_prismatic.py``, which pins timm 0.9.x and transformers 4.40.
This module builds the same network from the checkpoint's ``config.json`` with the libraries afp runs on:

- ``vision_backbone.featurizer`` (and ``.fused_featurizer`` when ``use_fused_vision_backbone``): timm 1.x
  ViTs created from ``timm_model_ids`` (``pretrained=False``, ``num_classes=0``, ``img_size=image_sizes[i]``,
  ``act_layer=timm_override_act_layers[i]``), read at the output of their second-to-last block with the
  prefix (CLS/register) tokens dropped; fused features are concatenated on channels. The checkpoint stores
  timm's LayerScale ``gamma`` as ``scale_factor`` (HF's loader used to rename ``gamma``); the names are
  mapped both ways here.
- ``projector``: fused ``fc1 (D_v -> 4 D_v), GELU, fc2 (-> D_llm), GELU, fc3 (D_llm -> D_llm)``; single
  ``fc1 (D_v -> D_llm), GELU, fc2``.
- ``language_model``: transformers' own ``LlamaForCausalLM`` from ``text_config``.
- The multimodal sequence is ``[BOS, patches of image 1, patches of image 2..., rest of the prompt]``.

:meth:`OpenVLAForActionPrediction.from_pretrained` consumes every tensor of the checkpoint: a missing,
unexpected or mis-shaped tensor is an error that names it. The model is built on the meta device and the
weights are assigned, so a 7B checkpoint never exists twice in memory.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from afp.kit import UserError

__all__ = [
    "IGNORE_INDEX",
    "TINY_TIMM_MODELS",
    "CheckpointLayoutError",
    "OpenVLAConfig",
    "OpenVLAForActionPrediction",
    "PrismaticProjector",
    "PrismaticVisionBackbone",
    "to_checkpoint_name",
    "to_module_name",
]

IGNORE_INDEX = -100

#: afp's tiny stand-ins for the two towers (tests and offline demos): the published timm architectures with
#: small widths. ``timm_model_ids`` may name these; every other id goes to ``timm.create_model`` as it is.
TINY_TIMM_MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "afp-tiny/vit_dinov2_reg4": ("vit_large_patch14_reg4_dinov2", {
        "embed_dim": 32, "depth": 3, "num_heads": 2, "patch_size": 2, "mlp_ratio": 2.0}),
    "afp-tiny/vit_siglip": ("vit_so400m_patch14_siglip_224", {
        "embed_dim": 24, "depth": 3, "num_heads": 2, "patch_size": 2, "mlp_ratio": 2.0}),
}

#: The config.json fields of ``openvla/openvla-7b`` (OpenVLAConfig) that this module reads.
REQUIRED_FIELDS = ("timm_model_ids", "image_sizes", "use_fused_vision_backbone", "text_config")


class CheckpointLayoutError(UserError, ValueError):
    """The folder is not in the OpenVLA checkpoint layout (a tensor or field is missing, extra or mis-shaped)."""


def _config_base() -> type:
    from transformers import PretrainedConfig

    return PretrainedConfig


class OpenVLAConfig(_config_base()):  # type: ignore[misc]
    """OpenVLAConfig's fields (``config.json`` of openvla-7b); ``text_config`` becomes a ``LlamaConfig``."""

    model_type = "openvla"

    def __init__(
        self,
        vision_backbone_id: str = "dinosiglip-vit-so-224px",
        llm_backbone_id: str = "llama2-7b-pure",
        arch_specifier: str = "no-align+fused-gelu-mlp",
        use_fused_vision_backbone: bool | None = None,
        image_resize_strategy: str = "resize-naive",
        text_config: Mapping[str, Any] | None = None,
        llm_max_length: int = 2048,
        pad_token_id: int = 32000,
        pad_to_multiple_of: int = 64,
        output_projector_states: bool = False,
        timm_model_ids: Sequence[str] = ("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"),
        timm_override_act_layers: Sequence[str | None] | None = None,
        image_sizes: Sequence[int] = (224, 224),
        n_action_bins: int = 256,
        norm_stats: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        from transformers import LlamaConfig

        self.vision_backbone_id = vision_backbone_id
        self.llm_backbone_id = llm_backbone_id
        self.arch_specifier = arch_specifier
        self.timm_model_ids = list(timm_model_ids)
        self.use_fused_vision_backbone = (len(self.timm_model_ids) > 1 if use_fused_vision_backbone is None
                                          else bool(use_fused_vision_backbone))
        self.timm_override_act_layers = list(timm_override_act_layers or [None] * len(self.timm_model_ids))
        self.image_sizes = [int(s) for s in image_sizes]
        self.image_resize_strategy = image_resize_strategy
        self.llm_max_length = llm_max_length
        self.pad_to_multiple_of = int(pad_to_multiple_of)
        self.output_projector_states = output_projector_states
        self.n_action_bins = int(n_action_bins)
        self.norm_stats = dict(norm_stats) if norm_stats else None
        tc = dict(text_config or {})
        kind = tc.pop("model_type", None)
        if kind not in (None, "llama"):
            raise CheckpointLayoutError(
                f"config.json: text_config.model_type is {kind!r}; afp's native OpenVLA runs Llama backbones only "
                "(pass --set policy.remote_code=true for this checkpoint, in its own pinned environment)")
        tc.setdefault("pad_token_id", pad_token_id)
        self.text_config = LlamaConfig(**tc)
        n = 2 if self.use_fused_vision_backbone else 1
        if len(self.timm_model_ids) != n or len(self.image_sizes) != n:
            raise CheckpointLayoutError(
                f"config.json: use_fused_vision_backbone={self.use_fused_vision_backbone} needs {n} timm_model_ids "
                f"and image_sizes, got {self.timm_model_ids} and {self.image_sizes}")
        super().__init__(pad_token_id=pad_token_id, **kwargs)

    @classmethod
    def from_fields(cls, fields: Mapping[str, Any]) -> OpenVLAConfig:
        """From a ``config.json`` dict; names the missing OpenVLA field when there is one."""
        missing = [f for f in REQUIRED_FIELDS if f not in fields]
        if missing:
            raise CheckpointLayoutError(
                f"config.json has no {missing}: not an OpenVLA (Prismatic) checkpoint; for checkpoints afp does "
                "not know, pass --set policy.remote_code=true (needs the checkpoint's own pinned environment)")
        skip = {"architectures", "auto_map", "model_type", "transformers_version", "torch_dtype", "dtype"}
        return cls(**{k: v for k, v in fields.items() if k not in skip})


def create_vit(model_id: str, img_size: int, act_layer: str | None, **overrides: Any) -> nn.Module:
    """A timm 1.x ViT for one tower (random init; the checkpoint's weights are loaded afterwards)."""
    import timm

    arch, kwargs = TINY_TIMM_MODELS.get(model_id, (model_id, {}))
    kwargs = {**kwargs, **overrides}
    if act_layer is not None:
        kwargs["act_layer"] = act_layer
    return timm.create_model(arch, pretrained=False, num_classes=0, img_size=int(img_size), **kwargs)


class PrismaticVisionBackbone(nn.Module):
    """One or two (fused) ViT towers returning their second-to-last block's patch tokens."""

    def __init__(self, config: OpenVLAConfig, timm_overrides: Sequence[Mapping[str, Any]] | None = None) -> None:
        super().__init__()
        ov = list(timm_overrides or [{}] * len(config.timm_model_ids))
        self.use_fused_vision_backbone = config.use_fused_vision_backbone
        self.featurizer = create_vit(config.timm_model_ids[0], config.image_sizes[0],
                                     config.timm_override_act_layers[0], **dict(ov[0]))
        self.embed_dim = int(self.featurizer.embed_dim)
        if self.use_fused_vision_backbone:
            self.fused_featurizer = create_vit(config.timm_model_ids[1], config.image_sizes[1],
                                               config.timm_override_act_layers[1], **dict(ov[1]))
            self.embed_dim += int(self.fused_featurizer.embed_dim)
            if tuple(self.fused_featurizer.patch_embed.grid_size) != tuple(self.featurizer.patch_embed.grid_size):
                raise CheckpointLayoutError("the two fused towers give different patch grids; they must agree")

    @property
    def grid_size(self) -> tuple[int, int]:
        g = self.featurizer.patch_embed.grid_size
        return int(g[0]), int(g[1])

    @staticmethod
    def _patches(vit: nn.Module, x: torch.Tensor) -> torch.Tensor:
        if len(vit.blocks) < 2:
            raise CheckpointLayoutError("a Prismatic featurizer reads its second-to-last block: it needs >= 2 blocks")
        return vit.get_intermediate_layers(x, n={len(vit.blocks) - 2})[0]

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        if not self.use_fused_vision_backbone:
            return self._patches(self.featurizer, pixel_values)
        if pixel_values.shape[1] != 6:
            raise ValueError(f"the fused backbone expects 6-channel pixel values (3 + 3), got {pixel_values.shape[1]}")
        a, b = torch.split(pixel_values, [3, 3], dim=1)
        return torch.cat([self._patches(self.featurizer, a), self._patches(self.fused_featurizer, b)], dim=2)


class PrismaticProjector(nn.Module):
    """The MLP from vision features to the LLM width (``fc1/fc2[/fc3]`` as in the checkpoint)."""

    def __init__(self, fused: bool, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fused = fused
        if fused:
            self.fc1 = nn.Linear(vision_dim, 4 * vision_dim, bias=True)
            self.fc2 = nn.Linear(4 * vision_dim, llm_dim, bias=True)
            self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)
        else:
            self.fc1 = nn.Linear(vision_dim, llm_dim, bias=True)
            self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc2(self.act(self.fc1(x)))
        return self.fc3(self.act(x)) if self.fused else x


# -- tensor names: checkpoint <-> module -------------------------------------------------------------------
def to_module_name(name: str) -> str:
    """Checkpoint name -> this module's parameter name (LayerScale ``scale_factor`` -> timm 1.x ``gamma``)."""
    if name.startswith("vision_backbone.") and name.endswith(".scale_factor"):
        return name[: -len("scale_factor")] + "gamma"
    return name


def to_checkpoint_name(name: str) -> str:
    """This module's parameter name -> the checkpoint's."""
    if name.startswith("vision_backbone.") and name.endswith(".gamma"):
        return name[: -len("gamma")] + "scale_factor"
    return name


def _pretrained_model_base() -> type:
    from transformers import PreTrainedModel

    return PreTrainedModel


class OpenVLAForActionPrediction(_pretrained_model_base()):  # type: ignore[misc]
    """OpenVLA: Prismatic vision backbone + projector + Llama, with ``predict_action(unnorm_key=...)``.

    A ``PreTrainedModel`` so PEFT's ``all-linear`` LoRA leaves the output head out, as with the published
    model; loading and saving are this class's own (:meth:`from_pretrained`, :meth:`save_pretrained`).
    """

    config_class = OpenVLAConfig
    base_model_prefix = "openvla"
    supports_gradient_checkpointing = True
    _supports_sdpa = True
    _no_split_modules = ["LlamaDecoderLayer"]

    def __init__(self, config: OpenVLAConfig, timm_overrides: Sequence[Mapping[str, Any]] | None = None) -> None:
        from transformers import LlamaForCausalLM

        super().__init__(config)
        self.vision_backbone = PrismaticVisionBackbone(config, timm_overrides)
        self.projector = PrismaticProjector(config.use_fused_vision_backbone, self.vision_backbone.embed_dim,
                                            config.text_config.hidden_size)
        if getattr(config.text_config, "_attn_implementation", None) is None:
            config.text_config._attn_implementation = "sdpa"
        self.language_model = LlamaForCausalLM(config.text_config)
        # As in OpenVLA: the embedding matrix is the tokenizer vocabulary padded up to a multiple of
        # pad_to_multiple_of; action ids count down from vocab_size.
        self.vocab_size = int(config.text_config.vocab_size) - int(config.pad_to_multiple_of)
        #: config.json as read (written back on save with the same fields, norm_stats updated)
        self.checkpoint_fields: dict[str, Any] = {}
        self.post_init()

    def _init_weights(self, module: nn.Module) -> None:
        """Sub-models initialise themselves (timm, Llama); nothing to add."""

    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def get_output_embeddings(self) -> nn.Module:
        return self.language_model.get_output_embeddings()

    # -- forward --------------------------------------------------------------------------------------
    def image_embeddings(self, pixel_values: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor:
        """Projected patch embeddings ``[B, n_images * n_patches, D]``; a list is one tensor per camera."""
        pix = [pixel_values] if isinstance(pixel_values, torch.Tensor) else list(pixel_values)
        return torch.cat([self.projector(self.vision_backbone(p)) for p in pix], dim=1)

    def multimodal_inputs(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None,
                          pixel_values: torch.Tensor | Sequence[torch.Tensor],
                          labels: torch.Tensor | None = None) -> dict[str, Any]:
        """``[BOS, patches, rest]`` embeddings with the mask and labels widened to match (patches unlabelled)."""
        patches = self.image_embeddings(pixel_values)
        b, n = patches.shape[:2]
        emb = self.get_input_embeddings()(input_ids)
        out: dict[str, Any] = {"inputs_embeds": torch.cat([emb[:, :1], patches.to(emb.dtype), emb[:, 1:]], dim=1)}
        if attention_mask is not None:
            ones = torch.ones(b, n, dtype=attention_mask.dtype, device=attention_mask.device)
            out["attention_mask"] = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
        if labels is not None:
            ign = torch.full((b, n), IGNORE_INDEX, dtype=labels.dtype, device=labels.device)
            out["labels"] = torch.cat([labels[:, :1], ign, labels[:, 1:]], dim=1)
        return out

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                pixel_values: torch.Tensor | Sequence[torch.Tensor] | None = None,
                labels: torch.Tensor | None = None, **kwargs: Any) -> Any:
        """Prismatic's training forward (loss on ``labels``; image tokens never carry a label)."""
        kwargs.setdefault("use_cache", False)
        if pixel_values is None:
            return self.language_model(input_ids=input_ids, attention_mask=attention_mask, labels=labels, **kwargs)
        mm = self.multimodal_inputs(input_ids, attention_mask, pixel_values, labels)
        return self.language_model(**mm, **kwargs)

    # -- inference ------------------------------------------------------------------------------------
    @property
    def bin_centers(self) -> np.ndarray:
        bins = np.linspace(-1.0, 1.0, int(self.config.n_action_bins))
        return (bins[:-1] + bins[1:]) / 2.0

    def action_stats(self, unnorm_key: str | None) -> dict[str, Any]:
        """``norm_stats[unnorm_key]['action']``; the key may be left out when there is exactly one."""
        stats = self.config.norm_stats or {}
        if unnorm_key is None:
            if len(stats) != 1:
                raise UserError(f"pass unnorm_key=one of {sorted(stats)} (the model has {len(stats)} norm_stats)")
            unnorm_key = next(iter(stats))
        if unnorm_key not in stats:
            raise UserError(f"unnorm_key {unnorm_key!r} is not in this model's norm_stats; known: {sorted(stats)}")
        return dict(stats[unnorm_key]["action"])

    @torch.no_grad()
    def predict_action(self, input_ids: torch.Tensor, unnorm_key: str | None = None, *,
                       pixel_values: torch.Tensor | Sequence[torch.Tensor], attention_mask: torch.Tensor | None = None,
                       n_action_tokens: int | None = None, empty_token_id: int | None = None) -> np.ndarray:
        """Greedy-decode the action tokens and un-normalise them with ``norm_stats[unnorm_key]`` (q01/q99/mask).

        ``input_ids`` is one prompt ``[1, L]`` (BOS first). For Llama-2 vocabularies the prompt must end with
        the empty token 29871 that training saw; it is appended when missing, as OpenVLA does.
        """
        stats = self.action_stats(unnorm_key)
        low, high = np.asarray(stats["q01"], dtype=np.float64), np.asarray(stats["q99"], dtype=np.float64)
        mask = np.asarray(stats.get("mask", np.ones_like(low, dtype=bool)), dtype=bool)
        n = int(n_action_tokens or len(low))
        ids = input_ids
        if empty_token_id is None and int(self.config.text_config.vocab_size) >= 32000:
            empty_token_id = 29871
        if empty_token_id is not None and int(ids[0, -1]) != empty_token_id:
            ids = torch.cat([ids, torch.tensor([[empty_token_id]], dtype=ids.dtype, device=ids.device)], dim=1)
        if attention_mask is not None and attention_mask.shape[1] != ids.shape[1]:
            attention_mask = torch.cat([attention_mask, torch.ones_like(attention_mask[:, :1])], dim=1)
        out_ids = []
        for _ in range(n):
            logits = self.forward(ids, attention_mask, pixel_values).logits[:, -1]
            nxt = logits.argmax(-1, keepdim=True)
            out_ids.append(int(nxt[0, 0]))
            ids = torch.cat([ids, nxt], dim=1)
            if attention_mask is not None:
                attention_mask = torch.cat([attention_mask, torch.ones_like(attention_mask[:, :1])], dim=1)
        disc = np.clip(self.vocab_size - np.asarray(out_ids) - 1, 0, len(self.bin_centers) - 1)
        norm = self.bin_centers[disc]
        d = len(low)
        norm = norm.reshape(-1, d) if n % d == 0 else norm
        actions = np.where(mask, 0.5 * (norm + 1.0) * (high - low) + low, norm)
        return actions[0] if actions.ndim == 2 and actions.shape[0] == 1 else actions

    # -- loading and saving ---------------------------------------------------------------------------
    @classmethod
    def from_config_fields(cls, fields: Mapping[str, Any], *, timm_overrides: Sequence[Mapping[str, Any]] | None = None,
                           meta: bool = False) -> OpenVLAForActionPrediction:
        """A randomly initialised model (or an empty one on the meta device) for a ``config.json`` dict."""
        config = OpenVLAConfig.from_fields(fields)
        if meta:
            with torch.device("meta"):
                model = cls(config, timm_overrides)
        else:
            model = cls(config, timm_overrides)
        model.checkpoint_fields = json.loads(json.dumps(dict(fields)))
        return model

    @classmethod
    def random_init(cls, fields: Mapping[str, Any], *, timm_overrides: Sequence[Mapping[str, Any]] | None = None,
                    std: float = 0.02) -> OpenVLAForActionPrediction:
        """Random weights at full width, initialised once (no per-layer default init followed by a re-init).

        For real-width checks without a download: matrices ``N(0, std)``, biases 0, norm scales 1, LayerScale
        1e-5 (DINOv2's ``init_values``); Llama's rotary buffers are rebuilt from the config.
        """
        model = cls.from_config_fields(fields, timm_overrides=timm_overrides, meta=True)
        model.to_empty(device="cpu")
        with torch.no_grad():
            for name, p in model.named_parameters():
                leaf = name.rsplit(".", 1)[-1]
                if leaf == "bias":
                    p.zero_()
                elif leaf == "gamma":
                    p.fill_(1e-5)
                elif p.dim() == 1:
                    p.fill_(1.0)
                else:
                    p.normal_(0.0, std)
        inner = model.language_model.model
        inner.rotary_emb = type(inner.rotary_emb)(config=model.config.text_config, device=torch.device("cpu"))
        return model

    @classmethod
    def from_pretrained(cls, path: str | Path, *args: Any, dtype: torch.dtype | str | None = None,
                        device: str | torch.device = "cpu", **kwargs: Any) -> OpenVLAForActionPrediction:  # type: ignore[override]
        """Load a folder in the openvla-7b layout, or one afp saved (merged weights or LoRA over a base)."""
        from afp_adapters.openvla import checkpoint

        return checkpoint.load_native(Path(path), dtype=dtype, device=device)

    def save_pretrained(self, path: str | Path, *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Write ``config.json`` and the weights under the checkpoint's own tensor names."""
        from afp_adapters.openvla import checkpoint

        checkpoint.save_native(self, Path(path), **kwargs)
