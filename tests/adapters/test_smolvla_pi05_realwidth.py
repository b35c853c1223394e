"""SmolVLA and pi0.5 at their published widths (random weights, truncated depth, CPU): token grid, camera
layout, captured a-bar against the float64 reference, one AFP + PCGrad step (issue 13, item 6).

Nothing is downloaded: the published architecture values are written below (``lerobot/smolvla_base`` =
SmolVLA on ``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``; ``lerobot/pi05_base`` = PaliGemma ``gemma_2b`` +
``gemma_300m`` expert with the So400m/14 SigLIP at 224 px) and built through the adapters' tiny-build
machinery with only the depth (and the vocabulary, which is no width) cut down. The image and attention
widths, head counts, head dims, MLP widths, patch sizes and image sizes are the real ones, so the token
grids are the real 8x8 and 16x16.
"""

from __future__ import annotations

import pytest
import torch
from vla_fixtures import CAMERAS, masks_of, one_thread, raw_batch, toy_meta  # noqa: F401 (fixture)

from afp import afp_backward, afp_loss, pool_mask_to_grid

pytestmark = pytest.mark.usefixtures("one_thread")

# HuggingFaceTB/SmolVLM2-500M-Video-Instruct (config.json) and lerobot/smolvla_base (config.json).
SMOLVLM2_500M = dict(
    text_hidden=960, text_heads=15, text_kv_heads=5, head_dim=64, text_intermediate=2560,  # 32 layers published
    vision_hidden=768, vision_heads=12, vision_intermediate=3072, image_size=512, patch_size=16,  # 12 layers
    scale_factor=4,
)
SMOLVLA_BASE = dict(chunk_size=50, n_action_steps=50, max_state_dim=32, max_action_dim=32, tokenizer_max_length=48,
                    expert_width_multiplier=0.75, self_attn_every_n_layers=2, attention_mode="cross_attn",
                    add_image_special_tokens=False, resize_imgs_with_padding=(512, 512))  # num_vlm_layers=16 published
# lerobot/pi05_base: gemma_2b VLM, gemma_300m expert (18 layers each), SigLIP So400m/14 at 224 px (27 layers).
GEMMA_2B = dict(width=2048, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_300M = dict(width=1024, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)
SIGLIP_SO400M = dict(vision_hidden=1152, vision_intermediate=4304, vision_heads=16, patch_size=14, image_size=224)
PI05_BASE = dict(chunk_size=50, n_action_steps=50, max_state_dim=32, max_action_dim=32, tokenizer_max_length=200)


def _step(adapter, policy, indices=(5,)) -> dict[str, float]:
    """Capture with the float64 reference, then one AFP + PCGrad step; returns the numbers checked."""
    raw = raw_batch(adapter, policy, indices)
    batch = adapter.preprocess(policy, dict(raw))
    policy.train()
    torch.manual_seed(0)
    with adapter.attention_capture(policy, batch, reference=True) as rec:
        loss, _ = policy.forward(dict(batch))
    diff = float((rec.attention.detach().double() - rec.reference_attention()).abs().max())
    w = pool_mask_to_grid(masks_of(raw, adapter.camera_keys(policy)), rec.grid)
    gl = afp_loss(rec.attention, w)
    named = adapter.trainable_parameters(policy)
    before = {n: p.detach().clone() for n, p in named[:50]}
    opt = torch.optim.SGD([p for _, p in named], lr=1e-3)
    opt.zero_grad(set_to_none=True)
    stats = afp_backward(loss, gl, named, lam=1.0, mode="pcgrad")
    grads = [p.grad for _, p in named if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    opt.step()
    moved = sum(not torch.equal(before[n], p.detach()) for n, p in named[:50])
    return {"diff": diff, "afp": float(gl.loss.detach()), "cos": float(stats.cosine), "moved": moved,
            "layers": list(rec.layer_ids), "abar_sum": float(rec.attention.detach().sum(-1).max())}


def test_smolvla_at_smolvla_base_width() -> None:
    from afp_adapters.smolvla.adapter import SmolVLAAdapter

    adapter = SmolVLAAdapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(toy_meta(), {"tiny": {**SMOLVLM2_500M, "text_layers": 2, "vision_layers": 1},
                                               **SMOLVLA_BASE})
    model = policy.model.vlm_with_expert
    assert model.vlm.config.text_config.hidden_size == 960 and model.lm_expert.config.hidden_size == 720
    # Token grid: 512 px / 16 = 32 patches, pixel shuffle 4 -> 8x8 per camera, cameras back to back.
    batch = {k: torch.rand(1, 3, 48, 48) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    assert [(v.camera, v.offset, v.rows, v.cols) for v in grid.views] == [(CAMERAS[0], 0, 8, 8), (CAMERAS[1], 64, 8, 8)]
    images, _ = policy.prepare_images(batch)
    assert [model.embed_image(img).shape[1] for img in images] == [64, 64]  # measured from the model
    assert adapter.describe(policy).tokens_per_camera == {c: "8x8" for c in CAMERAS}
    out = _step(adapter, policy)
    print(f"smolvla real width: a-bar vs float64 reference {out['diff']:.2e}, afp {out['afp']:.4f}, "
          f"cosine {out['cos']:.3f}")
    assert out["layers"] == [0, 1]  # layer 0 self-attention, layer 1 cross-attention
    assert out["diff"] < 1e-5 and 0 < out["abar_sum"] <= 1 + 1e-5
    assert out["moved"] > 0


def test_pi05_at_pi05_base_width() -> None:
    from lerobot.policies.pi05 import modeling_pi05

    from afp_adapters.pi05.adapter import PI05Adapter

    for variant, want in (("gemma_2b", GEMMA_2B), ("gemma_300m", GEMMA_300M)):  # the values lerobot fixes in code
        cfg = modeling_pi05.get_gemma_config(variant)
        assert {k: getattr(cfg, k) for k in want} == want
    adapter = PI05Adapter()
    torch.manual_seed(0)
    tiny = dict(vlm_width=GEMMA_2B["width"], vlm_mlp=GEMMA_2B["mlp_dim"], expert_width=GEMMA_300M["width"],
                expert_mlp=GEMMA_300M["mlp_dim"], num_heads=8, num_kv_heads=1, head_dim=256, depth=1,
                vision_layers=1, **SIGLIP_SO400M)
    policy = adapter.build_policy(toy_meta(), {"tiny": tiny, **PI05_BASE, "train_expert_only": True,
                                               "freeze_vision_encoder": True})
    pwe = policy.model.paligemma_with_expert
    assert pwe.paligemma.config.vision_config.projection_dim == 2048
    batch = {k: torch.rand(1, 3, 48, 48) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    assert [(v.camera, v.offset, v.rows, v.cols) for v in grid.views] == [(CAMERAS[0], 0, 16, 16),
                                                                          (CAMERAS[1], 256, 16, 16)]
    images, _ = policy._preprocess_images(batch)
    assert [pwe.embed_image(img).shape[1] for img in images] == [256, 256]
    out = _step(adapter, policy)
    print(f"pi05 real width: a-bar vs float64 reference {out['diff']:.2e}, afp {out['afp']:.4f}, "
          f"cosine {out['cos']:.3f}")
    assert out["layers"] == [0]
    assert out["diff"] < 1e-5 and 0 < out["abar_sum"] <= 1 + 1e-5
    assert out["moved"] > 0
