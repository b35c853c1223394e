"""An offline tiny pi0: LeRobot's own ``PI0Policy`` classes, built at small Gemma / SigLIP sizes.

lerobot 0.6.1 fixes pi0's sizes in code: ``modeling_pi0.get_gemma_config`` knows only ``gemma_2b`` and
``gemma_300m``, ``PaliGemmaWithExpertModel`` sets the So400m vision tower (intermediate 4304, projection
2048) and PaliGemma's 257,152-token vocabulary, and ``make_pi0_pre_post_processors`` loads the
``google/paligemma-3b-pt-224`` tokenizer from the hub. :func:`tiny_pi0` is a context manager that, while
open, swaps those four construction points of ``lerobot.policies.pi0`` for small ones and a local byte-level
tokenizer (:mod:`afp.kit.tiny_tokenizer`). Construction only: the built model runs LeRobot's forward,
attention, loss, ``save_pretrained`` and processors unchanged.

A saved tiny checkpoint keeps the stock variant names in ``config.json`` (LeRobot validates them), so
reloading it at the same size needs the same context: the sizes are written beside it
(:data:`SIZES_FILE`) and :func:`load_tiny` is the loader ``describe()`` names for tiny builds.
"""

from __future__ import annotations

import contextlib
import json
import threading
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Iterator

from afp.kit.tiny_tokenizer import spec_hash, tiny_cache_dir, write_tiny_tokenizer

SIZES_FILE = "afp_tiny_pi0.json"
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"
# pi0's layer code reshapes the joint attention output with ``1 * 8 * head_dim``: eight heads, always.
NUM_HEADS = 8

_construction = threading.RLock()  # the swapped names are module attributes: one tiny build at a time


@dataclass(frozen=True)
class TinyPI0Spec:
    """Sizes of a tiny pi0. The VLM and the action expert share ``head_dim`` and the head count, because
    every layer concatenates their queries and keys into one attention call."""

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
    chunk_size: int = 4

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"tiny pi0: image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")
        if NUM_HEADS % self.num_kv_heads:
            raise ValueError(f"tiny pi0: num_kv_heads {self.num_kv_heads} must divide the {NUM_HEADS} query heads")

    @classmethod
    def from_option(cls, option: Any) -> "TinyPI0Spec":
        """``True`` -> default sizes; a mapping -> those sizes changed (``--set policy.tiny='{depth: 3}'``)."""
        if option is True:
            return cls()
        if isinstance(option, dict):
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(option) - known)
            if unknown:
                raise ValueError(f"unknown tiny pi0 sizes {unknown}; known sizes: {sorted(known)}")
            return cls(**option)
        raise ValueError(f"policy.tiny must be true or a mapping of sizes, got {option!r}")


def tokenizer_dir(spec: TinyPI0Spec) -> Path:
    """A local tokenizer standing in for PaliGemma's (built once per vocabulary size, deterministic)."""
    folder = tiny_cache_dir() / f"pi0-tokenizer-{spec_hash({'vocab': spec.vocab_size})}"
    if not (folder / "tokenizer.json").exists():
        write_tiny_tokenizer(folder, spec.vocab_size)
    return folder


def config_overrides(spec: TinyPI0Spec) -> dict[str, Any]:
    """``PI0Config`` fields of a tiny build (the sizes themselves come from :func:`tiny_pi0`)."""
    return {
        "image_resolution": (spec.image_size, spec.image_size),
        "chunk_size": spec.chunk_size,
        "n_action_steps": spec.chunk_size,
        "max_state_dim": 8,
        "max_action_dim": 8,
        "tokenizer_max_length": 16,
        "num_inference_steps": 2,
        "dtype": "float32",
        "device": "cpu",
    }


@contextlib.contextmanager
def tiny_pi0(spec: TinyPI0Spec) -> Iterator[TinyPI0Spec]:
    """While open, constructing a pi0 (policy or preprocessor) builds ``spec``'s sizes; restored on exit."""
    from lerobot.policies.pi0 import modeling_pi0, processor_pi0

    tok = str(tokenizer_dir(spec))
    names = ("get_gemma_config", "PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM")
    stock = {n: getattr(modeling_pi0, n) for n in names}
    stock_tokenizer_step = processor_pi0.TokenizerProcessorStep

    def gemma_config(variant: str) -> Any:
        widths = {"gemma_2b": (spec.vlm_width, spec.vlm_mlp), "gemma_300m": (spec.expert_width, spec.expert_mlp)}
        if variant not in widths:
            return stock["get_gemma_config"](variant)  # LeRobot's own error for an unknown variant
        width, mlp = widths[variant]
        return modeling_pi0.GemmaConfig(width, spec.depth, mlp, NUM_HEADS, spec.num_kv_heads, spec.head_dim)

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
            kwargs["tokenizer_name"] = tok
        return stock_tokenizer_step(*args, **kwargs)

    swapped = {"get_gemma_config": gemma_config, "PaliGemmaForConditionalGenerationWithPiGemma": small_paligemma,
               "PiGemmaForCausalLM": small_expert}
    with _construction:
        try:
            for n, f in swapped.items():
                setattr(modeling_pi0, n, f)
            processor_pi0.TokenizerProcessorStep = local_tokenizer_step
            yield spec
        finally:
            for n, f in stock.items():
                setattr(modeling_pi0, n, f)
            processor_pi0.TokenizerProcessorStep = stock_tokenizer_step


def save_sizes(folder: str | Path, spec: TinyPI0Spec) -> None:
    Path(folder, SIZES_FILE).write_text(json.dumps(asdict(spec), indent=2))


def read_sizes(folder: str | Path) -> TinyPI0Spec | None:
    """The sizes saved beside a tiny checkpoint; None for a real-size checkpoint (or a hub id)."""
    p = Path(folder, SIZES_FILE)
    return TinyPI0Spec(**json.loads(p.read_text())) if p.is_file() else None


def load_tiny(path: str | Path) -> Any:
    """Load a saved tiny pi0 with LeRobot's ``PI0Policy.from_pretrained`` at its saved sizes."""
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    spec = read_sizes(path)
    if spec is None:
        raise FileNotFoundError(f"{path} has no {SIZES_FILE}: it is not a tiny pi0; load it with PI0Policy.from_pretrained")
    with tiny_pi0(spec):
        return PI0Policy.from_pretrained(str(path))
