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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Iterator

from afp.kit.paligemma import TinyPaliGemmaSizes, tiny_paligemma_construction
from afp.kit.tiny import read_spec, spec_from_option, write_spec
from afp.kit.tiny_tokenizer import cached_tiny_tokenizer

SIZES_FILE = "afp_tiny_pi05.json"


@dataclass(frozen=True)
class TinyPI05Spec(TinyPaliGemmaSizes):
    """Sizes of a tiny pi0.5. ``num_heads`` stays 8 (pi0.5's layer code reshapes with ``8 * head_dim``) and
    VLM and expert share heads and ``head_dim`` (their queries are concatenated per layer)."""

    what: ClassVar[str] = "tiny pi0.5"

    num_heads: int = 8

    def __post_init__(self) -> None:
        if self.num_heads != 8:
            raise ValueError("pi0.5 needs num_heads == 8 (its layer code reshapes attention with 8 * head_dim)")
        super().__post_init__()


def tiny_tokenizer_dir(spec: TinyPI05Spec = TinyPI05Spec(), root: str | Path | None = None) -> Path:
    return cached_tiny_tokenizer("pi05-tokenizer", spec.vocab_size, root)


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
    with tiny_paligemma_construction(modeling_pi05, processor_pi05, spec, num_heads=spec.num_heads,
                                     tokenizer_dir=tok_dir):
        yield spec


def save_tiny_sizes(folder: str | Path, spec: TinyPI05Spec) -> None:
    """Write the sizes beside a saved tiny checkpoint, so it can be rebuilt at the same size."""
    write_spec(Path(folder, SIZES_FILE), spec)


def load_tiny_sizes(folder: str | Path) -> TinyPI05Spec | None:
    """The sizes saved beside a tiny checkpoint, or None for a real-size checkpoint."""
    return read_spec(Path(folder, SIZES_FILE), TinyPI05Spec)


def tiny_spec_from(options: Any) -> TinyPI05Spec:
    """``True`` -> default sizes; a mapping -> those fields overridden (``policy.tiny={depth: 3}``)."""
    return spec_from_option(TinyPI05Spec, options, "pi0.5")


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
