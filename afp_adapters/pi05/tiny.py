"""Tiny pi0.5 builds: the real ``PI05Policy`` classes with small Gemma / SigLIP sizes, offline.

lerobot 0.6.1 fixes pi0.5's sizes in code: ``get_gemma_config`` accepts only ``gemma_300m``/``gemma_2b``,
the vision tower is the So400m SigLIP (``intermediate_size=4304``, ``projection_dim=2048``) and the
vocabulary is PaliGemma's 257,152 tokens; the preprocessor loads ``google/paligemma-3b-pt-224``'s
tokenizer from the hub. :func:`tiny_pi05` is a context manager that, *while it is open*, makes those
construction points build small modules instead (and the tokenizer a local one). Everything else — the
forward pass, attention, losses, ``save_pretrained``/``from_pretrained``, processors — is LeRobot's code.

A tiny pi0.5 checkpoint stores the stock variant names in its config (LeRobot validates them), so
reloading it needs the same context (:func:`load_tiny_sizes` reads the sizes saved beside it);
real-size checkpoints load with LeRobot alone.
"""

from __future__ import annotations

import contextlib
import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

from afp.kit.tiny_tokenizer import spec_hash, tiny_cache_dir, write_tiny_tokenizer

SIZES_FILE = "afp_tiny_pi05.json"
_lock = threading.RLock()


@dataclass(frozen=True)
class TinyPI05Spec:
    """Sizes of a tiny pi0.5. ``num_heads`` stays 8 (pi0.5's layer code reshapes with ``8 * head_dim``) and
    VLM and expert share heads and ``head_dim`` (their queries are concatenated per layer)."""

    vlm_width: int = 32
    vlm_mlp: int = 64
    expert_width: int = 16
    expert_mlp: int = 32
    depth: int = 2
    num_heads: int = 8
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
        if self.num_heads != 8:
            raise ValueError("pi0.5 needs num_heads == 8 (its layer code reshapes attention with 8 * head_dim)")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")


def tiny_tokenizer_dir(spec: TinyPI05Spec = TinyPI05Spec(), root: str | Path | None = None) -> Path:
    root = Path(root) if root is not None else tiny_cache_dir()
    folder = root / f"pi05-tokenizer-{spec_hash({'vocab': spec.vocab_size})}"
    if not (folder / "tokenizer.json").exists():
        write_tiny_tokenizer(folder, spec.vocab_size)
    return folder


def tiny_pi05_overrides(spec: TinyPI05Spec = TinyPI05Spec()) -> dict[str, Any]:
    """PI05Config fields for a tiny build (used together with :func:`tiny_pi05`)."""
    return {
        "image_resolution": (spec.image_size, spec.image_size),
        "chunk_size": 4,
        "n_action_steps": 4,
        "max_state_dim": 8,
        "max_action_dim": 8,
        "tokenizer_max_length": 48,
        "num_inference_steps": 2,
        "dtype": "float32",
        "device": "cpu",
    }


