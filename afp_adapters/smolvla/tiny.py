"""A tiny SmolVLM (config + tokenizer + processor) written to a local folder, for offline SmolVLA builds.

``SmolVLMWithExpertModel`` calls ``AutoConfig.from_pretrained(vlm_model_name)`` and
``AutoProcessor.from_pretrained(vlm_model_name)`` even when it loads no weights, and SmolVLA's
preprocessor loads the tokenizer from the same name. Pointing ``vlm_model_name`` at the folder written
here runs the stock code with a small, randomly initialised VLM; a SmolVLA saved that way reloads with
LeRobot alone as long as the folder exists (it is rebuilt identically on demand).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from afp.kit.tiny import read_spec, spec_from_option, write_spec
from afp.kit.tiny_tokenizer import spec_hash, tiny_cache_dir, write_tiny_tokenizer

#: Written into a tiny SmolVLM folder with its sizes, so a policy built on it is known to be a tiny build.
SIZES_FILE = "afp_tiny_smolvlm.json"


@dataclass(frozen=True)
class TinySmolVLMSpec:
    """Sizes of the tiny SmolVLM. Image tokens per camera: ``(image_size / patch_size / scale_factor) ** 2``."""

    text_hidden: int = 64
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    head_dim: int = 16
    text_intermediate: int = 128
    vision_hidden: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    vision_intermediate: int = 64
    image_size: int = 64
    patch_size: int = 8
    scale_factor: int = 2
    vocab_size: int = 384

    def __post_init__(self) -> None:
        side = self.image_size // self.patch_size
        if self.image_size % self.patch_size or side % self.scale_factor:
            raise ValueError(
                f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size} and the patch "
                f"grid {side} a multiple of scale_factor {self.scale_factor}"
            )

    @property
    def tokens_per_side(self) -> int:
        return self.image_size // self.patch_size // self.scale_factor


def _write(folder: Path, spec: TinySmolVLMSpec) -> None:
    from transformers import AutoTokenizer, SmolVLMConfig
    from transformers.models.smolvlm import SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    write_tiny_tokenizer(folder, spec.vocab_size)
    tok = AutoTokenizer.from_pretrained(folder)
    cfg = SmolVLMConfig(
        text_config=dict(
            model_type="llama",
            hidden_size=spec.text_hidden,
            intermediate_size=spec.text_intermediate,
            num_hidden_layers=spec.text_layers,
            num_attention_heads=spec.text_heads,
            num_key_value_heads=spec.text_kv_heads,
            head_dim=spec.head_dim,
            vocab_size=len(tok),
            max_position_embeddings=1024,
            pad_token_id=tok.pad_token_id,
        ),
        vision_config=dict(
            hidden_size=spec.vision_hidden,
            intermediate_size=spec.vision_intermediate,
            num_hidden_layers=spec.vision_layers,
            num_attention_heads=spec.vision_heads,
            image_size=spec.image_size,
            patch_size=spec.patch_size,
        ),
        scale_factor=spec.scale_factor,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
    )
    cfg.save_pretrained(folder)
    size = {"longest_edge": spec.image_size}
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=size, max_image_size=size, do_image_splitting=False),
        tokenizer=tok,
        video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
        image_seq_len=spec.tokens_per_side**2,
    )
    processor.save_pretrained(folder)
    write_spec(folder / SIZES_FILE, spec)


def tiny_smolvlm_dir(spec: TinySmolVLMSpec = TinySmolVLMSpec(), root: str | Path | None = None) -> Path:
    """The folder holding this spec's tiny SmolVLM, written once (atomically) and reused."""
    root = Path(root) if root is not None else tiny_cache_dir()
    folder = root / f"smolvlm-{spec_hash(asdict(spec))}"
    if (folder / "processor_config.json").exists() and (folder / "config.json").exists():
        if not (folder / SIZES_FILE).exists():  # written by an older afp: add the sizes
            write_spec(folder / SIZES_FILE, spec)
        return folder
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".smolvlm-", dir=root))
    try:
        _write(tmp, spec)
        try:
            os.replace(tmp, folder)
        except OSError:  # another process won the race; its folder is identical
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def tiny_smolvla_overrides(spec: TinySmolVLMSpec = TinySmolVLMSpec(), root: str | Path | None = None) -> dict[str, Any]:
    """SmolVLA config fields for a tiny offline build on top of :func:`tiny_smolvlm_dir`."""
    return {
        "vlm_model_name": str(tiny_smolvlm_dir(spec, root)),
        "load_vlm_weights": False,
        "num_vlm_layers": spec.text_layers,
        "resize_imgs_with_padding": (spec.image_size, spec.image_size),
        "chunk_size": 4,
        "n_action_steps": 4,
        "max_state_dim": 8,
        "max_action_dim": 8,
        "tokenizer_max_length": 16,
        "num_steps": 2,
        "device": "cpu",
    }


def tiny_spec_of(vlm_model_name: str | Path) -> TinySmolVLMSpec | None:
    """The tiny sizes behind a SmolVLA config's ``vlm_model_name``, or None for a real VLM (e.g. a hub id)."""
    return read_spec(Path(vlm_model_name) / SIZES_FILE, TinySmolVLMSpec)


def tiny_spec_from(options: Any) -> TinySmolVLMSpec:
    """``True`` -> default sizes; a mapping -> those fields overridden (``policy.tiny={text_layers: 2}``)."""
    return spec_from_option(TinySmolVLMSpec, options, "SmolVLM")
