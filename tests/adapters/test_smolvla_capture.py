"""SmolVLA attention capture: equals an independent reference from the host's own eager attention, the
recording attention is the eager function, nesting is refused, layer selection, no extra saved tensors.

(The generic contract checks -- loss and gradients identical with capture on/off, no patch left after an
exception -- run for every adapter in afp.testing's contract suite.)"""

from __future__ import annotations

import functools

import pytest
import torch
from vla_fixtures import image_columns, masks_of, one_thread, raw_batch, reference_probs, toy_meta  # noqa: F401 (fixture)

from afp.grounding import afp_loss, pool_mask_to_grid
from afp_adapters.smolvla.adapter import SmolVLAAdapter
from afp_adapters.smolvla.capture import (
    PATCHED,
    SdpaInterface,
    host_attention,
    recording_eager_attention,
    sdpa_attention,
    use_sdpa,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@functools.lru_cache(maxsize=None)
def _setup(train_expert_only: bool = True, attention: str = "sdpa") -> tuple[SmolVLAAdapter, torch.nn.Module, dict]:
    torch.manual_seed(0)
    adapter = SmolVLAAdapter(attention=attention)
    policy = adapter.build_policy(toy_meta(), {"tiny": True, "train_expert_only": train_expert_only})
    policy.train()
    raw = raw_batch(adapter, policy)
    return adapter, policy, adapter.preprocess(policy, raw)


def _reference_abar(policy: torch.nn.Module, batch: dict) -> tuple[torch.Tensor, torch.Tensor, float]:
    """a-bar from the model's full attention probabilities, recorded around the host's own attention function
    (lerobot's eager one, or afp's SDPA one)."""
    model = policy.model.vlm_with_expert
    original = model.get_attention_interface()
    host = model.__dict__.pop("get_attention_interface", None)
    calls: list[tuple] = []

    def recording(mask, bs, hd, q, k, v):
        out = original(mask, bs, hd, q, k, v)
        calls.append((mask.detach(), q.detach(), k.detach(), v.detach(), out.detach()))
        return out

    model.get_attention_interface = lambda: recording
    try:
        torch.manual_seed(1)
        loss, _ = policy.forward(dict(batch))
    finally:
        del model.get_attention_interface
        if host is not None:
            model.get_attention_interface = host
    cfg = policy.config
    chunk, every = cfg.chunk_size, cfg.self_attn_every_n_layers
    head_dim = model.vlm.config.text_config.head_dim
    # Image tokens per camera measured from the model itself (not from the adapter's config arithmetic).
    img = batch["observation.images.top"][:, -1]
    n_img = model.embed_image(torch.nn.functional.interpolate(img, size=(64, 64)) * 2 - 1).shape[1]
    cols = image_columns(n_img, 2)
    per_layer, out_err, i = [], 0.0, 0
    for layer in range(model.num_vlm_layers):
        self_attn = "cross" not in model.attention_mode or (every > 0 and layer % every == 0)
        if self_attn:
            mask, q, k, v, out = calls[i]
            i += 1
            rows = slice(q.shape[1] - chunk, q.shape[1])
        else:
            mask, q, k, v, out = calls[i + 1]  # the first call of a cross layer is prefix-only
            i += 2
            rows = slice(0, q.shape[1])
        p = reference_probs(q.transpose(1, 2), k.transpose(1, 2), mask[:, None], None, head_dim**-0.5)
        v_full = v.double().repeat_interleave(q.shape[2] // v.shape[2], dim=2).permute(0, 2, 1, 3)
        recon = (p @ v_full).permute(0, 2, 1, 3).reshape(out.shape)
        out_err = max(out_err, float((recon - out.double()).abs().max()))
        per_layer.append(p[:, :, rows][..., cols].mean(dim=(1, 2)))
    assert i == len(calls), "every attention call of the forward pass was accounted for"
    return torch.stack(per_layer).mean(0), loss.detach(), out_err


@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_captured_abar_matches_reference_from_full_probabilities(attention: str) -> None:
    adapter, policy, batch = _setup(attention=attention)
    assert host_attention(policy.model.vlm_with_expert) == attention
    ref, ref_loss, out_err = _reference_abar(policy, batch)
    assert out_err < 1e-5, f"reference probabilities do not reproduce the model's attention output ({out_err})"
    torch.manual_seed(1)
    out = adapter.forward(policy, batch)
    diff = float((out.attention.detach().double() - ref).abs().max())
    print(f"smolvla a-bar max abs diff vs reference: {diff:.3e}")
    assert out.attention.shape == (3, 32) and out.layer_attention.shape == (4, 3, 32)
    assert diff < 1e-5
    assert torch.equal(out.action_loss.detach(), ref_loss)
    assert out.attention.requires_grad


def test_recording_attention_is_the_eager_function() -> None:
    _, policy, _ = _setup()
    model = policy.model.vlm_with_expert
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 11, n, 16, generator=g) for n in (4, 2, 2))
    mask = torch.rand(2, 11, 11, generator=g) > 0.3
    seen = []
    got = recording_eager_attention(model, seen.append)(mask, 2, 16, q, k, v)
    want = type(model).eager_attention_forward(model, mask, 2, 16, q, k, v)
    assert torch.equal(got, want) and len(seen) == 1 and seen[0].shape == (2, 4, 11, 11)


