"""A small byte-level BPE tokenizer built locally with the ``tokenizers`` library.

Byte-level BPE covers any input text (every byte is in the base alphabet), so prompts that never appeared
in the training sentences still tokenize; the merges only make common robot words short. Training is
deterministic, so the same folder content is produced on every machine.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

# Special tokens SmolVLM's processor and SmolVLA's model look up by name, plus the usual pad/unk/bos/eos.
SPECIAL_TOKENS: dict[str, str] = {
    "pad_token": "<pad>",
    "unk_token": "<unk>",
    "bos_token": "<bos>",
    "eos_token": "<eos>",
}
EXTRA_SPECIAL_TOKENS: dict[str, str] = {
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}

_CORPUS = [
    "pick up the red cube and place it in the bin",
    "move the blue robot to the red square",
    "push the green block to the left of the table",
    "open the drawer and put the mug inside",
    "stack the yellow block on top of the blue block",
    "grasp the handle, lift the lid, close the box",
    "Task: move the arm to the target, State: 0 12 128 255 64 200 31 7;\nAction: ",
    "insert the peg into the hole without touching the wall",
]


def tiny_cache_dir() -> Path:
    """Where tiny builds live: ``$AFP_CACHE/tiny`` (default ``~/.cache/afp/tiny``)."""
    root = os.environ.get("AFP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "afp")
    return Path(root) / "tiny"


def spec_hash(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def build_tiny_tokenizer(vocab_size: int = 384) -> Any:
    """A ``PreTrainedTokenizerFast`` with SmolVLM's special tokens, trained on a built-in corpus."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = list(SPECIAL_TOKENS.values()) + list(EXTRA_SPECIAL_TOKENS.values())
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_CORPUS * 4, trainer=trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, extra_special_tokens=dict(EXTRA_SPECIAL_TOKENS), **SPECIAL_TOKENS
    )


def cached_tiny_tokenizer(prefix: str, vocab_size: int, root: str | Path | None = None) -> Path:
    """``<root>/<prefix>-<hash of vocab_size>`` holding the tiny tokenizer, written on first use (default root:
    :func:`tiny_cache_dir`); a stand-in for a hub tokenizer in offline tiny builds."""
    root = Path(root) if root is not None else tiny_cache_dir()
    folder = root / f"{prefix}-{spec_hash({'vocab': vocab_size})}"
    if not (folder / "tokenizer.json").exists():
        write_tiny_tokenizer(folder, vocab_size)
    return folder


def write_tiny_tokenizer(folder: str | Path, vocab_size: int = 384) -> Path:
    """Save the tiny tokenizer into ``folder`` (loadable with ``AutoTokenizer.from_pretrained``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    build_tiny_tokenizer(vocab_size).save_pretrained(folder)
    return folder
