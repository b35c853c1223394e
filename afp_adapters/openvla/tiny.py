"""A tiny OpenVLA, structurally faithful to the HF checkpoint's remote code, for CPU tests.

OpenVLA (Prismatic) is a DINOv2 + SigLIP *fused* vision backbone (a 6-channel image split 3 + 3, each
ViT's second-to-last-layer patch tokens, no CLS/register tokens, features concatenated), an MLP
projector (fused: ``fc1 -> GELU -> fc2 -> GELU -> fc3``) and a Llama-2 causal LM. The multimodal
sequence is ``[BOS, 256 patch embeddings, rest of the prompt]``. This module rebuilds that with timm
ViTs and transformers' ``LlamaForCausalLM`` at toy width, keeping the attribute names the afp adapter
relies on (``vision_backbone``, ``projector``, ``language_model``, ``config``) and the
``forward(input_ids, attention_mask, pixel_values, labels)`` contract.

It is written to be *self-contained* (only torch, timm, transformers): :func:`save_tiny_openvla` copies
this file into the checkpoint folder with an ``auto_map``, so the checkpoint loads the way users load
OpenVLA, with ``trust_remote_code=True``, and no afp import is needed to use it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM, PretrainedConfig, PreTrainedModel
from transformers.modeling_outputs import CausalLMOutputWithPast

IGNORE_INDEX = -100
AUTO_MAP = {
    "AutoConfig": "openvla_tiny.TinyOpenVLAConfig",
    "AutoModelForVision2Seq": "openvla_tiny.TinyOpenVLAForActionPrediction",
}


class TinyOpenVLAConfig(PretrainedConfig):
    """OpenVLAConfig's fields that matter for structure, at toy sizes.

    ``image_sizes``/``use_fused_vision_backbone``/``image_resize_strategy``/``n_action_bins``/
    ``pad_to_multiple_of``/``norm_stats`` mirror the real config; the ``vision_*`` fields replace the
    real config's ``timm_model_ids`` (which name pretrained ViT-L/So400m towers).
    """

    model_type = "afp_tiny_openvla"
    sub_configs = {"text_config": LlamaConfig}

    def __init__(
        self,
        image_size: int = 32,
        patch_size: int = 2,
        vision_embed_dim: int = 32,
        vision_depth: int = 3,
        vision_heads: int = 2,
        use_fused_vision_backbone: bool = True,
        image_resize_strategy: str = "resize-naive",
        text_config: dict[str, Any] | LlamaConfig | None = None,
        n_action_bins: int = 256,
        pad_to_multiple_of: int = 64,
        norm_stats: dict[str, Any] | None = None,
        pad_token_id: int = 3,
        **kwargs: Any,
    ) -> None:
        self.image_size = image_size
        self.image_sizes = [image_size, image_size] if use_fused_vision_backbone else [image_size]
        self.patch_size = patch_size
        self.vision_embed_dim = vision_embed_dim
        self.vision_depth = vision_depth
        self.vision_heads = vision_heads
        self.use_fused_vision_backbone = use_fused_vision_backbone
        self.image_resize_strategy = image_resize_strategy
        self.n_action_bins = n_action_bins
        self.pad_to_multiple_of = pad_to_multiple_of
        self.norm_stats = norm_stats
        if text_config is None:
            text_config = {}
        if isinstance(text_config, dict):
            defaults = dict(
                vocab_size=448, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=4, max_position_embeddings=1024,
                bos_token_id=1, eos_token_id=2, pad_token_id=pad_token_id, tie_word_embeddings=False,
            )
            defaults.update({k: v for k, v in text_config.items() if k != "model_type"})
            text_config = LlamaConfig(**defaults)
        self.text_config = text_config
        super().__init__(pad_token_id=pad_token_id, **kwargs)


class TinyPrismaticVisionBackbone(nn.Module):
    """Fused DINOv2-like + SigLIP-like ViTs; returns second-to-last-layer patch tokens, concatenated."""

    def __init__(self, config: TinyOpenVLAConfig) -> None:
        super().__init__()
        from timm.models.vision_transformer import VisionTransformer

        common = dict(
            img_size=config.image_size, patch_size=config.patch_size, in_chans=3, num_classes=0,
            embed_dim=config.vision_embed_dim, depth=config.vision_depth, num_heads=config.vision_heads,
            mlp_ratio=2.0,
        )
        self.use_fused_vision_backbone = config.use_fused_vision_backbone
        # DINOv2 flavour: class token + 4 registers + LayerScale.
        self.featurizer = VisionTransformer(class_token=True, reg_tokens=4, init_values=1e-5, **common)
        self.embed_dim = self.featurizer.embed_dim
        if self.use_fused_vision_backbone:
            # SigLIP flavour: no class token, attention-pool head (unused: patch tokens are read).
            self.fused_featurizer = VisionTransformer(class_token=False, global_pool="map", **common)
            self.embed_dim += self.fused_featurizer.embed_dim

    @staticmethod
    def _patches(vit: nn.Module, x: torch.Tensor) -> torch.Tensor:
        # Second-to-last block's output, prefix (CLS/register) tokens stripped, as Prismatic does.
        return vit.get_intermediate_layers(x, n=[len(vit.blocks) - 2])[0]

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        if not self.use_fused_vision_backbone:
            return self._patches(self.featurizer, pixel_values)
        if pixel_values.shape[1] != 6:
            raise ValueError(f"the fused backbone expects 6-channel pixel values (3 + 3), got {pixel_values.shape[1]}")
        img, img_fused = torch.split(pixel_values, [3, 3], dim=1)
        return torch.cat([self._patches(self.featurizer, img), self._patches(self.fused_featurizer, img_fused)], dim=2)


class TinyPrismaticProjector(nn.Module):
    """Prismatic's projector: fused variant ``vision -> 4 * vision -> llm -> llm`` with GELUs."""

    def __init__(self, use_fused_vision_backbone: bool, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.use_fused_vision_backbone = use_fused_vision_backbone
        if use_fused_vision_backbone:
            self.fc1 = nn.Linear(vision_dim, 4 * vision_dim, bias=True)
            self.fc2 = nn.Linear(4 * vision_dim, llm_dim, bias=True)
            self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)
            self.act_fn1, self.act_fn2 = nn.GELU(), nn.GELU()
        else:
            self.fc1 = nn.Linear(vision_dim, llm_dim, bias=True)
            self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
            self.act_fn1 = nn.GELU()

    def forward(self, img_patches: torch.Tensor) -> torch.Tensor:
        if self.use_fused_vision_backbone:
            return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(img_patches)))))
        return self.fc2(self.act_fn1(self.fc1(img_patches)))


