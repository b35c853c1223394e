"""``pi05_afp`` (the installed integrations/lerobot-train package) through LeRobot's own factory: masks stay out
of the inputs, forward adds ``afp_lam * L_AFP``."""

from __future__ import annotations

import pytest
import torch
from vla_fixtures import masks_of, one_thread, toy_dataset, toy_meta  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_pi05_afp_forward_is_action_loss_plus_weighted_afp_loss() -> None:
    import lerobot_policy_afp  # noqa: F401 - the installed package; registers smolvla_afp / pi05_afp, as lerobot's plugin import does
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from torch.utils.data import default_collate

    from afp.grounding import afp_loss, pool_mask_to_grid
    from afp_adapters.pi05.adapter import PI05Adapter
    from afp_adapters.pi05.tiny import tiny_pi05, tiny_pi05_overrides

    meta = toy_meta()
    cfg = make_policy_config("pi05_afp", afp_lam=2.0, **tiny_pi05_overrides())
    with tiny_pi05():
        torch.manual_seed(0)
        policy = make_policy(cfg, ds_meta=meta)
        pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    assert type(policy).__name__ == "PI05AFPPolicy"
    assert not any("afp_mask" in k for k in cfg.input_features)
    ds = LeRobotDataset("local/toy", root=toy_dataset(), delta_timestamps=resolve_delta_timestamps(cfg, meta),
                        video_backend="pyav")
    batch = pre(default_collate([ds[i] for i in (2, 7, 12)]))
    policy.train()
    torch.manual_seed(9)
    loss, info = policy.forward(dict(batch))
    adapter = PI05Adapter()
    plain = {k: v for k, v in batch.items() if "afp_mask" not in k}
    torch.manual_seed(9)
    with adapter.attention_capture(policy, plain) as rec:
        act, _ = PI05Policy.forward(policy, plain)
    w = pool_mask_to_grid(masks_of(batch, adapter.camera_keys(policy)), rec.grid)
    want = act + 2.0 * afp_loss(rec.attention, w).loss
    assert torch.allclose(loss, want, atol=1e-6) and info["afp_samples_used"] == 3
    loss.backward()
    assert policy.model.paligemma_with_expert.gemma_expert.model.layers[0].self_attn.q_proj.weight.grad is not None
    with pytest.raises(ValueError, match="needs relevance masks"):
        policy.forward(plain)
