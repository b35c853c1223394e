"""A tiny OpenVLA for CPU tests and offline demos: the openvla-7b layout at toy widths.

Same classes and the same ``config.json`` fields as the published checkpoint (afp's native
:mod:`~afp_adapters.openvla.modeling`), with afp's tiny timm towers (:data:`TINY_TIMM_MODELS`: the DINOv2-reg4
and SigLIP architectures at width 32/24, 3 blocks, patch 2 on 32 px, so 16 x 16 = 256 patches per image as
in the real model) and a 2-layer Llama at width 64. Only built when asked for (``policy.tiny=true``).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import torch

from afp.kit.tiny_text import make_tiny_tokenizer
from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

__all__ = [
    "TINY_FIELDS",
    "TINY_PREPROCESSOR",
    "build_tiny_openvla",
    "make_tiny_tokenizer",
    "tiny_fields",
    "write_tiny_checkpoint",
]

#: config.json of the tiny build (the openvla-7b field names; text_config.vocab_size is filled per tokenizer).
TINY_FIELDS: dict[str, Any] = {
    "architectures": ["OpenVLAForActionPrediction"],
    "arch_specifier": "no-align+fused-gelu-mlp",
    "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                 "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
    "hf_llm_id": "meta-llama/Llama-2-7b-hf",
    "image_resize_strategy": "resize-naive",
    "image_sizes": [32, 32],
    "llm_backbone_id": "llama2-7b-pure",
    "llm_max_length": 2048,
    "model_type": "openvla",
    "n_action_bins": 256,
    "norm_stats": None,
    "output_projector_states": False,
    "pad_to_multiple_of": 64,
    "pad_token_id": 3,
    "text_config": {
        "model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
        "num_attention_heads": 4, "num_key_value_heads": 4, "max_position_embeddings": 1024,
        "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 3, "tie_word_embeddings": False,
        "rms_norm_eps": 1e-6, "vocab_size": None,
    },
    "timm_model_ids": ["afp-tiny/vit_dinov2_reg4", "afp-tiny/vit_siglip"],
    "timm_override_act_layers": [None, None],
    "torch_dtype": "float32",
    "use_fused_vision_backbone": True,
    "vision_backbone_id": "dinosiglip-vit-so-224px",
}

#: preprocessor_config.json of the tiny build (PrismaticImageProcessor's field names).
TINY_PREPROCESSOR: dict[str, Any] = {
    "image_processor_type": "PrismaticImageProcessor",
    "processor_class": "PrismaticProcessor",
    "use_fused_vision_backbone": True,
    "image_resize_strategy": "resize-naive",
    "input_sizes": [[3, 32, 32], [3, 32, 32]],
    "interpolations": ["bicubic", "bicubic"],
    "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
    "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
}


def tiny_fields(tokenizer: Any, **text_overrides: Any) -> dict[str, Any]:
    """The tiny config.json for ``tokenizer``: embeddings = its vocabulary + ``pad_to_multiple_of`` rows, as
    OpenVLA pads Llama-2's 32000 (+ ``<PAD>``) to 32064, so ``vocab_size - pad_to_multiple_of`` is the
    tokenizer's vocabulary and the action ids are its last 256."""
    fields = copy.deepcopy(TINY_FIELDS)
    fields["text_config"]["vocab_size"] = len(tokenizer) + fields["pad_to_multiple_of"]
    fields["text_config"].update(text_overrides)
    return fields


def build_tiny_openvla(seed: int = 0, **text_overrides: Any) -> tuple[OpenVLAForActionPrediction, Any]:
    """A randomly initialised tiny OpenVLA (native classes) and its character-level tokenizer."""
    torch.manual_seed(seed)
    tokenizer = make_tiny_tokenizer()
    model = OpenVLAForActionPrediction.from_config_fields(tiny_fields(tokenizer, **text_overrides))
    return model.eval(), tokenizer


def write_tiny_checkpoint(folder: str | Path, seed: int = 0) -> Path:
    """A tiny checkpoint folder in the openvla-7b layout (config, model.safetensors, tokenizer, processor)."""
    from afp_adapters.openvla.checkpoint import save_native

    folder = Path(folder)
    model, tokenizer = build_tiny_openvla(seed)
    save_native(model, folder)
    tokenizer.save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(json.dumps(TINY_PREPROCESSOR, indent=2))
    return folder
