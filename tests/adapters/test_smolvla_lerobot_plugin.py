"""The ``lerobot_policy_afp`` plugin (integrations/lerobot-train, installed with ``pip install -e``): LeRobot
discovers ``smolvla_afp`` by its own convention and the policy's training forward returns a loss of value
``L_act + afp_lam * L_AFP`` with the adapter's a-bar (its PCGrad gradient: test_lerobot_train_pcgrad.py)."""

from __future__ import annotations

import importlib.metadata
import sys
from pathlib import Path

import pytest
import torch
from vla_fixtures import ONE_THREAD_ENV, masks_of, one_thread, toy_dataset, toy_meta  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_lerobot_discovers_smolvla_afp_and_its_forward_adds_the_weighted_afp_loss(tmp_path: Path) -> None:
    import lerobot_policy_afp
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins
    from torch.utils.data import default_collate

    from afp.grounding import afp_loss, pool_mask_to_grid
    from afp_adapters.smolvla.adapter import SmolVLAAdapter
    from afp_adapters.smolvla.tiny import tiny_smolvla_overrides

    dist = importlib.metadata.distribution("lerobot_policy_afp")  # installed, as a user installs it
    assert dist.metadata["Name"].startswith("lerobot_policy_")  # the prefix LeRobot's discovery looks for
    here = Path(__file__).resolve().parents[2] / "integrations" / "lerobot-train" / "src"
    assert Path(lerobot_policy_afp.__file__).resolve().is_relative_to(here), (
        f"lerobot_policy_afp is installed from {lerobot_policy_afp.__file__}, not this tree: "
        "pip install --no-deps -e integrations/lerobot-train")
    register_third_party_plugins()  # what lerobot-train runs first
    assert "smolvla_afp" in PreTrainedConfig.get_known_choices() and "pi05_afp" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("smolvla_afp").__name__ == "SmolVLAAFPPolicy"

    meta = toy_meta()
    cfg = make_policy_config("smolvla_afp", afp_lam=0.5, **tiny_smolvla_overrides())
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)  # lerobot-train's own construction path
    assert not any("afp_mask" in k for k in cfg.input_features)  # masks are supervision, not inputs
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/toy", root=toy_dataset(), delta_timestamps=resolve_delta_timestamps(cfg, meta),
                        video_backend="pyav")
    batch = pre(default_collate([ds[i] for i in (1, 6, 11)]))
    assert batch["observation.afp_mask.top"].shape[-2:] == (48, 48)  # masks pass the processors untouched
    policy.train()
    torch.manual_seed(4)
    loss, info = policy.forward(dict(batch))
    # The same step through the afp adapter: action loss and a-bar, then the weighted sum.
    adapter = SmolVLAAdapter()
    torch.manual_seed(4)
    out = _adapter_step(adapter, policy, batch)
    w = pool_mask_to_grid({c: m[:, -1] for c, m in masks_of(batch, adapter.camera_keys(policy)).items()}, out.grid)
    want = out.action_loss + 0.5 * afp_loss(out.attention, w).loss
    assert info["afp_samples_used"] == 3
    assert torch.allclose(loss, want, atol=1e-6)
    assert abs(info["action_loss"] - float(out.action_loss.detach())) < 1e-6
    loss.backward()
    q = policy.model.vlm_with_expert.lm_expert.layers[0].self_attn.q_proj.weight
    assert q.grad is not None and float(q.grad.abs().sum()) > 0
    policy.eval()
    with torch.no_grad():
        eval_loss, eval_info = policy.forward(dict(batch))
    assert "afp_loss" not in eval_info  # AFP is a training-only term


def _plain(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if "afp_mask" not in k}


def _adapter_step(adapter, policy, batch):
    """SmolVLAAdapter.forward on the plugin policy, but through SmolVLA's own forward (no AFP term)."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from afp.protocol import AdapterOutput

    plain = _plain(batch)
    with adapter.attention_capture(policy, plain) as rec:
        loss, _ = SmolVLAPolicy.forward(policy, plain)
    return AdapterOutput(action_loss=loss, attention=rec.attention, grid=rec.grid)


def test_lerobot_train_cli_trains_smolvla_afp_with_the_weighted_loss(tmp_path: Path) -> None:
    """The real ``lerobot-train`` entry point, two steps, finding the installed plugin by itself
    (``afp_mode=weighted``; PCGrad through the CLI: test_lerobot_train_pcgrad.py)."""
    import os
    import re
    import subprocess

    from afp_adapters.smolvla.tiny import tiny_smolvla_overrides

    o = tiny_smolvla_overrides()
    policy = {
        "type": "smolvla_afp", "vlm_model_name": o["vlm_model_name"], "load_vlm_weights": "false",
        "num_vlm_layers": o["num_vlm_layers"], "resize_imgs_with_padding": "[64,64]", "chunk_size": 4,
        "n_action_steps": 4, "max_state_dim": 8, "max_action_dim": 8, "tokenizer_max_length": 16,
        "device": "cpu", "push_to_hub": "false", "afp_lam": 0.5, "afp_mode": "weighted",
    }
    args = [str(Path(sys.executable).parent / "lerobot-train"), "--dataset.repo_id=local/toy",
            f"--dataset.root={toy_dataset()}", *[f"--policy.{k}={v}" for k, v in policy.items()],
            "--steps=2", "--batch_size=2", "--num_workers=0", "--log_freq=1", "--save_checkpoint=false",
            "--wandb.enable=false", f"--output_dir={tmp_path / 'out'}"]
    env = {**os.environ, **ONE_THREAD_ENV}
    proc = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    steps = re.findall(r"step:(\d+) .*? loss:([\d.]+) .*?action_loss:([\d.]+) afp_loss:([\d.]+)", log)
    assert [s[0] for s in steps] == ["1", "2"], log[-3000:]
    for _, loss, act, afp in steps:  # logged loss = action + 0.5 * afp (3 printed decimals)
        assert abs(float(loss) - (float(act) + 0.5 * float(afp))) < 2e-3
