"""A character-level Llama-style tokenizer for offline tiny builds (OpenVLA, FastWAM, Motus tests).

Every printable ASCII character is one token, so any prompt tokenizes without training; the vocabulary is
padded with placeholder tokens up to a multiple of 64 with 256 spare ids at the top, which is where
OpenVLA puts its action bins (it maps them onto Llama-2's 256 least-used, last vocabulary entries).
"""

from __future__ import annotations

import string
from typing import Any

__all__ = ["TINY_SPECIAL_TOKENS", "make_tiny_tokenizer"]

#: ``<unk> <s> </s> <pad>`` at ids 0..3, as in Llama-2's tokenizer plus OpenVLA's pad token.
TINY_SPECIAL_TOKENS: tuple[str, ...] = ("<unk>", "<s>", "</s>", "<pad>")


def make_tiny_tokenizer(vocab_size: int | None = None) -> Any:
    """A ``PreTrainedTokenizerFast``: specials + printable ASCII + placeholders (BOS prepended on encode)."""
    from tokenizers import (
        Regex,
        Tokenizer,
        decoders,
        models,
        pre_tokenizers,
        processors,
    )
    from transformers import PreTrainedTokenizerFast

    chars = list(dict.fromkeys(string.printable))
    vocab = {t: i for i, t in enumerate(list(TINY_SPECIAL_TOKENS) + chars)}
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