@contextlib.contextmanager
def tiny_pi05(spec: TinyPI05Spec = TinyPI05Spec(), tokenizer_dir: str | Path | None = None) -> Iterator[TinyPI05Spec]:
    """While open, pi0.5 construction builds ``spec``'s sizes and its preprocessor uses a local tokenizer.

    Patches (and always restores) four module attributes of lerobot: ``modeling_pi05.get_gemma_config``,
    ``modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma``, ``modeling_pi05.PiGemmaForCausalLM``
    and ``processor_pi05.TokenizerProcessorStep``. Construction only: a built model runs without them.
    """
    from lerobot.policies.pi05 import modeling_pi05, processor_pi05

    tok_dir = str(tokenizer_dir or tiny_tokenizer_dir(spec))
    orig = {
        "get_gemma_config": modeling_pi05.get_gemma_config,
        "paligemma": modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma,
        "expert": modeling_pi05.PiGemmaForCausalLM,
        "tokenizer_step": processor_pi05.TokenizerProcessorStep,
    }
    gemma_config_cls = modeling_pi05.GemmaConfig

    def get_gemma_config(variant: str) -> Any:
        if variant == "gemma_2b":
            return gemma_config_cls(spec.vlm_width, spec.depth, spec.vlm_mlp, spec.num_heads, spec.num_kv_heads, spec.head_dim)
        if variant == "gemma_300m":
            return gemma_config_cls(spec.expert_width, spec.depth, spec.expert_mlp, spec.num_heads, spec.num_kv_heads, spec.head_dim)
        return orig["get_gemma_config"](variant)  # raises LeRobot's own error

    def paligemma(config: Any) -> Any:
        vc = config.vision_config
        vc.hidden_size = spec.vision_hidden
        vc.num_hidden_layers = spec.vision_layers
        vc.num_attention_heads = spec.vision_heads
        vc.intermediate_size = spec.vision_intermediate
        vc.patch_size = spec.patch_size
        vc.projection_dim = config.text_config.hidden_size  # image features enter the text stream
        config.text_config.vocab_size = spec.vocab_size
        config._vocab_size = spec.vocab_size  # noqa: SLF001
        config.image_token_index = spec.vocab_size - 1
        return orig["paligemma"](config)

    def expert(config: Any, **kwargs: Any) -> Any:
        config.vocab_size = spec.vocab_size
        return orig["expert"](config, **kwargs)

    def tokenizer_step(*args: Any, **kwargs: Any) -> Any:
        if kwargs.get("tokenizer_name") == "google/paligemma-3b-pt-224":
            kwargs["tokenizer_name"] = tok_dir
        return orig["tokenizer_step"](*args, **kwargs)

    with _lock:
        try:
            modeling_pi05.get_gemma_config = get_gemma_config
            modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
            modeling_pi05.PiGemmaForCausalLM = expert
            processor_pi05.TokenizerProcessorStep = tokenizer_step
            yield spec
        finally:
            modeling_pi05.get_gemma_config = orig["get_gemma_config"]
            modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = orig["paligemma"]
            modeling_pi05.PiGemmaForCausalLM = orig["expert"]
            processor_pi05.TokenizerProcessorStep = orig["tokenizer_step"]


def save_tiny_sizes(folder: str | Path, spec: TinyPI05Spec) -> None:
    """Write the sizes beside a saved tiny checkpoint, so it can be rebuilt at the same size."""
    Path(folder, SIZES_FILE).write_text(json.dumps(asdict(spec), indent=2))


def load_tiny_sizes(folder: str | Path) -> TinyPI05Spec | None:
    """The sizes saved beside a tiny checkpoint, or None for a real-size checkpoint."""
    p = Path(folder, SIZES_FILE)
    if not p.exists():
        return None
    return TinyPI05Spec(**json.loads(p.read_text()))


def tiny_spec_from(options: Any) -> TinyPI05Spec:
    """``True`` -> default sizes; a mapping -> those fields overridden (``policy.tiny={depth: 3}``)."""
    if options is True:
        return TinyPI05Spec()
    if isinstance(options, dict):
        known = set(TinyPI05Spec.__dataclass_fields__)
        bad = sorted(set(options) - known)
        if bad:
            raise ValueError(f"unknown tiny pi0.5 sizes {bad}; known: {sorted(known)}")
        return TinyPI05Spec(**options)
    raise ValueError(f"policy.tiny must be true or a mapping of sizes, got {options!r}")




def from_pretrained(path: str | Path, **kwargs: Any) -> Any:
    """Load a saved *tiny* pi0.5 with LeRobot's ``PI05Policy.from_pretrained`` at the sizes saved beside it.

    The loader ``describe()`` names for tiny builds: lerobot fixes pi0.5's sizes in code, so only the
    construction needs afp; the weights, config and forward pass are LeRobot's. Real-size checkpoints load
    with ``PI05Policy.from_pretrained`` alone.
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    spec = load_tiny_sizes(path)
    if spec is None:
        raise FileNotFoundError(f"{path} has no {SIZES_FILE}: it is not a tiny pi0.5; use PI05Policy.from_pretrained")
    with tiny_pi05(spec):
        return PI05Policy.from_pretrained(str(path), **kwargs)