class TinyOpenVLAForActionPrediction(PreTrainedModel):
    """``vision_backbone`` + ``projector`` + ``language_model`` with Prismatic's multimodal forward."""

    config_class = TinyOpenVLAConfig
    base_model_prefix = "model"
    supports_gradient_checkpointing = True
    _supports_sdpa = True
    _supports_flash_attn = False
    _no_split_modules = ["LlamaDecoderLayer"]

    def __init__(self, config: TinyOpenVLAConfig) -> None:
        super().__init__(config)
        self.vision_backbone = TinyPrismaticVisionBackbone(config)
        self.projector = TinyPrismaticProjector(
            config.use_fused_vision_backbone, self.vision_backbone.embed_dim, config.text_config.hidden_size
        )
        self.language_model = LlamaForCausalLM(config.text_config)
        self.vocab_size = config.text_config.vocab_size - config.pad_to_multiple_of
        self.post_init()

    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def get_output_embeddings(self) -> nn.Module:
        # PEFT's "all-linear" leaves the output layer out by asking for it here, as with the real model.
        return self.language_model.get_output_embeddings()

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        labels: torch.LongTensor | None = None,
        output_attentions: bool | None = None,
        return_dict: bool | None = None,
        **kwargs: Any,
    ) -> CausalLMOutputWithPast:
        """Prismatic's training forward: patch embeddings are inserted right after BOS."""
        if pixel_values is None:
            return self.language_model(input_ids=input_ids, attention_mask=attention_mask, labels=labels,
                                       output_attentions=output_attentions, **kwargs)
        patches = self.projector(self.vision_backbone(pixel_values))
        b, n = patches.shape[:2]
        embeds = self.get_input_embeddings()(input_ids)
        mm_embeds = torch.cat([embeds[:, :1], patches.to(embeds.dtype), embeds[:, 1:]], dim=1)
        mm_mask = None
        if attention_mask is not None:
            patch_mask = torch.ones(b, n, dtype=attention_mask.dtype, device=attention_mask.device)
            mm_mask = torch.cat([attention_mask[:, :1], patch_mask, attention_mask[:, 1:]], dim=1)
        mm_labels = None
        if labels is not None:
            patch_labels = torch.full((b, n), IGNORE_INDEX, dtype=labels.dtype, device=labels.device)
            mm_labels = torch.cat([labels[:, :1], patch_labels, labels[:, 1:]], dim=1)
        return self.language_model(
            input_ids=None, attention_mask=mm_mask, inputs_embeds=mm_embeds, labels=mm_labels,
            output_attentions=output_attentions, **kwargs,
        )


