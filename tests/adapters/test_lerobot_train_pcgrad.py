"""One-sided PCGrad inside ``lerobot-train`` (integrations/lerobot-train, ``--policy.afp_mode=pcgrad``).

The plugin policies take both gradients inside ``forward`` and return a surrogate loss whose gradient is the
PCGrad combination. Shown here: the surrogate's gradient is exactly what ``afp.pcgrad.afp_backward`` puts in
``p.grad`` (SmolVLA and pi0.5), and a real ``lerobot-train`` step of a tiny ``smolvla_afp`` moves the weights
exactly as one ``afp finetune`` step does from the same weights on the same batch.
"""

from __future__ import annotations

import glob
import json
import logging
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from vla_fixtures import masks_of, one_thread, toy_dataset, toy_meta  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")

# Tiny random-init policies: |g_afp| ~ 1e-3 |g_act|, so lambda is large enough for the projection to matter.
LAM = 3000.0


def _toy_batch(cfg: Any, frames: tuple[int, ...]) -> dict[str, Any]:
    """LeRobot's own dataset and processors on afp's toy dataset (masks ride along as features)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from torch.utils.data import default_collate

    meta = toy_meta()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/toy", root=toy_dataset(), delta_timestamps=resolve_delta_timestamps(cfg, meta),
                        video_backend="pyav")
    return pre(default_collate([ds[i] for i in frames]))


def _surrogate_vs_afp_backward(policy: Any, parent: Any, adapter: Any, batch: dict[str, Any]) -> dict[str, float]:
    """The plugin's forward + ``backward()`` against afp's ``afp_backward`` on the same pass (same seed)."""
    from afp.grounding import afp_loss, pool_mask_to_grid
    from afp.pcgrad import afp_backward

    ps = [p for p in policy.parameters() if p.requires_grad]
    policy.train()
    torch.manual_seed(4)
    loss, info = policy.forward(dict(batch))
    loss.backward()
    got = [None if p.grad is None else p.grad.clone() for p in ps]
    policy.zero_grad(set_to_none=True)
    plain = {k: v for k, v in batch.items() if "afp_mask" not in k}
    torch.manual_seed(4)
    with adapter.attention_capture(policy, plain) as rec:
        act, _ = parent.forward(policy, plain)
    masks = {c: (m[:, -1] if m.dim() == 5 else m) for c, m in masks_of(batch, adapter.camera_keys(policy)).items()}
    gl = afp_loss(rec.attention, pool_mask_to_grid(masks, rec.grid))
    stats = afp_backward(act, gl, ps, lam=LAM, mode="pcgrad")
    want = [p.grad for p in ps]
    policy.zero_grad(set_to_none=True)
    assert [g is None for g in got] == [g is None for g in want]
    assert any(g is not None for g in got)
    for g, w in zip(got, want):
        if g is not None:
            torch.testing.assert_close(g, w, rtol=1e-6, atol=1e-9)
    # The value is the weighted objective (what LeRobot logs as `loss`); the stats are afp_backward's.
    assert torch.allclose(loss, act.detach() + LAM * gl.loss.detach(), rtol=1e-6)
    assert info["afp_projected"] == float(stats.projected)
    assert abs(info["afp_cosine"] - stats.cosine) < 1e-9
    return info


def test_smolvla_afp_surrogate_gradient_is_afp_backwards_pcgrad() -> None:
    import lerobot_policy_afp  # noqa: F401 - registers smolvla_afp / pi05_afp
    from lerobot.policies.factory import make_policy, make_policy_config
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from afp_adapters.smolvla.adapter import SmolVLAAdapter
    from afp_adapters.smolvla.tiny import tiny_smolvla_overrides

    cfg = make_policy_config("smolvla_afp", afp_lam=LAM, **tiny_smolvla_overrides())
    assert cfg.afp_mode == "pcgrad"  # the default, as afp finetune's
    torch.manual_seed(1)  # an init whose gradients conflict on this batch (measured: cosine -0.03)
    policy = make_policy(cfg, ds_meta=toy_meta())
    batch = _toy_batch(cfg, tuple(range(8)))
    info = _surrogate_vs_afp_backward(policy, SmolVLAPolicy, SmolVLAAdapter(), batch)
    assert info["afp_projected"] == 1.0 and info["afp_c_act"] > 1.0  # the projection is exercised
    from afp.errors import UserError

    with pytest.raises(UserError, match="per-sample losses"):  # lerobot-train's sample weighting
        policy.forward(dict(batch), reduction="none")
    # weighted mode is the plain sum: its gradient differs from PCGrad's here.
    policy.config.afp_mode = "weighted"
    torch.manual_seed(4)
    loss, _ = policy.forward(dict(batch))
    loss.backward()
    q = policy.model.vlm_with_expert.lm_expert.layers[0].self_attn.q_proj.weight
    weighted = q.grad.clone()
    policy.zero_grad(set_to_none=True)
    policy.config.afp_mode = "pcgrad"
    torch.manual_seed(4)
    policy.forward(dict(batch))[0].backward()
    assert not torch.allclose(q.grad, weighted, rtol=1e-3)


def test_pi05_afp_surrogate_gradient_is_afp_backwards_pcgrad() -> None:
    import lerobot_policy_afp  # noqa: F401
    from lerobot.policies.factory import make_policy, make_policy_config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from afp_adapters.pi05.adapter import PI05Adapter
    from afp_adapters.pi05.tiny import tiny_pi05, tiny_pi05_overrides

    cfg = make_policy_config("pi05_afp", afp_lam=LAM, **tiny_pi05_overrides())
    with tiny_pi05():
        torch.manual_seed(0)
        policy = make_policy(cfg, ds_meta=toy_meta())
        batch = _toy_batch(cfg, (2, 7, 12))
    info = _surrogate_vs_afp_backward(policy, PI05Policy, PI05Adapter(), batch)
    assert {"afp_cosine", "afp_projected", "afp_c_act", "afp_g_act_norm", "afp_g_afp_norm"} <= set(info)


def test_plugin_refuses_an_unknown_afp_mode() -> None:
    import lerobot_policy_afp  # noqa: F401
    from lerobot.policies.factory import make_policy_config

    from afp.errors import UserError
    from afp_adapters.smolvla.tiny import tiny_smolvla_overrides

    with pytest.raises(UserError, match="afp_mode must be one of pcgrad, weighted, off"):
        make_policy_config("smolvla_afp", afp_mode="projected", **tiny_smolvla_overrides())


def _pin_noise_per_frame(monkeypatch: pytest.MonkeyPatch) -> list[list[int]]:
    """SmolVLA's flow-matching noise and time, drawn per dataset frame index (its forward takes both as
    arguments) instead of from the global generator, so two runs whose batches hold the same frames in a
    different order use the same noise for each frame. Returns the frame indices each forward saw."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    seen: list[list[int]] = []
    stock = SmolVLAPolicy.forward

    def forward(self: Any, batch: dict[str, Any], noise: Any = None, time: Any = None, **kwargs: Any) -> Any:
        idx = [int(i) for i in batch["index"]]
        seen.append(idx)
        gens = [torch.Generator().manual_seed(10_000 + i) for i in idx]
        shape = (self.config.chunk_size, self.config.max_action_dim)
        device = batch["action"].device
        noise = torch.stack([torch.randn(shape, generator=g) for g in gens]).to(device)
        time = torch.stack([torch.rand((), generator=g) * 0.999 + 0.001 for g in gens]).to(device)
        return stock(self, batch, noise, time, **kwargs)

    monkeypatch.setattr(SmolVLAPolicy, "forward", forward)
    return seen


