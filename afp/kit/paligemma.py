"""Shared pieces of LeRobot's PaliGemma-with-expert policies (pi0 and pi0.5, lerobot 0.6.1).

Both policies keep a ``PaliGemmaWithExpertModel`` at ``policy.model.paligemma_with_expert``, run every layer
as one joint attention over the VLM stream (images, language) and the expert stream (actions), fit images
with ``resize_with_pad_torch`` to ``config.image_resolution`` (centred padding) and fix their Gemma / SigLIP
sizes in code. The adapters for both (afp's pi0.5, the pi0 plugin) share these helpers: where the layers
are, which layers count, the image fit and grid side, and the construction swap behind a tiny build.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from types import ModuleType
from typing import Any, ClassVar, Iterator

from torch import nn

from afp.kit.reduce import requires_grad_any
from afp.kit.state import unwrap_policy
from afp.protocol import ImageFit

__all__ = [
    "PALIGEMMA_TOKENIZER", "TinyPaliGemmaSizes", "centred_resolution_fit", "expert_layers", "paligemma_with_expert", "siglip_tokens_per_side",
    "tiny_paligemma_construction", "trained_joint_layers", "vlm_layers",
]

#: The hub tokenizer pi0 / pi0.5 preprocessors load; a tiny build points it at a local one.
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"

_construction = threading.RLock()  # the swapped names are module attributes: one tiny build at a time


@dataclass(frozen=True)
class TinyPaliGemmaSizes:
    """The sizes :func:`tiny_paligemma_construction` builds (a policy's tiny spec subclasses it). The VLM and
    the expert share the head count and ``head_dim``: every layer concatenates their queries and keys."""

    what: ClassVar[str] = "tiny PaliGemma"  # names the build in errors

    vlm_width: int = 32
    vlm_mlp: int = 64
    expert_width: int = 16
    expert_mlp: int = 32
    depth: int = 2
    num_kv_heads: int = 1
    head_dim: int = 8
    vision_hidden: int = 32
    vision_layers: int = 1
    vision_heads: int = 2
    vision_intermediate: int = 64
    patch_size: int = 8
    image_size: int = 32
    vocab_size: int = 384

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"{self.what}: image_size {self.image_size} must be a multiple of patch_size "
                             f"{self.patch_size}")


def paligemma_with_expert(policy: nn.Module, expected: str = "PI0Policy or PI05Policy") -> nn.Module:
    """The policy's ``PaliGemmaWithExpertModel`` (a clear error naming ``expected`` for anything else)."""
    try:
        return policy.model.paligemma_with_expert
    except AttributeError as e:
        raise TypeError(f"expected a lerobot {expected}, got {type(policy).__name__}") from e


def vlm_layers(policy: nn.Module) -> list[nn.Module]:
    """The VLM (PaliGemma language model) decoder layers, one per joint attention layer."""
    return list(paligemma_with_expert(policy).paligemma.model.language_model.layers)


def expert_layers(policy: nn.Module) -> list[nn.Module]:
    """The action expert's decoder layers, index-aligned with :func:`vlm_layers`."""
    return list(paligemma_with_expert(policy).gemma_expert.model.layers)


def trained_joint_layers(policy: nn.Module) -> list[int]:
    """Layers whose action-row attention is trained: the expert's query or key, or the VLM's key projection learns."""
    policy = unwrap_policy(policy)
    return [i for i, (v, e) in enumerate(zip(vlm_layers(policy), expert_layers(policy), strict=True))
            if requires_grad_any([*e.self_attn.q_proj.parameters(), *e.self_attn.k_proj.parameters(),
                                  *v.self_attn.k_proj.parameters()])]


def centred_resolution_fit(policy: nn.Module) -> ImageFit:
    """``resize_with_pad_torch`` to ``config.image_resolution``: aspect kept, padding centred."""
    h, w = unwrap_policy(policy).config.image_resolution
    return ImageFit(target_height=int(h), target_width=int(w), resize="keep_aspect", pad="centre")


def siglip_tokens_per_side(policy: nn.Module, what: str = "image_resolution") -> int:
    """SigLIP tokens per image side: ``image_resolution / patch_size`` (an error where it does not divide)."""
    policy = unwrap_policy(policy)
    patch = int(paligemma_with_expert(policy).paligemma.config.vision_config.patch_size)
    size = int(policy.config.image_resolution[0])
    if size % patch:
        raise ValueError(f"{what} {size} is not a multiple of the SigLIP patch size {patch}")
    return size // patch


@contextlib.contextmanager
def tiny_paligemma_construction(
    modeling: ModuleType, processor: ModuleType, spec: TinyPaliGemmaSizes, *, num_heads: int, tokenizer_dir: str
) -> Iterator[None]:
    """While open, a pi0 / pi0.5 built from ``modeling`` / ``processor`` gets ``spec``'s small sizes.

    Swaps (and always restores) four construction points lerobot fixes in code: ``get_gemma_config``
    (``gemma_2b`` -> the VLM's ``vlm_width``/``vlm_mlp``, ``gemma_300m`` -> the expert's), the PaliGemma and
    expert classes (small SigLIP tower, ``spec.vocab_size`` vocabulary) and the preprocessor's
    ``TokenizerProcessorStep`` (PaliGemma's hub tokenizer -> ``tokenizer_dir``). Construction only.
    """
    names = ("get_gemma_config", "PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM")
    stock = {n: getattr(modeling, n) for n in names}
    stock_tokenizer_step = processor.TokenizerProcessorStep

    def gemma_config(variant: str) -> Any:
        widths = {"gemma_2b": (spec.vlm_width, spec.vlm_mlp), "gemma_300m": (spec.expert_width, spec.expert_mlp)}
        if variant not in widths:
            return stock["get_gemma_config"](variant)  # LeRobot's own error for an unknown variant
        width, mlp = widths[variant]
        return modeling.GemmaConfig(width, spec.depth, mlp, num_heads, spec.num_kv_heads, spec.head_dim)

    def small_paligemma(config: Any) -> Any:
        vision = config.vision_config
        vision.hidden_size = spec.vision_hidden
        vision.num_hidden_layers = spec.vision_layers
        vision.num_attention_heads = spec.vision_heads
        vision.intermediate_size = spec.vision_intermediate
        vision.patch_size = spec.patch_size
        vision.projection_dim = config.text_config.hidden_size  # image features enter the text stream
        config.text_config.vocab_size = spec.vocab_size
        config._vocab_size = spec.vocab_size  # noqa: SLF001 - the field LeRobot itself sets
        config.image_token_index = spec.vocab_size - 1
        return stock["PaliGemmaForConditionalGenerationWithPiGemma"](config)

    def small_expert(config: Any, **kwargs: Any) -> Any:
        config.vocab_size = spec.vocab_size
        return stock["PiGemmaForCausalLM"](config, **kwargs)

    def local_tokenizer_step(*args: Any, **kwargs: Any) -> Any:
        if kwargs.get("tokenizer_name") == PALIGEMMA_TOKENIZER:
            kwargs["tokenizer_name"] = tokenizer_dir
        return stock_tokenizer_step(*args, **kwargs)

    swapped = {"get_gemma_config": gemma_config, "PaliGemmaForConditionalGenerationWithPiGemma": small_paligemma,
               "PiGemmaForCausalLM": small_expert}
    with _construction:
        try:
            for n, f in swapped.items():
                setattr(modeling, n, f)
            processor.TokenizerProcessorStep = local_tokenizer_step
            yield
        finally:
            for n, f in stock.items():
                setattr(modeling, n, f)
            processor.TokenizerProcessorStep = stock_tokenizer_step
