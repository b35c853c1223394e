"""FastWAM adapter on LeRobot's real FastWAM classes, built offline at toy width."""

from __future__ import annotations

import json
import math

import pytest
import torch
from family_fixtures import evaluate, one_thread, raw_batch, tiny_adapter_fixtures, toy_dataset, toy_meta  # noqa: F401 - fixture

from afp.grounding import afp_loss, pool_mask_to_grid

pytestmark = pytest.mark.usefixtures("one_thread")


adapter, policy = tiny_adapter_fixtures("afp_adapters.fastwam.adapter:FastWAMAdapter")


@pytest.fixture(scope="module")
def batch(adapter, policy):
    return adapter.preprocess(policy, raw_batch(adapter, policy, (0, 5)))


def test_token_grid_packs_cameras_side_by_side(adapter, policy):
    grid = adapter.token_grid(policy)
    top, wrist = grid.views
    assert (top.camera, top.offset, top.rows, top.cols, top.row_stride) == ("observation.images.top", 0, 4, 4, 8)
    assert (wrist.offset, wrist.rows, wrist.cols, wrist.row_stride) == (4, 4, 4, 8)
    assert wrist.key_indices()[:6].tolist() == [4, 5, 6, 7, 12, 13]
    assert sorted(grid.key_indices().tolist()) == list(range(32))  # exactly the first latent frame
    assert adapter.query_rows(policy).tolist() == [64, 65, 66, 67]  # 2 latent frames x 32, then 4 actions


def _record_joint_inputs(policy, monkeypatch):
    """Test-side recorder at the same hook point, on the class (the adapter's capture shadows the instance)."""
    seen = []
    cls = type(policy.model.mot.layers[0])
    inner = cls._mixed_attention

    def rec(self, q_cat, k_cat, v_cat, attention_mask):
        seen.append((q_cat, k_cat, attention_mask))
        return inner(self, q_cat=q_cat, k_cat=k_cat, v_cat=v_cat, attention_mask=attention_mask)

    monkeypatch.setattr(cls, "_mixed_attention", rec)
    return seen


def test_probe_equals_full_softmax_rows_with_gradients(adapter, policy, batch, monkeypatch):
    seen = _record_joint_inputs(policy, monkeypatch)
    torch.manual_seed(0)
    out = adapter.forward(policy, batch)
    monkeypatch.undo()
    heads = policy.model.mot.num_heads
    rows, cols = adapter.query_rows(policy), adapter.token_grid(policy).key_indices()
    assert len(seen) == len(policy.model.mot.layers) == out.layer_attention.shape[0]
    refs = []
    for q_cat, k_cat, mask in seen:
        b, s, _ = q_cat.shape
        q = q_cat.view(b, s, heads, -1).transpose(1, 2)
        k = k_cat.view(b, s, heads, -1).transpose(1, 2)
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        probs = torch.softmax(scores.masked_fill(~mask, float("-inf")), dim=-1)  # full [B, H, S, S]
        refs.append(probs[:, :, rows][..., cols].mean(dim=(1, 2)))
    ref = torch.stack(refs)
    diff = (ref - out.layer_attention).abs().max().item()
    print(f"fastwam probe vs eager: max abs diff {diff:.3g}")
    assert diff < 1e-5, diff
    w = pool_mask_to_grid({c: batch_mask for c, batch_mask in _masks(adapter, policy).items()}, out.grid)
    params = [p for n, p in adapter.trainable_parameters(policy) if "blocks.action.self_attn.q" in n][:2]
    g_probe = torch.autograd.grad(afp_loss(out.attention, w).loss, params, retain_graph=True)
    g_ref = torch.autograd.grad(afp_loss(ref.mean(0), w).loss, params)
    for a, b in zip(g_probe, g_ref):
        assert (a - b).abs().max().item() < 1e-5 * max(1.0, b.abs().max().item())
    assert sum(float(g.abs().sum()) for g in g_probe) > 0
    # the action rows see only the first frame and the actions (FastWAM's MoT mask)
    assert bool(seen[0][2][64, :32].all()) and not bool(seen[0][2][64, 32:64].any())


def _masks(adapter, policy):
    raw = raw_batch(adapter, policy, (0, 5))
    return {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in adapter.camera_keys(policy)}


def test_gradient_checkpointing_keeps_the_capture(adapter, batch):
    pol = adapter.build_policy(toy_meta(), {"tiny": True, "use_gradient_checkpointing": True,
                                            "mot_checkpoint_mixed_attn": True})
    pol.train()
    torch.manual_seed(4)
    out = adapter.forward(pol, batch)
    assert out.layer_attention.shape[0] == len(pol.model.mot.layers)
    grads = torch.autograd.grad(out.attention.square().sum(), [p for _, p in adapter.trainable_parameters(pol)],
                                allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)


