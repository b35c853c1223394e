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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Iterator

from afp.kit.paligemma import TinyPaliGemmaSizes, tiny_paligemma_construction
from afp.kit.tiny import read_spec, spec_from_option, write_spec
from afp.kit.tiny_tokenizer import cached_tiny_tokenizer

SIZES_FILE = "afp_tiny_pi0.json"
# pi0's layer code reshapes the joint attention output with ``1 * 8 * head_dim``: eight heads, always.
NUM_HEADS = 8


@dataclass(frozen=True)
class TinyPI0Spec(TinyPaliGemmaSizes):
    """Sizes of a tiny pi0 (the shared PaliGemma sizes, plus the action chunk). The VLM and the action expert
    share ``head_dim`` and the head count, because every layer concatenates their queries and keys."""

    what: ClassVar[str] = "tiny pi0"

    chunk_size: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        if NUM_HEADS % self.num_kv_heads:
            raise ValueError(f"tiny pi0: num_kv_heads {self.num_kv_heads} must divide the {NUM_HEADS} query heads")

    @classmethod
    def from_option(cls, option: Any) -> "TinyPI0Spec":
        """``True`` -> default sizes; a mapping -> those sizes changed (``--set policy.tiny='{depth: 3}'``)."""
        return spec_from_option(cls, option, "pi0")


def tokenizer_dir(spec: TinyPI0Spec) -> Path:
    """A local tokenizer standing in for PaliGemma's (built once per vocabulary size, deterministic)."""
    return cached_tiny_tokenizer("pi0-tokenizer", spec.vocab_size)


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

    with tiny_paligemma_construction(modeling_pi0, processor_pi0, spec, num_heads=NUM_HEADS,
                                     tokenizer_dir=str(tokenizer_dir(spec))):
        yield spec


def save_sizes(folder: str | Path, spec: TinyPI0Spec) -> None:
    write_spec(Path(folder, SIZES_FILE), spec)


def read_sizes(folder: str | Path) -> TinyPI0Spec | None:
    """The sizes saved beside a tiny checkpoint; None for a real-size checkpoint (or a hub id)."""
    return read_spec(Path(folder, SIZES_FILE), TinyPI0Spec)


def load_tiny(path: str | Path) -> Any:
    """Load a saved tiny pi0 with LeRobot's ``PI0Policy.from_pretrained`` at its saved sizes."""
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    spec = read_sizes(path)
    if spec is None:
        raise FileNotFoundError(f"{path} has no {SIZES_FILE}: it is not a tiny pi0; load it with PI0Policy.from_pretrained")
    with tiny_pi0(spec):
        return PI0Policy.from_pretrained(str(path))
