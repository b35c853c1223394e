"""A pi0.5 saved by the adapter reloads with LeRobot's own ``from_pretrained`` and processors and acts the same.

Tiny pi0.5 sizes are fixed in lerobot's code, so the reload runs inside ``tiny_pi05`` (sizes read from the
file saved beside the checkpoint); model and processor loading are LeRobot's calls, not afp's.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from transformers.models.gemma import modeling_gemma
from vla_fixtures import one_thread, select_action_on_frame, toy_meta  # noqa: F401 (fixture)

from afp_adapters.pi05.adapter import PI05Adapter
from afp_adapters.pi05.tiny import SIZES_FILE, TinyPI05Spec, load_tiny_sizes, tiny_pi05

pytestmark = pytest.mark.usefixtures("one_thread")


def _act(policy: torch.nn.Module, pre, post) -> torch.Tensor:
    return select_action_on_frame(policy, pre, post, 4)


def test_saved_policy_reloads_with_lerobot_from_pretrained_and_acts_the_same(tmp_path: Path) -> None:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    adapter = PI05Adapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(toy_meta(), {"tiny": True})
    with torch.no_grad():
        policy.model.action_out_proj.bias.add_(0.25)
    out = tmp_path / "policy"
    adapter.save_policy(policy, str(out))
    assert (out / SIZES_FILE).exists() and load_tiny_sizes(out) == TinyPI05Spec()
    want = _act(policy, *adapter.io.processors(policy))
    original = modeling_gemma.eager_attention_forward
    with tiny_pi05(load_tiny_sizes(out)):
        cfg = PreTrainedConfig.from_pretrained(str(out))
        reloaded = PI05Policy.from_pretrained(str(out), config=cfg, strict=True)
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(out))
    assert modeling_gemma.eager_attention_forward is original
    for (n, a), (_, b) in zip(policy.state_dict().items(), reloaded.state_dict().items()):
        assert torch.equal(a, b), n
    got = _act(reloaded, pre, post)
    assert torch.allclose(got, want, atol=1e-6)
    # The afp adapter's own load path gives the same policy.
    again = adapter.load_policy(str(out))
    assert torch.equal(again.model.action_out_proj.bias, policy.model.action_out_proj.bias)


def test_load_refuses_a_silently_random_initialised_policy(tmp_path: Path) -> None:
    """LeRobot's pi0.5 from_pretrained swallows load errors and returns random weights; the adapter does not."""
    import json

    import pytest

    adapter = PI05Adapter()
    policy = adapter.build_policy(toy_meta(), {"tiny": True})
    out = tmp_path / "policy"
    adapter.save_policy(policy, str(out))
    sizes = json.loads((out / SIZES_FILE).read_text())
    sizes["vlm_mlp"] = 48  # the checkpoint's MLPs no longer fit the model LeRobot builds
    (out / SIZES_FILE).write_text(json.dumps(sizes))
    with pytest.raises(RuntimeError, match=r"mlp\.\w+_proj\.weight' has shape \(\d+, \d+\) in the checkpoint"):
        adapter.load_policy(str(out))
