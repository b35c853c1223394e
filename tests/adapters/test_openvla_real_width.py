"""OpenVLA at the published widths, truncated depth, random weights (nothing is downloaded).

openvla-7b: DINOv2 ViT-L/14 with 4 registers + SigLIP SO400M/14, both at 224 px (16 x 16 = 256 patches each,
fused on channels: 1024 + 1152 = 2176), the fused-GELU projector to 4096, Llama-2-7B layers (4096 wide,
32 heads, MLP 11008). Truncated: each tower has 2 blocks (the featurizer reads the second-to-last block, so
one block runs), the LLM 1 layer. The vocabulary is reduced to the tiny tokenizer's 384 + 64 pad rows: the
real 32064 x 4096 embedding and output head alone are 1 GB in float32 each and add nothing to what is checked.
Checks: the token grid is what the towers produce, a-bar equals the float64 reference, one AFP + PCGrad step
moves the LoRA weights.
"""

from __future__ import annotations

import time

import torch
from family_fixtures import raw_batch, toy_meta

from afp.grounding import afp_loss, pool_mask_to_grid
from afp.pcgrad import afp_backward

LLAMA2_7B = {"model_type": "llama", "hidden_size": 4096, "intermediate_size": 11008, "num_attention_heads": 32,
             "num_key_value_heads": 32, "max_position_embeddings": 2048, "rms_norm_eps": 1e-6, "rope_theta": 10000.0,
             "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 32000, "tie_word_embeddings": False,
             "hidden_act": "silu"}
OPENVLA_7B = {
    "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "llama2-7b-pure",
    "arch_specifier": "no-align+fused-gelu-mlp", "use_fused_vision_backbone": True,
    "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
    "timm_override_act_layers": [None, None], "image_sizes": [224, 224], "image_resize_strategy": "resize-naive",
    "n_action_bins": 256, "pad_to_multiple_of": 64, "pad_token_id": 32000, "norm_stats": None,
}


def test_real_width_grid_reference_and_one_afp_pcgrad_step():
    from afp.kit.tiny_text import make_tiny_tokenizer
    from afp_adapters.openvla.adapter import OpenVLAAdapter, model_of
    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

    t0 = time.perf_counter()
    torch.manual_seed(0)
    tok = make_tiny_tokenizer()
    text = {**LLAMA2_7B, "num_hidden_layers": 1, "vocab_size": len(tok) + 64, "pad_token_id": 3}
    model = OpenVLAForActionPrediction.random_init(
        {**OPENVLA_7B, "text_config": text, "pad_token_id": 3}, timm_overrides=[{"depth": 2}, {"depth": 2}])
    vb = model.vision_backbone
    assert (vb.featurizer.embed_dim, vb.fused_featurizer.embed_dim, vb.embed_dim) == (1024, 1152, 2176)
    assert vb.featurizer.num_prefix_tokens == 5 and vb.fused_featurizer.num_prefix_tokens == 0  # CLS + 4 registers
    assert tuple(model.projector.fc1.weight.shape) == (4 * 2176, 2176)
    assert tuple(model.projector.fc2.weight.shape) == (4096, 4 * 2176)
    adapter = OpenVLAAdapter()
    meta = toy_meta()
    policy = adapter.wrap_model(model, tok, meta, options={"cameras": ["observation.images.top"]})
    raw = raw_batch(adapter, policy, (0,))
    batch = adapter.preprocess(policy, raw)
    assert batch["pixel_values"][0].shape == (1, 6, 224, 224)
    grid = adapter.token_grid(policy)
    assert [(v.offset, v.rows, v.cols) for v in grid.views] == [(1, 16, 16)]
    with torch.no_grad():
        feats = model_of(policy).vision_backbone(batch["pixel_values"][0])
    assert feats.shape == (1, 256, 2176)  # 256 patches per fused backbone, registers/CLS dropped

    named = adapter.trainable_parameters(policy)
    with adapter.attention_capture(policy, batch, reference=True) as rec:
        loss, _ = adapter.policy_loss(policy, batch)
    diff = (rec.attention.double() - rec.reference_attention()).abs().max().item()
    assert rec.attention.shape == (1, 256) and diff < 1e-6, diff
    masks = {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in adapter.camera_keys(policy)}
    gl = afp_loss(rec.attention, pool_mask_to_grid(masks, grid))
    before = {n: p.detach().clone() for n, p in named if "lora_B" in n and "language_model" in n}
    stats = afp_backward(loss, gl, named, lam=1.0, mode="pcgrad")
    opt = torch.optim.AdamW([p for _, p in named], lr=1e-3)
    opt.step()
    moved = [n for n, p in named if n in before and not torch.equal(p.detach(), before[n])]
    elapsed = time.perf_counter() - t0
    print(f"openvla real width: a-bar vs float64 {diff:.2g}, cosine {stats.cosine:.3f}, {elapsed:.1f}s")
    assert moved and torch.isfinite(loss) and torch.isfinite(gl.loss)


# openvla/openvla-7b at revision 47a0ec7fc4ec123775a391911046cf33cf9ed83f: 982 tensors in its three safetensors
# shards; sha256 of the sorted "name [shape]" lines of their headers (as recorded publicly; not downloaded here).
RELEASED_TENSORS = 982
RELEASED_INVENTORY_SHA256 = "99212ba7b2a20bff01a94924f778724810deca58ecd0cfc4beddd9b81bd1398f"


def test_full_size_model_has_the_released_checkpoints_tensor_names_and_shapes():
    """All 32 layers and 24/27 tower blocks, on the meta device (no memory): what the native loader expects
    is exactly the released checkpoint's tensor inventory (so loading it consumes every tensor)."""
    import hashlib

    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction, to_checkpoint_name

    text = {**LLAMA2_7B, "num_hidden_layers": 32, "vocab_size": 32064}
    model = OpenVLAForActionPrediction.from_config_fields({**OPENVLA_7B, "text_config": text}, meta=True)
    inventory = {to_checkpoint_name(k): list(v.shape) for k, v in model.state_dict().items()}
    assert len(inventory) == RELEASED_TENSORS
    assert inventory["vision_backbone.featurizer.blocks.23.ls1.scale_factor"] == [1024]
    assert inventory["language_model.lm_head.weight"] == [32064, 4096]
    assert model.vocab_size == 32000
    lines = "\n".join(f"{name} {shape}" for name, shape in sorted(inventory.items()))
    assert hashlib.sha256(lines.encode()).hexdigest() == RELEASED_INVENTORY_SHA256
