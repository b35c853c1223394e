"""Motus at its published widths, truncated to one layer, on the CPU (issue 13 item 6).

The architecture goes through the real-Motus code path (``policy.motus_root``) on the stand-in clone
(``motus_standin/``) with ``load_pretrained_backbones=false``, so nothing is downloaded or written but
configs. Published values written here: Wan2.2-TI2V-5B (dim 3072 = 24 heads x 128, ffn 14336, freq 256,
text 4096 (umt5-xxl), 48 latent channels), Motus's RoboTwin config (384 x 320 video, 8 future frames,
video:action ratio 2, action expert 1024 wide, understanding expert 512, VLM features 2048, 14-dim
state/action), Qwen3-VL-2B's widths (text 2048 / 16 heads / 8 KV heads x 128, MLP 6144; vision 1024 /
16 heads, patch 16, merge 2) with a small vocabulary. Depth: 1 layer each.
"""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import torch

from afp.grounding import afp_loss, pool_mask_to_grid
from afp.pcgrad import afp_backward

STANDIN = Path(__file__).parent / "motus_standin"
CAMS = ["observation.images.cam_high", "observation.images.cam_left_wrist", "observation.images.cam_right_wrist"]
WAN_2_2_TI2V_5B = dict(dim=3072, num_heads=24, num_layers=1, ffn_dim=14336, freq_dim=256, text_dim=4096, in_dim=48)
MOTUS_ROBOTWIN = dict(num_layers=1, action_expert_dim=1024, action_expert_ffn_dim_multiplier=4,
                      und_expert_hidden_size=512, und_expert_ffn_dim_multiplier=4, vlm_adapter_input_dim=2048,
                      video_height=384, video_width=320, num_video_frames=8, video_action_freq_ratio=2,
                      global_downsample_rate=3, action_state_dim=14, action_dim=14, batch_size=1)


def _qwen3_vl_2b_widths(folder: Path) -> None:
    from transformers import Qwen2VLImageProcessor, Qwen3VLConfig, Qwen3VLProcessor, Qwen3VLVideoProcessor

    from afp.kit.tiny_tokenizer import build_tiny_tokenizer

    tok = build_tiny_tokenizer()
    tok.add_special_tokens({"additional_special_tokens": ["<|vision_start|>", "<|vision_end|>"]})
    template = ("{% for m in messages %}{% for c in m['content'] %}{% if c['type'] == 'image' %}<|vision_start|>"
                + tok.image_token + "<|vision_end|>{% else %}{{ c['text'] }}{% endif %}{% endfor %}{% endfor %}")
    proc = Qwen3VLProcessor(image_processor=Qwen2VLImageProcessor(patch_size=16, merge_size=2, temporal_patch_size=2),
                            tokenizer=tok, video_processor=Qwen3VLVideoProcessor(), chat_template=template)
    ids = tok.convert_tokens_to_ids
    Qwen3VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=2048, intermediate_size=6144, num_hidden_layers=1,
                         num_attention_heads=16, num_key_value_heads=8, head_dim=128, max_position_embeddings=4096,
                         rope_parameters={"rope_type": "default", "rope_theta": 5000000.0,
                                          "mrope_section": [24, 20, 20], "mrope_interleaved": True}),
        vision_config=dict(depth=1, hidden_size=1024, intermediate_size=4096, num_heads=16, out_hidden_size=2048,
                           patch_size=16, spatial_merge_size=2, temporal_patch_size=2, deepstack_visual_indexes=[0],
                           num_position_embeddings=2304),
        image_token_id=ids(proc.image_token), video_token_id=ids(proc.video_token),
        vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"),
    ).save_pretrained(folder)
    proc.save_pretrained(folder)


def test_motus_full_width_one_layer(tmp_path):
    from afp_adapters.motus.adapter import MotusAdapter

    wan, vlm = tmp_path / "Wan2.2-TI2V-5B", tmp_path / "Qwen3-VL-2B-Instruct"
    wan.mkdir()
    (wan / "config.json").write_text(json.dumps(WAN_2_2_TI2V_5B))
    _qwen3_vl_2b_widths(vlm)
    cfg = {**MOTUS_ROBOTWIN, "wan_checkpoint_path": str(wan), "wan_config_path": str(wan), "video_precision": "float32",
           "vlm_checkpoint_path": str(vlm), "load_pretrained_backbones": False}
    feats = {c: {"dtype": "video", "shape": (96, 128, 3)} for c in CAMS}
    feats.update({"observation.state": {"dtype": "float32", "shape": (14,)}, "action": {"dtype": "float32", "shape": (14,)}})
    meta = types.SimpleNamespace(features=feats, stats={}, fps=30)
    adapter = MotusAdapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(meta, {"motus_root": str(STANDIN), "motus_config": cfg})
    assert policy.video_model.wan_model.blocks[0].self_attn.q.weight.shape == (3072, 3072)
    assert policy.action_expert.blocks[0].wan_action_qkv.shape == (3, 24, 1024, 128)

    grid = adapter.token_grid(policy)  # 12 x 10: head rows 0-7, wrists rows 8-11, cols 0-4 and 5-9
    assert [(v.camera, v.offset, v.rows, v.cols, v.row_stride) for v in grid.views] == [
        (CAMS[0], 0, 8, 10, 10), (CAMS[1], 80, 4, 5, 10), (CAMS[2], 85, 4, 5, 10)]
    assert adapter.delta_timestamps(policy, meta)["action"][:2] == [3 / 30, 6 / 30]  # every 3rd frame, as Motus

    t = 1 + MOTUS_ROBOTWIN["num_video_frames"]
    raw = {c: torch.rand(1, t, 3, 96, 128) for c in CAMS}
    raw.update({"observation.state": torch.randn(1, 14), "action": torch.randn(1, 16, 14), "task": ["stack the cups"]})
    packed = adapter.pack_frames(policy, {c: raw[c] for c in CAMS})
    assert packed.shape == (1, t, 3, 384, 320)
    # T5-XXL is not built at full width here: its 4096-wide embeddings arrive pre-encoded (as Motus's datasets
    # store them); the VLM inputs come from the real processor path.
    raw["language_embeddings"] = torch.randn(1, 512, 4096)
    raw["vlm_inputs"] = adapter.states.get(policy).text.vlm_inputs(raw["task"], packed[:, 0])
    batch = adapter.preprocess(policy, raw)

    with adapter.attention_capture(policy, batch, reference=True) as rec:
        torch.manual_seed(1)
        loss, _ = adapter.policy_loss(policy, batch)
    diff = (rec.attention.double() - rec.reference_attention()).abs().max().item()
    assert len(rec) == 1 and rec.attention.shape == (1, 120) and diff < 1e-5, diff
    assert float(rec.attention.sum()) <= 1.0 + 1e-5

    masks = {c: torch.zeros(1, 96, 128) for c in CAMS}
    masks[CAMS[0]][:, 20:60, 30:90] = 1
    grounding = afp_loss(rec.attention, pool_mask_to_grid(masks, grid))
    params = [p for _, p in adapter.trainable_parameters(policy)]
    before = policy.action_expert.blocks[0].wan_action_qkv.detach().clone()
    stats = afp_backward(loss, grounding, params, lam=1.0)
    torch.optim.SGD(params, lr=1e-3).step()
    assert math.isfinite(stats.cosine) and stats.g_afp_norm > 0 and stats.g_act_norm > 0  # both gradients reached
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in params)
    assert not torch.equal(before, policy.action_expert.blocks[0].wan_action_qkv)
