"""pi0-specific checks the contract suite cannot make: the capture equals pi0's *own* eager attention
probabilities on its action rows, and the token grid matches where pi0 puts images, language, state and
actions. (The generic contract — a-bar range, float64 reference, gradients, cleanup, save/reload — is
``afp.testing``, enabled for this plugin in ``conftest.py``.)"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

import afp.kit


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, afp.kit.TinyCase]:
    from afp_adapter_pi0.adapter import PI0Adapter

    torch.set_num_threads(1)
    adapter = PI0Adapter()
    return adapter, adapter.tiny_case(tmp_path_factory.mktemp("pi0"))


def _without(batch: dict[str, Any], camera: str | None) -> dict[str, Any]:
    return {k: v for k, v in batch.items() if k != camera}


def _eager_action_rows(policy: torch.nn.Module, batch: dict[str, Any], grid: afp.kit.TokenGrid,
                       monkeypatch: pytest.MonkeyPatch) -> torch.Tensor:
    """Per-layer a-bar from the probabilities pi0's own eager attention returns, ``[layers, B, N_img]``."""
    from transformers.models.gemma import modeling_gemma

    stock, seen = modeling_gemma.eager_attention_forward, []

    def observe(module: Any, query: torch.Tensor, key: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        out, weights = stock(module, query, key, *args, **kwargs)
        seen.append(weights.detach())
        return out, weights

    monkeypatch.setattr(modeling_gemma, "eager_attention_forward", observe)
    torch.manual_seed(5)
    policy.forward(dict(batch))
    monkeypatch.undo()
    chunk = policy.config.chunk_size
    cols = grid.key_indices()
    return torch.stack([w[:, :, -chunk:][..., cols].mean(dim=(1, 2)) for w in seen])


@pytest.mark.parametrize("missing", [None, "observation.images.top"])
def test_capture_equals_pi0s_own_eager_attention_on_the_action_rows(case, monkeypatch, missing) -> None:
    adapter, tc = case
    policy, batch = tc.policy, _without(tc.batch, missing)
    policy.train()
    grid = adapter.token_grid(policy, batch)
    want = _eager_action_rows(policy, batch, grid, monkeypatch)
    with adapter.attention_capture(policy, batch) as rec:
        torch.manual_seed(5)
        policy.forward(dict(batch))
    assert rec.layer_ids == adapter.counted_layers(policy) == list(range(len(want)))
    assert torch.allclose(rec.layer_attention, want, atol=1e-6, rtol=1e-5)
    assert rec.attention.requires_grad
    # Not a trivially uniform pattern: the samples and layers differ, and image keys hold only part of the mass.
    assert (want[:, 0] - want[:, 1]).abs().max() > 1e-4 and (want[0] - want[1]).abs().max() > 1e-4
    assert float(rec.attention.detach().sum(dim=1).max()) < 1.0


def test_token_grid_is_where_pi0_puts_each_camera_then_language_then_state_and_actions(case, monkeypatch) -> None:
    adapter, tc = case
    policy = tc.policy
    model = policy.model
    for missing in (None, "observation.images.top"):
        batch = _without(tc.batch, missing)
        grid = adapter.token_grid(policy, batch)
        seen: dict[str, torch.Tensor] = {}
        prefix, suffix = model.embed_prefix, model.embed_suffix

        def embed_prefix(*args: Any) -> Any:
            out = prefix(*args)
            seen["prefix"] = out[0]
            return out

        def embed_suffix(*args: Any) -> Any:
            out = suffix(*args)
            seen["suffix"] = out[0]
            return out

        monkeypatch.setattr(model, "embed_prefix", embed_prefix)  # instance attributes: this policy only
        monkeypatch.setattr(model, "embed_suffix", embed_suffix)
        with torch.no_grad():
            policy.forward(dict(batch))
            images, _ = policy._preprocess_images(batch)  # present cameras first, in config order
            for i, view in enumerate(grid.views):
                tokens = seen["prefix"][:, view.key_indices()]
                assert torch.equal(tokens, model.paligemma_with_expert.embed_image(images[i])), view.camera
            n_images = sum(model.paligemma_with_expert.embed_image(im).shape[1] for im in images)
            lang = model.paligemma_with_expert.embed_language_tokens(batch["observation.language.tokens"])
            assert torch.equal(seen["prefix"][:, n_images:], lang)  # language right after every camera
            state = model.state_proj(policy.prepare_state(batch))
            assert torch.equal(seen["suffix"][:, 0], state)  # the state token opens the suffix ...
        assert seen["suffix"].shape[1] == 1 + policy.config.chunk_size  # ... so the action rows are the last chunk
        monkeypatch.undo()
        assert [v.camera for v in grid.views] == [k for k in adapter.camera_keys(policy) if k in batch]
        assert grid.views[0].offset == 0 and all(v.rows == v.cols == 4 for v in grid.views)
        assert grid.views[0].fit.pad == "centre" and grid.views[0].fit.target_height == 32


def test_capture_leaves_the_policy_as_it_found_it_after_an_error(case) -> None:
    adapter, tc = case
    policy = tc.policy
    pwe = policy.model.paligemma_with_expert
    linears = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    with pytest.raises(ZeroDivisionError):
        with adapter.attention_capture(policy, tc.batch):
            assert "forward" in pwe.__dict__ and any(m._forward_hooks for m in linears)
            1 / 0
    assert "forward" not in pwe.__dict__ and not any(m._forward_hooks for m in linears)


def test_inference_passes_are_not_recorded(case) -> None:
    adapter, tc = case
    policy = tc.policy
    policy.eval()
    with adapter.attention_capture(policy, tc.batch) as rec:
        with torch.no_grad():
            actions = policy.predict_action_chunk(dict(tc.batch))
    assert actions.shape[:2] == (3, policy.config.chunk_size) and len(rec) == 0  # prefix-only / suffix-only calls


def test_tiny_checkpoint_reloads_at_its_sizes_and_a_silent_random_init_is_caught(case, tmp_path: Path) -> None:
    from afp_adapter_pi0.tiny import SIZES_FILE, load_tiny

    from afp.kit.lerobot import CheckpointMismatchError

    adapter, tc = case
    adapter.save_policy(tc.policy, str(tmp_path / "ckpt"))
    info = adapter.describe(tc.policy)
    assert info.tiny and info.loader == "afp_adapter_pi0.tiny:load_tiny" and info.checkpoint_format == "lerobot"
    again = load_tiny(tmp_path / "ckpt")
    for (n, a), (_, b) in zip(tc.policy.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), n
    loaded = adapter.load_policy(str(tmp_path / "ckpt"), tc.meta)
    assert adapter.describe(loaded).tiny  # the reloaded policy is known as tiny (saves its sizes again)
    sizes = json.loads((tmp_path / "ckpt" / SIZES_FILE).read_text())
    (tmp_path / "ckpt" / SIZES_FILE).write_text(json.dumps({**sizes, "vlm_mlp": 48}))  # weights no longer fit
    with pytest.raises(CheckpointMismatchError, match="do not fill this PI0Policy"):  # the kit checks every tensor
        adapter.load_policy(str(tmp_path / "ckpt"), tc.meta)


def test_gradient_checkpointing_keeps_capture_and_gradients_unchanged(case) -> None:
    """pi0 checkpoints whole layers (non-reentrant): the probe must not change what they save, and a-bar
    must still train the q/k projections."""
    adapter, tc = case
    ckpt = adapter.build_policy(tc.meta, {"tiny": True, "gradient_checkpointing": True})
    ckpt.load_state_dict(tc.policy.state_dict())
    ckpt.train()
    tc.policy.train()
    assert ckpt.model.gradient_checkpointing_enabled

    def step(policy: torch.nn.Module, capture: bool) -> tuple[torch.Tensor, torch.Tensor | None, list[torch.Tensor]]:
        policy.zero_grad()
        torch.manual_seed(11)
        out = adapter.forward(policy, tc.batch, capture=capture)
        out.action_loss.backward(retain_graph=capture)  # a-bar shares the graph (backpropagated below)
        return out.action_loss.detach(), out.attention, [p.grad.clone() for _, p in adapter.trainable_parameters(policy)
                                                        if p.grad is not None]

    loss_on, att, grads_on = step(ckpt, True)
    loss_off, _, grads_off = step(ckpt, False)
    assert torch.equal(loss_on, loss_off) and len(grads_on) == len(grads_off) > 0
    assert all(torch.equal(a, b) for a, b in zip(grads_on, grads_off, strict=True))
    _, plain_att, _ = step(tc.policy, True)
    assert torch.allclose(att, plain_att, atol=1e-6)
    q = ckpt.model.paligemma_with_expert.gemma_expert.model.layers[0].self_attn.q_proj.weight
    q.grad = None
    torch.autograd.backward(att.sum())
    assert q.grad is not None and float(q.grad.abs().sum()) > 0