def make_tiny_tokenizer(vocab_size: int | None = None) -> Any:
    """A character-level Llama-style tokenizer (``<unk> <s> </s> <pad>`` + printable ASCII), padded with
    placeholder tokens so the last 256 ids are free for action bins (OpenVLA maps its bins onto Llama-2's
    256 least-used, last vocabulary entries; here they are spare so prompts never collide with them)."""
    import string

    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    specials = ["<unk>", "<s>", "</s>", "<pad>"]
    chars = list(dict.fromkeys(string.printable))
    vocab = {t: i for i, t in enumerate(specials + chars)}
    if vocab_size is None:  # room for 256 action bins, rounded up to a multiple of 64 like Llama-2's 32000
        vocab_size = ((len(vocab) + 256 + 63) // 64) * 64
    i = len(vocab)
    while len(vocab) < vocab_size:
        vocab[f"<extra_{i}>"] = i
        i += 1
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(r"[\s\S]"), behavior="isolated")
    tok.decoder = decoders.Fuse()
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>", pad_token="<pad>",
        padding_side="right",
    )


def build_tiny_openvla(seed: int = 0, **config_overrides: Any) -> tuple[TinyOpenVLAForActionPrediction, Any]:
    """A randomly initialised tiny OpenVLA and its tokenizer (vocabulary 384, embeddings 448)."""
    torch.manual_seed(seed)
    tokenizer = make_tiny_tokenizer()
    text = dict(config_overrides.pop("text_config", {}))
    pad = int(config_overrides.get("pad_to_multiple_of", 64))
    # As in OpenVLA: embeddings = tokenizer vocabulary + a <PAD> row, padded up to a multiple of 64, so
    # ``model.vocab_size = embeddings - pad_to_multiple_of`` is the tokenizer's vocabulary size.
    text.setdefault("vocab_size", len(tokenizer) + pad)
    config = TinyOpenVLAConfig(text_config=text, **config_overrides)
    return TinyOpenVLAForActionPrediction(config).eval(), tokenizer


def save_tiny_openvla(model: TinyOpenVLAForActionPrediction, tokenizer: Any, path: str | Path) -> Path:
    """Save as an HF remote-code checkpoint (this file + ``auto_map``), loadable with ``trust_remote_code``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    shutil.copyfile(Path(__file__), path / "openvla_tiny.py")
    # Field names of the real checkpoint's PrismaticImageProcessor config.
    processor = {
        "image_processor_type": "PrismaticImageProcessor",
        "use_fused_vision_backbone": model.config.use_fused_vision_backbone,
        "image_resize_strategy": model.config.image_resize_strategy,
        "input_sizes": [[3, model.config.image_size, model.config.image_size]] * len(model.config.image_sizes),
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]][: len(model.config.image_sizes)],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]][: len(model.config.image_sizes)],
    }
    (path / "preprocessor_config.json").write_text(json.dumps(processor, indent=2))
    cfg_file = path / "config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg["auto_map"] = dict(AUTO_MAP)
    cfg_file.write_text(json.dumps(cfg, indent=2))
    return path
