"""The real-Motus code path (policy.motus_root), on a stand-in clone laid out like thu-ml/Motus at toy widths.

``motus_standin/`` (see its README) has Motus's module paths, class names, config fields and calls; its
backbones (Wan config + weights, T5 checkpoint + tokenizer, a Qwen3-VL folder with processor) are written
here into a temporary folder, at the paths a Motus config names. Nothing here is Motus itself.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from family_fixtures import one_thread, raw_batch, toy_dataset, toy_meta  # noqa: F401 - fixture

pytestmark = pytest.mark.usefixtures("one_thread")
STANDIN = Path(__file__).parent / "motus_standin"


def _tiny_qwen3_vl(folder: Path) -> None:
    """A random Qwen3-VL (1 text layer, 1 vision block) and its processor, saved like a hub folder."""
    from transformers import (
        Qwen2VLImageProcessor,
        Qwen3VLConfig,
        Qwen3VLForConditionalGeneration,
        Qwen3VLProcessor,
        Qwen3VLVideoProcessor,
    )

    from afp.kit.tiny_tokenizer import build_tiny_tokenizer

    tok = build_tiny_tokenizer()
    tok.add_special_tokens({"additional_special_tokens": ["<|vision_start|>", "<|vision_end|>", "<|im_start|>",
                                                          "<|im_end|>"]})
    template = ("{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
                "{% if c['type'] == 'image' %}<|vision_start|>" + tok.image_token + "<|vision_end|>"
                "{% else %}{{ c['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endfor %}"
                "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
    proc = Qwen3VLProcessor(
        image_processor=Qwen2VLImageProcessor(patch_size=16, merge_size=2, temporal_patch_size=2,
                                              min_pixels=32 * 32, max_pixels=64 * 64 * 4),
        tokenizer=tok, video_processor=Qwen3VLVideoProcessor(patch_size=16, merge_size=2, temporal_patch_size=2),
        chat_template=template)
    ids = tok.convert_tokens_to_ids
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=512,
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3],
                                          "mrope_interleaved": True}),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32,
                           patch_size=16, spatial_merge_size=2, temporal_patch_size=2, deepstack_visual_indexes=[0],
                           num_position_embeddings=64),
        image_token_id=ids(proc.image_token), video_token_id=ids(proc.video_token),
        vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"))
    torch.manual_seed(3)
    Qwen3VLForConditionalGeneration(cfg).save_pretrained(folder)
    proc.save_pretrained(folder)


@pytest.fixture(scope="module")
def motus_config(tmp_path_factory) -> Path:
    """Backbone folders at the paths a Motus config names, and that config (MotusConfig fields, JSON)."""
    from transformers import UMT5Config, UMT5EncoderModel

    from afp.kit.tiny_tokenizer import build_tiny_tokenizer
    from afp_adapters.motus.checkpoint import T5_CHECKPOINT, T5_TOKENIZER, import_motus

    root = tmp_path_factory.mktemp("motus-backbones")
    import_motus(str(STANDIN))
    from models.wan_model import WEIGHTS, WanVideoModel
    from wan.modules.t5 import TINY_UMT5

    wan = root / "Wan2.2-TI2V-5B"
    wan.mkdir()
    (wan / "config.json").write_text(json.dumps(dict(dim=32, num_heads=2, num_layers=2, ffn_dim=64, freq_dim=32,
                                                     text_dim=32)))
    torch.manual_seed(1)
    torch.save(WanVideoModel.from_config(wan).state_dict(), wan / WEIGHTS)
    torch.save(UMT5EncoderModel(UMT5Config(**TINY_UMT5)).state_dict(), wan / T5_CHECKPOINT)
    build_tiny_tokenizer().save_pretrained(wan / T5_TOKENIZER)
    _tiny_qwen3_vl(root / "Qwen3-VL-2B-Instruct")
    cfg = dict(wan_checkpoint_path=str(wan), wan_config_path=str(wan), vae_path=str(wan / "Wan2.2_VAE.pth"),
               video_precision="float32", vlm_checkpoint_path=str(root / "Qwen3-VL-2B-Instruct"),
               und_expert_hidden_size=24, vlm_adapter_input_dim=32, num_layers=2, action_expert_dim=24,
               global_downsample_rate=1, video_action_freq_ratio=1, num_video_frames=4, video_height=192,
               video_width=320, batch_size=2)
    (root / "motus.json").write_text(json.dumps(cfg))
    return root / "motus.json"


def _finetune(args: list[str]) -> None:
    from typer.testing import CliRunner

    from afp.cli.main import app

    res = CliRunner().invoke(app, ["finetune", "--adapter", "motus", "--dataset", str(toy_dataset()), "--masks",
                                   "feature", "--batch-size", "2", "--seed", "0", "--no-progress", *args])
    assert res.exit_code == 0, res.output + repr(res.exception)


def test_finetune_reaches_real_motus_and_its_save_reloads(motus_config, tmp_path):
    from afp_adapters.motus.adapter import MotusAdapter
    from afp_adapters.motus.checkpoint import AFP_FILE, CONFIG_FILE, WEIGHTS_FILE

    out = tmp_path / "run"
    _finetune(["--output-dir", str(out), "--steps", "3", "--set", f"policy.motus_root={STANDIN}",
               "--set", f"policy.motus_config={motus_config}", "--set", "log_every=1", "--set", "save_every=3"])
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(math.isfinite(r["action_loss"]) and math.isfinite(r["afp_loss"]) for r in rows)
    saved = out / "policy"
    assert {WEIGHTS_FILE, CONFIG_FILE, AFP_FILE} <= {p.name for p in saved.iterdir()}

    adapter = MotusAdapter()
    loaded = adapter.load_policy(str(saved))  # no options: motus_config.json and afp_motus.json suffice
    assert type(loaded).__module__ == "models.motus" and adapter.describe(loaded).tiny is False
    on_disk = torch.load(saved / WEIGHTS_FILE, map_location="cpu")["module"]
    assert all(torch.equal(v, on_disk[k]) for k, v in loaded.state_dict().items())
    fresh = adapter.build_policy(toy_meta(), {"motus_root": str(STANDIN), "motus_config": str(motus_config)})
    trained = [k for k, v in fresh.state_dict().items() if not torch.equal(v, on_disk[k])]
    assert trained and all(k.startswith(("video_model.wan_model.", "action_expert.", "und_expert.")) for k in trained)

    # inputs come from the task strings through the config's own encoders (T5 at wan_checkpoint_path, Qwen3-VL)
    batch = adapter.preprocess(loaded, raw_batch(adapter, loaded, (0, 5)))
    assert batch["language_embeddings"].shape == (2, 512, 32) and batch["language_embeddings"][:, :3].abs().sum() > 0
    assert {"input_ids", "attention_mask", "pixel_values", "image_grid_thw"} <= set(batch["vlm_inputs"])
    with adapter.attention_capture(loaded, batch, reference=True) as rec:
        torch.manual_seed(0)
        loss, info = adapter.policy_loss(loaded, batch)
    diff = (rec.attention.double() - rec.reference_attention()).abs().max().item()
    assert len(rec) == 2 and diff < 1e-5 and math.isfinite(float(loss)) and "video_loss" in info

    # --pretrained with the clone's options: the trainer hands policy options to load_policy
    again = tmp_path / "again"
    _finetune(["--output-dir", str(again), "--steps", "1", "--pretrained", str(saved),
               "--set", f"policy.motus_root={STANDIN}", "--set", "save_every=1"])
    assert (again / "policy" / WEIGHTS_FILE).is_file()


@pytest.mark.parametrize("kind", ["extended_prefix_isolation", "extended_chunk_causal"])
def test_dict_masks_mean_what_motus_runs(motus_config, kind):
    """dict_mask_allowed equals the stand-in's multi-call execution of Motus's dict masks."""
    from wan.modules.model import WanSelfAttention

    from afp_adapters.motus.capture import dict_mask_allowed

    lv, la, lu = 12, 9, 5
    mask = {"type": kind, "video_token_len": lv, "action_token_len": la, "und_token_len": lu,
            "prefix_video_token_len": 8, "future_action_start": 5, "future_action_end": 9,
            "future_chunk_ranges": [{"video_start": 12, "video_end": 12, "action_start": lv + 5, "action_end": lv + 7},
                                    {"video_start": 8, "video_end": 12, "action_start": lv + 7, "action_end": lv + 9}]}
    total = lv + la + lu
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, total, 2, 8, dtype=torch.float64) for _ in range(3))
    ran = WanSelfAttention._dict_mask_attention(q, k, v, mask)
    allowed = dict_mask_allowed(mask, torch.arange(total), total)
    scores = (q.transpose(1, 2) @ k.transpose(1, 2).transpose(-1, -2)) / math.sqrt(8)
    ref = torch.softmax(scores.masked_fill(~allowed, float("-inf")), dim=-1) @ v.transpose(1, 2)
    assert torch.allclose(ran, ref.transpose(1, 2), atol=1e-10)
    assert not allowed[lv + 1, 8:lv].any() and allowed[lv + 1, :8].all()  # base actions: prefix video only


def test_capture_reads_a_dict_mask_through_the_hooks(motus_config):
    """A dict-masked joint attention call: the recorded a-bar is the prefix-only softmax Motus computes."""
    from wan.modules.model import rope_apply

    from afp_adapters.motus.adapter import MotusAdapter

    adapter = MotusAdapter()
    policy = adapter.build_policy(toy_meta(), {"motus_root": str(STANDIN), "motus_config": str(motus_config)})
    attn = policy.video_model.wan_model.blocks[0].self_attn
    grid = adapter.token_grid(policy)  # the first latent frame: 6 x 10 tokens
    b, (f, h, w), n, d = 2, (2, 6, 10), attn.num_heads, attn.head_dim
    lv, la, lu = f * h * w, 9, 5  # video, [state, 4 actions, 4 registers], understanding
    torch.manual_seed(0)
    x = torch.randn(b, lv, n * d)
    aq, ak, av, uq, uk, uv = (torch.randn(b, length, n, d) for length in (la, la, la, lu, lu, lu))
    grid_sizes = torch.tensor([[f, h, w]] * b)
    freqs = policy.video_model.wan_model.freqs
    mask = {"type": "extended_prefix_isolation", "video_token_len": lv, "action_token_len": la, "und_token_len": lu,
            "prefix_video_token_len": h * w, "future_action_start": la, "future_action_end": la}
    call = dict(action_q=aq, action_k=ak, action_v=av, und_q=uq, und_k=uk, und_v=uv)
    with adapter.attention_capture(policy, {}, reference=True) as rec:
        attn(x, torch.full((b,), lv + la + lu), grid_sizes, freqs, **call, attn_mask=mask)
    with adapter.attention_capture(policy, {}) as unmasked:
        attn(x, torch.full((b,), lv + la + lu), grid_sizes, freqs, **call)
    k = torch.cat([rope_apply(attn.norm_k(attn.k(x)).view(b, lv, n, d), grid_sizes, freqs), ak, uk], 1).transpose(1, 2)
    q = aq[:, 1:5].transpose(1, 2)  # the action tokens
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(d)
    scores[..., h * w : lv] = float("-inf")  # prefix queries do not see the future video frame
    ref = torch.softmax(scores, dim=-1)[..., grid.key_indices()].mean(dim=(1, 2))
    assert (rec.attention - ref).abs().max() < 1e-5
    assert (rec.attention.double() - rec.reference_attention()).abs().max() < 1e-5
    assert (unmasked.attention - ref).abs().max() > 1e-3  # the mask mattered


def test_pretrain_mode_has_no_state_token_or_registers(motus_config):
    from afp_adapters.motus.adapter import MotusAdapter

    adapter = MotusAdapter()
    policy = adapter.build_policy(toy_meta(), {"motus_root": str(STANDIN), "motus_config": str(motus_config),
                                               "training_mode": "pretrain"})
    assert policy.action_expert.config.num_registers == 0
    assert adapter.segment_rows(policy).tolist() == [0, 1, 2, 3]  # the chunk itself
    batch = adapter.preprocess(policy, raw_batch(adapter, policy, (0, 5)))
    with adapter.attention_capture(policy, batch, reference=True) as rec:
        adapter.policy_loss(policy, batch)
    assert len(rec) == 2 and (rec.attention.double() - rec.reference_attention()).abs().max() < 1e-5