def test_image_sizes_that_split_tokens_across_cameras_are_refused(adapter):
    pol = adapter.build_policy(toy_meta(), {"tiny": True, "image_size": (128, 224)})
    with pytest.raises(ValueError, match="multiple of 32 wide"):
        adapter.token_grid(pol)


def test_finetune_cli_losses_fall_and_policy_reloads(adapter, tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app

    out = tmp_path / "run"
    args = ["finetune", "--adapter", "fastwam", "--dataset", str(toy_dataset()), "--masks", "feature",
            "--output-dir", str(out), "--steps", "30", "--batch-size", "2", "--seed", "0", "--no-progress",
            "--set", "policy.tiny=true", "--set", "afp.lam=2000", "--set", "optim.lr=0.003",
            "--set", "optim.weight_decay=0", "--set", "log_every=10", "--set", "save_every=30"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(math.isfinite(r["action_loss"]) and math.isfinite(r["afp_loss"]) for r in rows)
    pol_dir = out / "policy"
    torch.manual_seed(0)  # the trainer seeds 0 before building: the same initialisation
    act0, afp0 = evaluate(adapter, adapter.build_policy(toy_meta(), {"tiny": True}))
    act1, afp1 = evaluate(adapter, adapter.load_policy(str(pol_dir), toy_meta()))
    print(f"fastwam e2e: loss {act0:.4f} -> {act1:.4f}, afp {afp0:.4f} -> {afp1:.4f}")
    assert act1 < act0 and afp1 < 0.7 * afp0
    assert (pol_dir / "model.safetensors").is_file() and (pol_dir / "config.json").is_file()
    loaded = adapter.load_policy(str(pol_dir), toy_meta())
    again = adapter.load_policy(str(pol_dir), toy_meta())
    b = adapter.preprocess(loaded, raw_batch(adapter, loaded, (0, 5)))
    torch.manual_seed(3)
    la = adapter.forward(loaded, b)
    torch.manual_seed(3)
    lb = adapter.forward(again, b)
    assert torch.equal(la.action_loss, lb.action_loss) and torch.equal(la.attention, lb.attention)
    fresh = adapter.build_policy(toy_meta(), {"tiny": True})
    trained_sd, fresh_sd = loaded.state_dict(), fresh.state_dict()
    assert trained_sd.keys() == fresh_sd.keys()
    assert any(not torch.equal(trained_sd[k], fresh_sd[k]) for k in trained_sd)



def test_describe_says_tiny_and_which_loader(adapter, policy):
    # (grid, a-bar range/reference, gradient path, loss identity, cleanup, save/reload: afp.testing's contract suite)
    from afp_adapters.fastwam.adapter import LOADER

    info = adapter.describe(policy)
    assert info.tiny is True and info.checkpoint_format == "lerobot" and info.loader_needs_afp
    assert info.trained_layers == list(range(len(policy.model.mot.layers)))
    bare = adapter.describe()
    assert bare.loader == LOADER and not bare.loader_needs_afp and bare.tiny is None


def test_a_base_with_other_statistics_is_loaded_with_the_datasets(adapter, tmp_path):
    """As lerobot-train does: the base's normaliser/unnormaliser get the fine-tuning dataset's statistics,
    except on resume, where the run's own saved statistics stay."""
    import copy

    import numpy as np

    from afp.kit.lerobot import step_of

    shifted = copy.copy(toy_meta())
    shifted.stats = copy.deepcopy(shifted.stats)
    shifted.stats["action"]["mean"] = np.asarray(shifted.stats["action"]["mean"]) + 3.0
    shifted.stats["action"]["std"] = np.asarray(shifted.stats["action"]["std"]) * 5.0
    base = tmp_path / "base"
    adapter.save_policy(adapter.build_policy(shifted, {"tiny": True}), str(base))

    def action_mean(policy, which: str, name: str) -> torch.Tensor:
        pipeline = getattr(adapter.states.get(policy), which)
        return step_of(pipeline, name)._tensor_stats["action"]["mean"].cpu().reshape(-1)  # noqa: SLF001

    want = torch.as_tensor(np.asarray(toy_meta().stats["action"]["mean"]), dtype=torch.float32).reshape(-1)
    old = torch.as_tensor(np.asarray(shifted.stats["action"]["mean"]), dtype=torch.float32).reshape(-1)
    loaded = adapter.load_policy(str(base), toy_meta())
    assert torch.allclose(action_mean(loaded, "preprocessor", "normalizer_processor"), want)
    assert torch.allclose(action_mean(loaded, "postprocessor", "unnormalizer_processor"), want)
    resumed = adapter.load_policy(str(base), toy_meta(), resume=True)
    assert torch.allclose(action_mean(resumed, "preprocessor", "normalizer_processor"), old)
