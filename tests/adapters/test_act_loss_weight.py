"""ACT reports ``info["loss_weight"]``: the non-padded action entries its L1 loss divides by.

With it, losses of a split batch weighted by their parts' ``loss_weight`` add up to the whole batch's loss
exactly, also when chunks near an episode's end are padded (what makes multi-process ACT exact); weights
by samples do not.
"""

from __future__ import annotations

from torch.utils.data import default_collate


def test_act_loss_weight_makes_split_batches_add_up(act_setup):
    adapter, policy, _, root = act_setup
    from afp.data import MaskedLeRobotDataset, load_metadata

    ds = MaskedLeRobotDataset(str(root), cameras=adapter.camera_keys(policy),
                              delta_timestamps=adapter.delta_timestamps(policy, load_metadata(str(root))))
    idx = [0, 6, 7, 2]  # episodes of 8 frames, chunk 4: frames 6 and 7 have padded chunks
    parts = [idx[:2], idx[2:]]

    def loss_of(ids: list[int]) -> tuple[float, dict]:
        batch = adapter.preprocess(policy, default_collate([ds[i] for i in ids]))
        out = adapter.forward(policy, batch, capture=False)
        return float(out.action_loss.detach()), out.info

    policy.eval()  # no dropout: the three passes see the same network
    try:
        whole, info = loss_of(idx)
        (la, ia), (lb, ib) = loss_of(parts[0]), loss_of(parts[1])
    finally:
        policy.train()
    action_dim = policy.config.action_feature.shape[0]
    # frames 0 and 2: 4 valid steps each; 6: 2; 7: 1 (of chunk 4)
    assert ia["loss_weight"] == (4 + 2) * action_dim and ib["loss_weight"] == (1 + 4) * action_dim
    assert info["loss_weight"] == ia["loss_weight"] + ib["loss_weight"]
    by_weight = (la * ia["loss_weight"] + lb * ib["loss_weight"]) / info["loss_weight"]
    by_samples = (la + lb) / 2
    print(f"whole {whole:.7f}, weighted by loss_weight {by_weight:.7f}, by samples {by_samples:.7f}")
    assert abs(by_weight - whole) < 1e-6
    assert abs(by_samples - whole) > 1e-4  # the padding matters here: sample weights would be wrong


def test_act_reports_no_loss_weight_under_vae(act_setup):
    """With use_vae the loss also holds a KL mean over samples: no single count is exact, none is reported."""
    adapter, policy, raw, _ = act_setup
    batch = adapter.preprocess(policy, raw)
    policy.config.use_vae = True
    try:
        assert adapter.loss_weight(policy, batch) is None
    finally:
        policy.config.use_vae = False
    assert adapter.loss_weight(policy, batch) == float((~batch["action_is_pad"]).sum() * batch["action"].shape[-1])
