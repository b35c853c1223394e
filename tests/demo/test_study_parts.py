"""The study's building blocks: derived mask stores, attention sinks and the sink-aware loss hook."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from afp.config import FinetuneConfig
from afp.constants import MASK_STORE_DIRNAME
from afp.grounding import afp_loss, pool_mask_to_grid
from afp.mask_store import MaskStore
from afp.protocol import AdapterOutput, TokenGrid, ViewGrid
from afp.study import StudyError
from afp.study.config import MaskVariants, StudyConfig, study_config
from afp.study.masks import derangement, derive_store, morph, resample_frames
from afp.study.sinks import sink_tokens
from afp.trainer import TrainingError, _grounding_loss


def _square(size: int = 24, lo: int = 8, hi: int = 16) -> torch.Tensor:
    m = torch.zeros(1, size, size)
    m[:, lo:hi, lo:hi] = 1.0
    return m


def test_erosion_shrinks_and_dilation_grows_the_mask():
    m = _square()
    er, di = morph(m, "erode", 2), morph(m, "dilate", 2)
    assert er.sum() < m.sum() < di.sum()
    assert (er <= m).all() and (di >= m).all() and er[0, 12, 12] == 1 and di[0, 6, 12] == 1


def test_derangement_moves_every_episode_and_is_seeded():
    for n in (2, 3, 7):
        p = derangement(n, np.random.default_rng(0))
        assert sorted(p) == list(range(n)) and all(i != j for i, j in enumerate(p))
    assert derangement(7, np.random.default_rng(1)) == derangement(7, np.random.default_rng(1))
    with pytest.raises(StudyError, match="train_episodes"):
        derangement(1, np.random.default_rng(0))


def test_resample_frames_keeps_relative_time():
    m = torch.arange(5.0)[:, None, None].expand(5, 2, 2)
    out = resample_frames(m, 3)
    assert out.shape == (3, 2, 2) and out[:, 0, 0].tolist() == [0.0, 2.0, 4.0]


def test_derived_stores_shuffle_across_episodes_and_weight_parts(tmp_path):
    from afp.sim.tasks import PARTS_DIRNAME

    root = tmp_path / "ds"
    gt = MaskStore(root / MASK_STORE_DIRNAME, create=True)
    objects = MaskStore(root / PARTS_DIRNAME / "objects", create=True)
    robot = MaskStore(root / PARTS_DIRNAME / "robot", create=True)
    for ep in range(3):
        o = _square(lo=2 + 4 * ep, hi=6 + 4 * ep).expand(4, -1, -1).clone()
        r = torch.zeros(4, 24, 24)
        r[:, 20:, :] = 1.0
        gt.write_episode(ep, {"cam": torch.maximum(o, r)})
        objects.write_episode(ep, {"cam": o})
        robot.write_episode(ep, {"cam": r})
    gt.set_meta(episode_seeds=[10, 11, 12])
    recipe = derive_store(root, "shuffled", tmp_path / "shuffled", MaskVariants())
    sh = MaskStore(tmp_path / "shuffled")
    for ep in range(3):
        src = recipe["episode_from"][str(ep)]
        assert src != ep and torch.equal(sh.read_episode(ep)["cam"], gt.read_episode(src)["cam"])
    derive_store(root, "object_weighted", tmp_path / "ow", MaskVariants(object_weight=1.0, robot_weight=0.25))
    ow = MaskStore(tmp_path / "ow").read_episode(1)["cam"]
    assert ow.max() == 1.0 and ow[0, 22, 0] == pytest.approx(0.25) and ow[0, 0, 0] == 0
    derive_store(root, "noisy", tmp_path / "n", MaskVariants())
    a = MaskStore(tmp_path / "n").read_episode(0)["cam"]
    assert 0 <= a.min() and a.max() <= 1 and not torch.equal(a, gt.read_episode(0)["cam"])
    with pytest.raises(StudyError, match="part masks"):
        (root / PARTS_DIRNAME / "robot" / "index.json").unlink()
        derive_store(root, "object_weighted", tmp_path / "ow2", MaskVariants())


def test_sink_tokens_are_the_ones_far_above_uniform():
    att = torch.tensor([0.05, 0.05, 0.6, 0.05, 0.05, 0.2])
    assert sink_tokens(att, 2.0) == [2]  # 0.6 > 2/6; 0.2 is not
    assert sink_tokens(torch.full((9,), 0.1), 2.0) == []


def _out(att: torch.Tensor) -> AdapterOutput:
    grid = TokenGrid((ViewGrid("observation.images.cam", 0, 2, 2),))
    return AdapterOutput(action_loss=torch.tensor(0.0), attention=att, grid=grid)


def test_sink_aware_loss_leaves_the_tokens_out_of_both_distributions():
    att = torch.tensor([[0.7, 0.1, 0.1, 0.1]])
    mask = torch.zeros(1, 1, 4, 4)
    mask[..., 2:, :] = 1.0  # bottom two tokens relevant
    base = {"adapter": "act", "dataset": "x", "afp": {"lam": 1.0, "mode": "pcgrad"}}
    out = _out(att)
    plain = _grounding_loss(FinetuneConfig(**base), out, {"observation.images.cam": mask[:, 0]})
    base["afp"]["exclude_tokens"] = [0]
    sink = _grounding_loss(FinetuneConfig(**base), out, {"observation.images.cam": mask[:, 0]})
    w = pool_mask_to_grid({"observation.images.cam": mask[:, 0]}, out.grid)
    keep = torch.tensor([0.0, 1.0, 1.0, 1.0])
    assert sink.item() == pytest.approx(afp_loss(att * keep, w * keep).item())
    assert sink.item() < plain.item()  # the parked 0.7 no longer counts against the target
    base["afp"]["exclude_tokens"] = [4]
    with pytest.raises(TrainingError, match="exclude_tokens"):
        _grounding_loss(FinetuneConfig(**base), out, {"observation.images.cam": mask[:, 0]})


def test_study_config_checks_its_arms():
    cfg = study_config(quick=True)
    assert [a.name for a in cfg.arms] == ["direct", "afp_gt", "shuffled", "predicted"] and cfg.reference == "afp_gt"
    full = study_config()
    names = {a.name for a in full.arms}
    assert {"direct", "afp_gt", "predicted", "weighted", "detached", "eroded", "dilated", "noisy", "shuffled", "object_weighted",
            "sink_aware", "lam_1", "lam_30"} <= names
    assert full.eval.curve_arms == ["direct", "afp_gt"] and full.eval.curve_episodes == 10
    with pytest.raises(ValueError, match="curve_arms names arms that are not in the study"):
        study_config(quick=True, overrides={"eval": {"curve_arms": ["nope"]}})
    with pytest.raises(ValueError, match="repeat"):
        StudyConfig.model_validate({"arms": [{"name": "a"}, {"name": "a"}], "reference": "a"})
    with pytest.raises(ValueError, match="direct"):
        StudyConfig.model_validate({"arms": [{"name": "s", "sink_aware": True}], "reference": "s"})


def test_paste_patches_zero_the_mask_only_under_the_patches():
    from afp.study.paste import paste_patches

    img = np.zeros((32, 32, 3), np.float32)
    mask = np.ones((32, 32), np.float32)
    out, m = paste_patches(img, mask, np.random.default_rng(0))
    changed = np.abs(out - img).sum(-1) > 0
    # textures are >= 0.05 everywhere, so on a black image "changed" is exactly where a patch landed
    assert changed.any() and np.array_equal(m < 1, changed) and (m[changed] == 0).all()
    assert (img == 0).all() and (mask == 1).all()  # inputs untouched


def test_paste_dataset_copies_the_set_with_pasted_frames(toy_dataset, tmp_path):
    from afp.masker.sources import open_lerobot
    from afp.study.paste import paste_dataset

    rep = paste_dataset(toy_dataset, tmp_path / "pasted", prob=0.5, seed=0)
    assert rep["frames"] == 48 and 10 < rep["pasted_frames"] < 38
    src, new = open_lerobot(toy_dataset), open_lerobot(tmp_path / "pasted")
    assert len(new) == len(src) and torch.equal(new[5]["action"], src[5]["action"])
    gt, pm = MaskStore(toy_dataset / MASK_STORE_DIRNAME), MaskStore(tmp_path / "pasted" / MASK_STORE_DIRNAME)
    cam = sorted(gt.cameras)[0]
    a, b = gt.read_episode(0)[cam], pm.read_episode(0)[cam]
    assert a.shape == b.shape and (b <= a + 1e-3).all() and (b < a - 0.5).any()


def test_blank_attention_reads_a_real_policy_on_flat_frames(toy_dataset):
    from afp.data import load_metadata
    from afp.plugins import get_adapter
    from afp.study.sinks import blank_attention

    adapter = get_adapter("act")
    policy = adapter.build_policy(load_metadata(str(toy_dataset)), {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64,
                                                                     "n_encoder_layers": 1, "chunk_size": 4, "n_action_steps": 4})
    att = blank_attention(adapter, policy, str(toy_dataset), frames=4)
    assert att.shape == (8,) and torch.isfinite(att).all() and (att >= 0).all()  # two cameras, 2x2 tokens each at 64 px
    assert 0 < float(att.sum()) <= 1 + 1e-5
    assert sink_tokens(att, 1.0 + 1e-6) != [] or torch.allclose(att, att.mean().expand_as(att))


def test_mask_quality_takes_episodes_as_the_interval_unit(tmp_path: Path) -> None:
    """A long episode must not outweigh a short one, and the interval must not treat frames as independent."""
    from afp.demo.pipeline import mask_quality

    truth, pred = MaskStore(tmp_path / "gt", create=True), MaskStore(tmp_path / "pred", create=True)
    ones = torch.ones(8, 4, 4)
    truth.write_episode(0, {"cam": ones})  # 8 frames, predicted exactly: MAE 0
    pred.write_episode(0, {"cam": ones})
    truth.write_episode(1, {"cam": ones[:2]})  # 2 frames, predicted as zeros: MAE 1
    pred.write_episode(1, {"cam": torch.zeros(2, 4, 4)})
    truth.close()
    pred.close()
    q = mask_quality(tmp_path / "pred", tmp_path / "gt")
    assert q["episodes"] == q["mae"]["n"] == 2 and q["frames"] == 10
    assert q["mae"]["mean"] == pytest.approx(0.5)  # the mean of episode means, not 2/10 over frames
    assert q["mae"]["lo"] < 0.5 < q["mae"]["hi"]


def test_success_curve_ends_with_the_final_policys_first_rollouts():
    from afp.study.pipeline import success_curve

    early = {"id": [{"step": 200, "successes": 1, "episodes": 4}, {"step": 400, "successes": 3, "episodes": 4}]}
    final = {"id": {"rollouts": [{"episode": i, "success": ok} for i, ok in enumerate([True, True, False, True, True, True])]}}
    rows = success_curve(early, final, 600, episodes=4)["id"]
    assert [(r["step"], r["successes"], r["episodes"]) for r in rows] == [(200, 1, 4), (400, 3, 4), (600, 3, 4)]
    assert rows[-1]["success_rate"] == 0.75 and rows[0]["wilson95"][0] < 0.25 < rows[0]["wilson95"][1]
    own = {"id": [*early["id"], {"step": 600, "successes": 0, "episodes": 4}]}  # the last step rolled out for the curve
    assert [r["successes"] for r in success_curve(own, final, 600, episodes=4)["id"]] == [1, 3, 0]
