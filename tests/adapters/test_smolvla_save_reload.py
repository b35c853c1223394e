"""A SmolVLA saved by the adapter reloads with LeRobot alone (afp not importable) and acts identically."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from vla_fixtures import ONE_THREAD_ENV, one_thread, select_action_on_frame, toy_dataset, toy_meta  # noqa: F401 (fixture)

from afp_adapters.smolvla.adapter import SmolVLAAdapter

RELOAD = textwrap.dedent(
    """
    import json, sys
    sys.modules["afp"] = None          # prove that inference needs no afp
    sys.modules["afp_adapters"] = None
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    path, data = sys.argv[1], sys.argv[2]
    cfg = PreTrainedConfig.from_pretrained(path)
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=path)
    frame = LeRobotDataset("local/toy", root=data, video_backend="pyav")[3]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.") and "afp_mask" not in k}
    obs["task"] = frame["task"]
    policy.eval()
    torch.manual_seed(0)
    action = post(policy.select_action(pre(obs)))
    print("ACTION=" + json.dumps(action.tolist()))
    """
)

pytestmark = pytest.mark.usefixtures("one_thread")


def _action_in_process(adapter: SmolVLAAdapter, policy: torch.nn.Module) -> list:
    return select_action_on_frame(policy, *adapter.io.processors(policy), 3).tolist()


def test_saved_policy_reloads_with_lerobot_alone_and_acts_the_same(tmp_path: Path) -> None:
    adapter = SmolVLAAdapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(toy_meta(), {"tiny": True})
    with torch.no_grad():  # move off the init so a silently re-initialised reload could not match
        policy.model.action_out_proj.bias.add_(0.25)
    out = tmp_path / "policy"
    adapter.save_policy(policy, str(out))
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        p.name for p in out.iterdir()
    }
    mask_keys = [k for k in json.loads((out / "config.json").read_text())["input_features"] if "afp_mask" in k]
    assert mask_keys == []  # mask features are not policy inputs
    want = _action_in_process(adapter, policy)
    proc = subprocess.run([sys.executable, "-c", RELOAD, str(out), str(toy_dataset())], capture_output=True,
                          text=True, timeout=300, env={**os.environ, **ONE_THREAD_ENV})
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(next(l for l in proc.stdout.splitlines() if l.startswith("ACTION="))[7:])
    assert torch.allclose(torch.tensor(got), torch.tensor(want), atol=1e-5), (got, want)
