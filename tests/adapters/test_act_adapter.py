"""The ACT adapter against the real lerobot ACTPolicy (tiny, randomly initialised)."""

from __future__ import annotations

import pytest
import torch

import afp
from afp.protocol import PolicyAdapter


def test_registered_as_builtin():
    spec = afp.plugins.get_spec("act")
    assert spec.source == "built-in" and spec.status == "ok"
    assert isinstance(afp.get_adapter("act"), PolicyAdapter)


def test_token_grid_matches_encoder_layout(act_setup):
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    grid = adapter.token_grid(policy, batch)
    assert grid.cameras == ["observation.images.top", "observation.images.wrist"]
    assert [(v.offset, v.rows, v.cols) for v in grid.views] == [(2, 2, 2), (6, 2, 2)]  # latent + state first


def test_capture_equals_module_attention_weights_in_eval_mode(act_setup):
    """Reference: nn.MultiheadAttention's own head-averaged weights (no dropout in eval mode)."""
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    policy.eval()
    try:
        seen = []
        hooks = [layer.multihead_attn.register_forward_hook(lambda m, i, o: seen.append(o[1]))
                 for layer in policy.model.decoder.layers]
        try:
            out = adapter.forward(policy, batch)
        finally:
            for h in hooks:
                h.remove()
        cols = out.grid.key_indices()
        ref_layers = torch.stack([w[..., cols].mean(dim=1) for w in seen])  # [L, B, N_img]
        assert len(seen) == 2
        assert (out.layer_attention - ref_layers).abs().max().item() < 1e-6
        assert (out.attention - ref_layers.mean(0)).abs().max().item() < 1e-6
        assert out.attention.requires_grad
    finally:
        policy.train()


def test_action_loss_identical_with_and_without_capture(act_setup):
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    torch.manual_seed(3)
    with_cap = adapter.forward(policy, batch, capture=True).action_loss
    torch.manual_seed(3)
    without = adapter.forward(policy, batch, capture=False).action_loss
    assert torch.equal(with_cap, without)


def test_hooks_are_removed_even_on_error(act_setup):
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    mods = [layer.multihead_attn for layer in policy.model.decoder.layers]
    with pytest.raises(RuntimeError, match="inside capture"):
        with adapter.attention_capture(policy, batch):
            assert all(len(m._forward_pre_hooks) == 1 for m in mods)
            raise RuntimeError("inside capture")
    assert all(len(m._forward_pre_hooks) == 0 for m in mods)


def test_afp_gradient_reaches_the_attention_path(act_setup):
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    out = adapter.forward(policy, batch)
    masks = {c: raw[afp.mask_store.mask_feature_key(c)] for c in adapter.camera_keys(policy)}
    w = afp.pool_mask_to_grid(masks, out.grid)
    gl = afp.afp_loss(out.attention, w)
    assert gl.n_used == 4 and gl.loss.item() > 0
    params = adapter.trainable_parameters(policy)
    policy.zero_grad(set_to_none=True)
    stats = afp.afp_backward(out.action_loss, gl, params, lam=1.0)
    q_grad = policy.model.decoder.layers[0].multihead_attn.in_proj_weight.grad
    assert q_grad is not None and q_grad.abs().sum() > 0 and stats.g_afp_norm > 0
    policy.zero_grad(set_to_none=True)
