"""Text encoders: the real offline MiniLM, the CLIP error path, hashing, and the per-instruction cache."""

from __future__ import annotations

import pytest
import torch

from afp.masker.text import CachedTextEncoder, CLIPTextEncoder, HashingTextEncoder, TextEncoderError, build_text_encoder


def test_minilm_is_offline_normalised_and_semantic(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    enc = build_text_encoder("minilm")
    assert enc.dim == 384
    e = enc.encode(["pick up the red cube", "grasp the red block", "open the top drawer of the cabinet"])
    assert e.shape == (3, 384) and e.dtype == torch.float32
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(3))
    sim = e @ e.t()
    assert sim[0, 1] > sim[0, 2] + 0.1  # paraphrases are closer than an unrelated task


def test_clip_without_local_weights_says_how_to_get_them(monkeypatch: pytest.MonkeyPatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty_hf_home"))
    with pytest.raises(TextEncoderError, match="never downloads.*AFP_CLIP_PATH"):
        CLIPTextEncoder(model=str(tmp_path / "no_such_clip"))


def test_unknown_encoder_is_named():
    with pytest.raises(ValueError, match="unknown text encoder 'bert'"):
        build_text_encoder("bert")


def test_hashing_is_deterministic_and_normalised():
    enc = HashingTextEncoder(dim=64)
    a = enc.encode(["Pick up the red disc", "pick up the red disc!", "stack the blue cube"])
    torch.testing.assert_close(a[0], a[1])  # case and punctuation do not matter
    assert not torch.allclose(a[0], a[2])
    torch.testing.assert_close(a.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(HashingTextEncoder(dim=64).encode(["stack the blue cube"])[0], a[2])


class _Counting:
    name, dim = "counting", 4

    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def encode(self, texts):
        self.calls.append(list(texts))
        return torch.nn.functional.normalize(torch.stack([torch.tensor([len(t), 1.0, 2.0, 3.0]) for t in texts]), dim=-1)


def test_cache_encodes_each_instruction_once_and_persists(tmp_path):
    inner = _Counting()
    cache = CachedTextEncoder(inner, tmp_path / "cache.safetensors")
    first = cache.encode(["a", "bb", "a"])
    second = cache.encode(["bb", "a", "ccc"])
    assert inner.calls == [["a", "bb"], ["ccc"]]
    torch.testing.assert_close(first[0], second[1])
    cache.save()
    inner2 = _Counting()
    again = CachedTextEncoder(inner2, tmp_path / "cache.safetensors")
    torch.testing.assert_close(again.encode(["ccc"]), second[2:])
    assert inner2.calls == []


def _tiny_clip(folder):
    """A randomly initialised CLIP text tower + a character-level CLIP tokenizer, saved like a hub copy."""
    import json

    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    vocab = {c: i for i, c in enumerate("abcdefghijklmnopqrstuvwxyz")}
    vocab.update({c + "</w>": len(vocab) + i for i, c in enumerate("abcdefghijklmnopqrstuvwxyz")})
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1
    folder.mkdir(parents=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"))
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, projection_dim=24, max_position_embeddings=77,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    torch.manual_seed(0)
    CLIPTextModelWithProjection(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder


def test_clip_loads_from_a_local_copy(monkeypatch: pytest.MonkeyPatch, tmp_path):
    monkeypatch.setenv("AFP_CLIP_PATH", str(_tiny_clip(tmp_path / "clip")))
    enc = build_text_encoder("clip")
    assert enc.name == "clip" and enc.dim == 24  # width read from the checkpoint's projection_dim
    e = enc.encode(["pick up the cube", "open the drawer", "pick up the cube"])
    assert e.shape == (3, 24)
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(e[0], e[2])
    assert not torch.allclose(e[0], e[1])