@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_nested_capture_is_refused_and_the_patches_go_on_exit(attention: str) -> None:
    adapter, policy, batch = _setup(attention=attention)
    model = policy.model.vlm_with_expert
    host = model.__dict__.get("get_attention_interface")
    with adapter.attention_capture(policy, batch):
        assert all(name in model.__dict__ for name in PATCHED)
        with pytest.raises(RuntimeError, match="already active"):
            adapter.attention_capture(policy, batch).__enter__()
        with pytest.raises(RuntimeError, match="patched already"):
            use_sdpa(policy)
    if attention == "eager":
        assert not any(name in model.__dict__ for name in PATCHED)
        assert model.get_attention_interface() == model.eager_attention_forward
    else:  # the host's SDPA attribute is back, the same object; nothing else is left
        assert model.__dict__.get("get_attention_interface") is host and isinstance(host, SdpaInterface)
        assert not any(name in model.__dict__ for name in PATCHED[:2])
        assert model.get_attention_interface() is sdpa_attention


@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_reference_mode_agrees_with_the_fast_reduction(attention: str) -> None:
    adapter, policy, batch = _setup(attention=attention)
    torch.manual_seed(1)
    with adapter.attention_capture(policy, batch, reference=True) as rec:
        policy.forward(dict(batch))
    assert rec.layer_ids == [0, 1, 2, 3]
    assert float((rec.attention.detach().double() - rec.reference_attention()).abs().max()) < 1e-6


def test_afp_gradient_reaches_every_counted_expert_layer_and_layers_option() -> None:
    adapter, policy, batch = _setup()
    raw = raw_batch(adapter, policy)
    torch.manual_seed(0)
    out = adapter.forward(policy, batch)
    w = pool_mask_to_grid(masks_of(raw, adapter.camera_keys(policy)), out.grid)
    gl = afp_loss(out.attention, w)
    params = [policy.model.vlm_with_expert.lm_expert.layers[i].self_attn.q_proj.weight for i in range(4)]
    grads = torch.autograd.grad(gl.loss, params)
    assert all(float(g.abs().sum()) > 0 for g in grads)
    sub = SmolVLAAdapter(layers=[1, 3])
    torch.manual_seed(0)
    o2 = sub.forward(policy, batch)
    assert o2.layer_attention.shape[0] == 2
    assert torch.allclose(o2.layer_attention, out.layer_attention[[1, 3]])
    with pytest.raises(ValueError, match="trained layers are"):
        SmolVLAAdapter(layers=[9]).counted_layers(policy)


def test_trainable_parameters_follow_the_policy_flags() -> None:
    adapter, policy, _ = _setup(True)
    names = [n for n, _ in adapter.trainable_parameters(policy)]
    assert names and not any(n.startswith("model.vlm_with_expert.vlm.") for n in names)
    assert any(".lm_expert.layers.0.self_attn.q_proj" in n for n in names)
    assert adapter.counted_layers(policy) == [0, 1, 2, 3]
    full = SmolVLAAdapter().build_policy(toy_meta(), {"tiny": True, "train_expert_only": False, "freeze_vision_encoder": True})
    fnames = [n for n, _ in adapter.trainable_parameters(full)]
    assert any(".vlm.model.text_model.layers.0." in n for n in fnames)
    assert not any("vision_model" in n for n in fnames)
    assert not any(".text_model.layers.3." in n for n in fnames)  # lerobot freezes the last VLM layer
    assert adapter.describe(full).trainable_parameters == sum(p.numel() for n, p in full.named_parameters() if p.requires_grad)


def _saved_bytes(fn) -> tuple[int, int]:
    """(count, bytes) of tensors autograd saves for backward while ``fn`` runs."""
    seen = [0, 0]

    def pack(t: torch.Tensor) -> torch.Tensor:
        seen[0] += 1
        seen[1] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return seen[0], seen[1]


def test_eager_capture_saves_no_extra_tensors_for_backward() -> None:
    adapter, policy, batch = _setup(attention="eager")
    torch.manual_seed(2)
    plain = _saved_bytes(lambda: adapter.forward(policy, batch, capture=False))
    torch.manual_seed(2)
    captured = _saved_bytes(lambda: adapter.forward(policy, batch, capture=True))
    assert captured == plain, f"capture changed what autograd keeps alive: {plain} -> {captured}"


def test_sdpa_capture_memory_within_target_on_the_sdpa_host() -> None:
    """Issue 17's target, on the tiny build: what autograd saves with capture <= 1.2x the SDPA host without it
    (each saved tensor counted at its size; benchmarks/probe_memory.py --adapters counts storages once)."""
    adapter, policy, batch = _setup(attention="sdpa")
    torch.manual_seed(2)
    plain = _saved_bytes(lambda: adapter.forward(policy, batch, capture=False))
    torch.manual_seed(2)
    captured = _saved_bytes(lambda: adapter.forward(policy, batch, capture=True))
    assert captured[1] <= 1.2 * plain[1], f"{captured[1] / plain[1]:.3f}x"
