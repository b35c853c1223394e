"""Motus adapter on a tiny, structurally faithful Motus (video | action | understanding MoT)."""

from __future__ import annotations

import json
import math
import types

import pytest
import torch
from family_fixtures import evaluate, one_thread, raw_batch, tiny_adapter_fixtures, toy_dataset, toy_meta  # noqa: F401 - fixture

from afp.grounding import afp_loss, pool_mask_to_grid

pytestmark = pytest.mark.usefixtures("one_thread")
CAMS3 = ["observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist"]


adapter, policy = tiny_adapter_fixtures("afp_adapters.motus.adapter:MotusAdapter")


def _meta3():
    feats = {c: {"dtype": "image", "shape": (96, 128, 3)} for c in CAMS3}
    feats["observation.state"] = {"dtype": "float32", "shape": (3,)}
    feats["action"] = {"dtype": "float32", "shape": (3,)}
    return types.SimpleNamespace(features=feats, stats={}, fps=10)


def test_real_motus_geometry_12x10_with_three_packed_cameras(adapter):
    from afp_adapters.motus.processor import pack_layout

    slots = pack_layout(CAMS3, 12, 10)
    assert [(s.top, s.left, s.rows, s.cols) for s in slots] == [(0, 0, 8, 10), (8, 0, 4, 5), (8, 5, 4, 5)]
    pol = adapter.build_policy(_meta3(), {"tiny": True, "video_height": 384, "video_width": 320})
    grid = adapter.token_grid(pol)
    head, left, right = grid.views
    assert (head.offset, head.rows, head.cols, head.row_stride) == (0, 8, 10, 10)
    assert (left.offset, left.rows, left.cols, left.row_stride) == (80, 4, 5, 10)
    assert (right.offset, right.rows, right.cols, right.row_stride) == (85, 4, 5, 10)
    assert right.key_indices()[:7].tolist() == [85, 86, 87, 88, 89, 95, 96]
    assert sorted(grid.key_indices().tolist()) == list(range(120))
    # packed pixels and the TokenGrid agree: a camera's content lands on exactly its tokens
    b, t = 1, pol.config.num_video_frames + 1
    images = {c: torch.zeros(b, t, 3, 96, 128) for c in CAMS3}
    images[CAMS3[2]] = torch.ones(b, t, 3, 96, 128)
    packed = adapter.pack_frames(pol, images)[:, 0, :1]  # [1, 1, 384, 320]
    cells = torch.nn.functional.avg_pool2d(packed, 32).reshape(-1)  # 12 x 10 cells, raster order
    lit = set(torch.nonzero(cells > 0).reshape(-1).tolist())
    w = pool_mask_to_grid({c: torch.ones(1, 96, 128) if c == CAMS3[2] else torch.zeros(1, 96, 128) for c in CAMS3}, grid)
    lit_mask = set(grid.key_indices()[w[0] > 0].tolist())
    assert lit == lit_mask and lit <= set(right.key_indices().tolist())


def test_packing_rejects_too_many_cameras():
    from afp_adapters.motus.processor import pack_layout

    with pytest.raises(ValueError, match="up to two wrist cameras"):
        pack_layout(["a", "b", "c", "d"], 12, 10)


def test_probe_equals_full_softmax_of_the_joint_attention(adapter, policy):
    from afp_adapters.motus.tiny import rope_apply

    batch = adapter.preprocess(policy, raw_batch(adapter, policy, (0, 5)))
    seen = []

    def keep(m, args, kwargs):
        seen.append((m, args, kwargs))

    handles = [b.self_attn.register_forward_pre_hook(keep, with_kwargs=True) for b in policy.video_model.wan_model.blocks]
    try:
        torch.manual_seed(0)
        out = adapter.forward(policy, batch)
    finally:
        for h in handles:
            h.remove()
    grid = adapter.token_grid(policy)
    refs = []
    for m, (x, _lens, grid_sizes, freqs), kw in seen:
        b, s = x.shape[:2]
        n, d = m.num_heads, m.head_dim
        k_v = rope_apply(m.norm_k(m.k(x)).view(b, s, n, d), grid_sizes, freqs)
        q_v = rope_apply(m.norm_q(m.q(x)).view(b, s, n, d), grid_sizes, freqs)
        q = torch.cat([q_v, kw["action_q"], kw["und_q"]], 1).transpose(1, 2)
        k = torch.cat([k_v, kw["action_k"], kw["und_k"]], 1).transpose(1, 2)
        probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1)  # full [B, H, L, L]
        rows = torch.arange(1, 1 + policy.config.action_chunk_size) + s  # action tokens, after the video
        refs.append(probs[:, :, rows][..., grid.key_indices()].mean(dim=(1, 2)))
    ref = torch.stack(refs)
    diff = (ref - out.layer_attention).abs().max().item()
    print(f"motus probe vs eager: max abs diff {diff:.3g}")
    assert diff < 1e-5, diff
    raw = raw_batch(adapter, policy, (0, 5))
    w = pool_mask_to_grid({c: raw["observation.afp_mask." + c.split(".")[-1]] for c in adapter.camera_keys(policy)}, grid)
    params = [policy.action_expert.blocks[0].wan_action_qkv, policy.video_model.wan_model.blocks[1].self_attn.k.weight]
    g_probe = torch.autograd.grad(afp_loss(out.attention, w).loss, params, retain_graph=True)
    g_ref = torch.autograd.grad(afp_loss(ref.mean(0), w).loss, params)
    for a, b in zip(g_probe, g_ref):
        assert (a - b).abs().max().item() < 1e-5 * max(1.0, b.abs().max().item())
        assert float(a.abs().sum()) > 0


