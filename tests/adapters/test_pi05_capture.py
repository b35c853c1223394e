"""pi0.5 attention capture: equals an independent reference from gemma's own probabilities, nesting is
refused, gradient checkpointing counts forward records only, layer selection, no extra saved tensors.

(The generic contract checks -- loss and gradients identical with capture on/off, no patch left after an
exception -- run for every adapter in afp.testing's contract suite.)"""

from __future__ import annotations

import functools

import pytest
import torch
from transformers.models.gemma import modeling_gemma
from vla_fixtures import image_columns, masks_of, one_thread, raw_batch, reference_probs, toy_meta  # noqa: F401 (fixture)

from afp.grounding import afp_loss, pool_mask_to_grid
from afp_adapters.pi05.adapter import PI05Adapter
from afp_adapters.pi05.capture import host_attention

pytestmark = pytest.mark.usefixtures("one_thread")


@functools.lru_cache(maxsize=None)
def _setup(attention: str = "sdpa", **overrides) -> tuple[PI05Adapter, torch.nn.Module, dict, dict]:
    torch.manual_seed(0)
    adapter = PI05Adapter(attention=attention)
    policy = adapter.build_policy(toy_meta(), {"tiny": True, **overrides})
    policy.train()
    raw = raw_batch(adapter, policy)
    return adapter, policy, raw, adapter.preprocess(policy, raw)


def _reference_abar(policy: torch.nn.Module, batch: dict) -> tuple[torch.Tensor, torch.Tensor, float]:
    original = modeling_gemma.eager_attention_forward
    calls: list[tuple] = []

    def recording(module, q, k, v, mask, scaling, dropout=0.0, **kw):
        out, w = original(module, q, k, v, mask, scaling, dropout=dropout, **kw)
        calls.append((q.detach(), k.detach(), v.detach(), mask.detach(), scaling, out.detach(),
                      None if w is None else w.detach()))
        return out, w

    modeling_gemma.eager_attention_forward = recording
    try:
        torch.manual_seed(1)
        loss, _ = policy.forward(dict(batch))
    finally:
        modeling_gemma.eager_attention_forward = original
    chunk = policy.config.chunk_size
    pwe = policy.model.paligemma_with_expert
    images, _ = policy._preprocess_images(batch)
    n_img = pwe.embed_image(images[0]).shape[1]  # measured from the model, not derived from its config
    cols = image_columns(n_img, 2)
    assert len(calls) == len(pwe.paligemma.model.language_model.layers)
    per_layer, w_err = [], 0.0
    for q, k, v, mask, scaling, out, w in calls:
        p = reference_probs(q, k, None, mask, scaling)
        if w is not None:  # eager host: its own probabilities
            w_err = max(w_err, float((p - w.double()).abs().max()))
        v_full = v.double().repeat_interleave(q.shape[1] // v.shape[1], dim=1)
        w_err = max(w_err, float(((p @ v_full).transpose(1, 2) - out.double()).abs().max()))
        per_layer.append(p[:, :, -chunk:][..., cols].mean(dim=(1, 2)))
    return torch.stack(per_layer).mean(0), loss.detach(), w_err


@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_captured_abar_matches_reference_from_full_probabilities(attention: str) -> None:
    adapter, policy, _, batch = _setup(attention)
    assert host_attention(policy) == attention
    ref, ref_loss, w_err = _reference_abar(policy, batch)
    assert w_err < 1e-5, f"the host's attention is not softmax(q k^T + mask) v ({w_err})"
    torch.manual_seed(1)
    out = adapter.forward(policy, batch)
    diff = float((out.attention.detach().double() - ref).abs().max())
    print(f"pi05 a-bar max abs diff vs reference: {diff:.3e}")
    assert out.attention.shape == (3, 32) and out.layer_attention.shape == (2, 3, 32)
    assert diff < 1e-5
    assert torch.equal(out.action_loss.detach(), ref_loss)


def test_nested_capture_is_refused_and_gemma_is_restored() -> None:
    adapter, policy, _, batch = _setup()
    original = modeling_gemma.eager_attention_forward
    with adapter.attention_capture(policy, batch):
        assert modeling_gemma.eager_attention_forward is not original
        with pytest.raises(RuntimeError, match="already active"):
            with adapter.attention_capture(policy, batch):
                pass
    assert modeling_gemma.eager_attention_forward is original


def test_gradient_checkpointing_counts_forward_records_only() -> None:
    adapter, policy, raw, batch = _setup()
    ckpt_adapter, ckpt, _, _ = _setup(gradient_checkpointing=True)
    ckpt.load_state_dict(policy.state_dict())
    assert ckpt.config.gradient_checkpointing and ckpt.model.gradient_checkpointing_enabled
    grads = []
    for a, p in ((adapter, policy), (ckpt_adapter, ckpt)):
        torch.manual_seed(3)
        out = a.forward(p, batch)
        assert out.layer_attention.shape[0] == 2
        w = pool_mask_to_grid(masks_of(raw, a.camera_keys(p)), out.grid)
        loss = out.action_loss + afp_loss(out.attention, w).loss
        q = [l.self_attn.q_proj.weight for l in p.model.paligemma_with_expert.gemma_expert.model.layers]
        grads.append(torch.autograd.grad(loss, q))
        assert out.layer_attention.shape[0] == 2  # the recompute in backward added no records
    for g0, g1 in zip(*grads):
        assert float(g0.abs().sum()) > 0
        assert torch.allclose(g0, g1, atol=1e-6, rtol=1e-5)


def test_trainable_parameters_follow_the_policy_flags() -> None:
    adapter, policy, _, _ = _setup()
    total = sum(p.numel() for p in policy.parameters())
    assert sum(p.numel() for _, p in adapter.trainable_parameters(policy)) == total  # full fine-tuning by default
    assert adapter.counted_layers(policy) == [0, 1]
    _, frozen, _, _ = _setup(train_expert_only=True, freeze_vision_encoder=True)
    names = [n for n, _ in adapter.trainable_parameters(frozen)]
    assert names and not any(".paligemma." in n for n in names)
    assert any(".gemma_expert.model.layers.0.self_attn.q_proj" in n for n in names)
    assert adapter.counted_layers(frozen) == [0, 1]  # the expert's queries are still trained
    assert PI05Adapter(layers=[1]).counted_layers(frozen) == [1]


def test_eager_capture_saves_no_extra_tensors_for_backward() -> None:
    adapter, policy, _, batch = _setup("eager")

    def saved(capture: bool) -> tuple[int, int]:
        seen = [0, 0]

        def pack(t: torch.Tensor) -> torch.Tensor:
            seen[0] += 1
            seen[1] += t.numel() * t.element_size()
            return t

        torch.manual_seed(2)
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            adapter.forward(policy, batch, capture=capture)
        return seen[0], seen[1]

    assert saved(True) == saved(False)