def test_lerobot_train_pcgrad_step_equals_afp_finetune_step(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capfd: pytest.CaptureFixture[str]) -> None:
    """``lerobot-train --policy.type=smolvla_afp --policy.afp_mode=pcgrad``, one step, vs ``afp finetune``, one step.

    Same init (both load one saved tiny SmolVLA: ``smolvla_afp`` config for lerobot-train, plain ``smolvla`` for
    afp), same batch (episode 0's 8 frames, the whole dataset, so each run's first batch holds all of them,
    in its own order; noise pinned per frame), same optimiser (SGD, lr 0.05, no momentum or decay, clip 10,
    constant lr). SGD because its update is linear in the gradient: Adam's first step is lr * sign(g), which
    float noise in near-zero entries flips. The update is PCGrad's: the logged projection is on, and the
    weighted update would differ from it by far more than the tolerance.
    """
    from lerobot.scripts.lerobot_train import main as lerobot_train_main
    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from afp.cli.main import app
    from afp_adapters.smolvla.adapter import SmolVLAAdapter

    lr, clip = 0.05, 10.0
    adapter = SmolVLAAdapter()
    torch.manual_seed(1)  # an init whose gradients conflict on this batch (measured: cosine -0.035)
    init = tmp_path / "init"
    adapter.save_policy(adapter.build_policy(toy_meta(), {"tiny": True}), str(init))
    init_afp = tmp_path / "init_afp"
    shutil.copytree(init, init_afp)
    config = json.loads((init_afp / "config.json").read_text())
    (init_afp / "config.json").write_text(json.dumps({**config, "type": "smolvla_afp"}))
    seen = _pin_noise_per_frame(monkeypatch)

    monkeypatch.setattr(sys, "argv", [
        "lerobot-train", f"--policy.path={init_afp}", f"--policy.afp_lam={LAM}", "--policy.afp_mode=pcgrad",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/toy",
        f"--dataset.root={toy_dataset()}", "--dataset.episodes=[0]", "--batch_size=8", "--steps=1",
        "--num_workers=0", "--log_freq=1", "--save_checkpoint=true", "--save_freq=1",
        "--use_policy_training_preset=false", "--optimizer.type=sgd", f"--optimizer.lr={lr}",
        f"--optimizer.grad_clip_norm={clip}", "--scheduler.type=cosine_decay_with_warmup",
        "--scheduler.num_warmup_steps=0", "--scheduler.num_decay_steps=10", f"--scheduler.peak_lr={lr}",
        f"--scheduler.decay_lr={lr}", "--wandb.enable=false", f"--output_dir={tmp_path / 'lerobot'}"])
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        lerobot_train_main()  # what the lerobot-train console script runs
    finally:
        root.handlers[:], root.level = handlers, level
    log = capfd.readouterr()
    logged = dict(re.findall(r" (afp_\w+|loss):([-\d.]+)", log.out + log.err))
    assert logged.get("afp_projected") == "1.000", (log.out + log.err)[-3000:]

    result = CliRunner().invoke(app, [
        "finetune", "--adapter", "smolvla", "--dataset", str(toy_dataset()), "--masks", "feature",
        "--output-dir", str(tmp_path / "afp"), "--pretrained", str(init), "--steps", "1", "--batch-size", "8",
        "--seed", "0", "--no-progress", "--set", "episodes=[0]", "--set", f"afp.lam={LAM}", "--set", "afp.mode=pcgrad",
        "--set", "optim.name=sgd", "--set", f"optim.lr={lr}", "--set", "optim.momentum=0",
        "--set", "optim.weight_decay=0", "--set", f"optim.grad_clip={clip}", "--set", "log_every=1"],
        catch_exceptions=False)
    assert result.exit_code == 0, result.output[-3000:]
    row = json.loads((tmp_path / "afp" / "log.jsonl").read_text().splitlines()[0])
    assert row["projections_total"] == 1

    assert len(seen) == 2 and sorted(seen[0]) == sorted(seen[1]) == list(range(8))  # same frames, own orders
    w0 = load_file(init / "model.safetensors")
    (ckpt,) = glob.glob(str(tmp_path / "lerobot" / "checkpoints" / "[0-9]*" / "pretrained_model" / "model.safetensors"))
    w_lerobot, w_afp = load_file(ckpt), load_file(tmp_path / "afp" / "policy" / "model.safetensors")
    assert w_lerobot.keys() == w_afp.keys() == w0.keys()
    moved = [k for k in w0 if not torch.equal(w0[k], w_afp[k])]
    assert moved and moved == [k for k in w0 if not torch.equal(w0[k], w_lerobot[k])]
    d_lerobot = torch.cat([(w_lerobot[k] - w0[k]).flatten() for k in moved])
    d_afp = torch.cat([(w_afp[k] - w0[k]).flatten() for k in moved])
    rel = float((d_lerobot - d_afp).norm() / d_afp.norm())
    # The weighted update differs from PCGrad's by (c_act - 1) g_act: relative to the update, this gap.
    c_act = 1 - LAM * row["cosine"] * row["g_afp_norm"] / row["g_act_norm"]
    gap = (c_act - 1) * row["g_act_norm"] / row["grad_norm"]
    print(f"lerobot-train vs afp finetune, one PCGrad step: relative update difference {rel:.2e} "
          f"(weighted-vs-PCGrad gap {gap:.2e}, c_act {c_act:.4f})")
    assert abs(float(logged["afp_c_act"]) - c_act) < 2e-3
    assert gap > 0.01 and rel < 1e-3  # float tolerance (batch order only), 10x below the gap