def test_trainable_parameters_are_the_three_experts(adapter, policy):
    names = [n for n, _ in adapter.trainable_parameters(policy)]
    assert any(n.startswith("video_model.wan_model.") for n in names)
    assert any(n.startswith("action_expert.") for n in names)
    assert any(n.startswith("und_expert.") for n in names)
    assert not any(n.startswith(("vlm_model.", "video_model.vae.")) for n in names)


def test_finetune_cli_losses_fall_and_policy_reloads(adapter, tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app

    out = tmp_path / "run"
    args = ["finetune", "--adapter", "motus", "--dataset", str(toy_dataset()), "--masks", "feature",
            "--output-dir", str(out), "--steps", "40", "--batch-size", "2", "--seed", "0", "--no-progress",
            "--set", "policy.tiny=true", "--set", "afp.lam=30", "--set", "optim.lr=0.001", "--set", "optim.weight_decay=0",
            "--set", "log_every=10", "--set", "save_every=40"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 4 and all(math.isfinite(r["action_loss"]) and math.isfinite(r["afp_loss"]) for r in rows)
    pol_dir = out / "policy"
    loaded = adapter.load_policy(str(pol_dir), toy_meta())
    fresh = adapter.build_policy(toy_meta(), {"tiny": True})  # the same initialisation the run started from (seed 0)
    act0, afp0 = evaluate(adapter, fresh)
    act1, afp1 = evaluate(adapter, loaded)
    print(f"motus e2e: loss {act0:.4f} -> {act1:.4f}, afp {afp0:.4f} -> {afp1:.4f}")
    assert act1 < act0 and afp1 < 0.7 * afp0
    batch = adapter.preprocess(loaded, raw_batch(adapter, loaded, (0, 5)))
    torch.manual_seed(2)
    la = adapter.forward(loaded, batch)
    torch.manual_seed(2)
    lf = adapter.forward(fresh, batch)
    assert not torch.allclose(la.attention, lf.attention)  # the trained weights were saved and loaded
    again = adapter.load_policy(str(pol_dir), toy_meta())
    torch.manual_seed(2)
    lb = adapter.forward(again, batch)
    assert torch.equal(la.action_loss, lb.action_loss)



def test_describe_says_tiny_and_the_packed_layout(adapter, policy):
    # (grid, a-bar range/reference, gradient path, loss identity, cleanup, save/reload: afp.testing's contract suite)
    info = adapter.describe(policy)
    assert info.tiny is True and info.checkpoint_format == "motus" and info.loader_needs_afp
    assert info.trained_layers == [0, 1] and info.tokens_per_camera == {
        "observation.images.top": "4x10", "observation.images.wrist": "2x5"}


def test_no_checkpoint_and_no_tiny_is_a_clear_error(adapter, tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app
    from afp_adapters.motus.adapter import MotusSetupError

    with pytest.raises(MotusSetupError, match="policy.motus_root.*policy.tiny=true"):
        adapter.build_policy(toy_meta(), {})
    res = CliRunner().invoke(app, ["finetune", "--adapter", "motus", "--dataset", str(toy_dataset()), "--masks",
                                   "feature", "--output-dir", str(tmp_path / "run"), "--steps", "1", "--no-progress"])
    assert res.exit_code == 2, res.output  # a UserError: one 'error:' line, no traceback
    assert "policy.motus_root" in res.output and "policy.tiny=true" in res.output


def test_normalization_options():
    import types

    from afp_adapters.motus.processor import normalize, settings_for

    feats = {"observation.images.top": {"dtype": "image", "shape": (48, 48, 3)},
             "observation.state": {"dtype": "float32", "shape": (2,)}, "action": {"dtype": "float32", "shape": (2,)}}
    stats = {k: {"mean": [1.0, 2.0], "std": [2.0, 4.0], "min": [-3.0, 0.0], "max": [5.0, 4.0]}
             for k in ("observation.state", "action")}
    meta = types.SimpleNamespace(features=feats, stats=stats, fps=10)
    x = torch.tensor([[-3.0, 0.0], [5.0, 4.0]])
    s, dims = settings_for(meta, {"normalization": "min_max"})
    assert dims == (2, 2) and torch.allclose(normalize(x, s, "action"), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    s, _ = settings_for(meta, {})
    assert torch.allclose(normalize(x, s, "state"), torch.tensor([[-2.0, -0.5], [2.0, 0.5]]))
    s, _ = settings_for(meta, {"normalization": "none"})
    assert torch.equal(normalize(x, s, "state"), x)
    with pytest.raises(ValueError, match="policy.normalization"):
        settings_for(meta, {"normalization": "zscore"})
