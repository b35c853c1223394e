"""`afp sim collect` writes a LeRobot v3 dataset + mask store; `afp sim eval` rolls out a saved LeRobot policy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from afp.cli.sim import app
from afp.mask_store import MaskStore
from afp.sim.collect import CollectConfig, CollectError, attempt_seed, collect
from afp.sim.episode import make_env, replay_frames, run_expert
from afp.sim.tasks import get_task

CAMS = ("agentview", "robot0_eye_in_hand")
SIZE = 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("sim") / "lift_ood"
    config = CollectConfig("lift", 1, "ood", CAMS, SIZE, seed=4)
    # Pre-fill the resume cache with seed 4, as an interrupted run would have left it.
    cache = out.with_name(out.name + ".partial")
    cache.mkdir(parents=True)
    (cache / "config.json").write_text(json.dumps(config.cache_key(), indent=2))
    assert attempt_seed(str(cache), config, 4) == (4, True, False)
    report = collect(config, out)
    return out, report


def test_collect_report_and_resume(dataset):
    out, report = dataset
    assert report.episodes == 1 and report.kept_seeds == [4] and report.failures == 0
    assert report.reused_from_cache == 1  # the cached seed was not simulated again
    assert not out.with_name(out.name + ".partial").exists()
    saved = json.loads((out / "afp_sim.json").read_text())
    assert saved["kept_seeds"] == [4] and saved["instruction"] == get_task("lift").instruction


def test_dataset_loads_in_lerobot_with_the_right_features(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, report = dataset
    ds = LeRobotDataset("afp-sim/lift_ood", root=out, video_backend="pyav")
    assert ds.meta.total_episodes == 1 and len(ds) == report.frames
    for cam in CAMS:
        f = ds.meta.features[f"observation.images.{cam}"]
        assert f["dtype"] == "image" and tuple(f["shape"]) == (SIZE, SIZE, 3)
    assert tuple(ds.meta.features["observation.state"]["shape"]) == (9,)
    assert tuple(ds.meta.features["action"]["shape"]) == (7,)
    item = ds[3]
    assert item["observation.images.agentview"].shape == (3, SIZE, SIZE)
    assert item["task"] == get_task("lift").instruction
    assert torch.all(item["action"].abs() <= 1.0)


def test_mask_store_matches_frames(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, report = dataset
    store = MaskStore(out / "afp_masks")
    assert store.episodes() == [0]
    assert store.cameras == {c: [SIZE, SIZE] for c in CAMS}
    masks = store.read_episode(0)
    assert all(m.shape == (report.frames, SIZE, SIZE) for m in masks.values())
    # Re-simulate the kept seed: frames and masks must be the ones stored, frame for frame.
    task = get_task("lift")
    env = make_env(task)
    rec = run_expert(env, task, 4, "ood")
    assert rec.success and len(rec.actions) == report.frames
    pick = [0, report.frames // 2, report.frames - 1]
    rec.sim_states = rec.sim_states[pick]
    rgb, gt = replay_frames(env, rec, CAMS, SIZE)
    env.close()
    ds = LeRobotDataset("afp-sim/lift_ood", root=out, video_backend="pyav")
    for j, t in enumerate(pick):
        for cam in CAMS:
            stored = (ds[t][f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            np.testing.assert_array_equal(stored, rgb[cam][j])
            np.testing.assert_allclose(masks[cam][t].numpy(), gt[cam][j], atol=1e-3)  # float16 storage
    assert masks["agentview"].max() == 1.0 and masks["agentview"].min() == 0.0


def test_collect_rejects_bad_requests(tmp_path, dataset):
    out, _ = dataset
    with pytest.raises(CollectError, match="already exists"):
        collect(CollectConfig("lift", 1, "ood", CAMS, SIZE, seed=4), out)
    with pytest.raises(CollectError, match="unknown camera"):
        collect(CollectConfig("lift", 1, "id", ("nocam",), SIZE), tmp_path / "x")
    r = CliRunner().invoke(app, ["collect", "--task", "lift", "--setting", "mars", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "setting" in r.output


@pytest.fixture(scope="module")
def tiny_act(dataset, tmp_path_factory) -> Path:
    """A randomly initialised (no pretrained weights) small ACT built on the collected dataset's features."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    out, _ = dataset
    ds = LeRobotDataset("afp-sim/lift_ood", root=out, video_backend="pyav")
    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for c in CAMS}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    cfg = ACTConfig(
        input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        chunk_size=4, n_action_steps=4, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu",
    )  # fmt: skip
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    path = tmp_path_factory.mktemp("policy") / "act"
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


def test_eval_runs_a_saved_lerobot_policy(tiny_act, tmp_path):
    out = tmp_path / "eval"
    args = ["eval", "--policy", str(tiny_act), "--task", "lift", "--setting", "ood", "--episodes", "2", "--seed", "7", "--horizon", "6", "--out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "Wilson 95%" in r.output
    res = json.loads((out / "results.json").read_text())
    assert res["episodes"] == 2 and [x["seed"] for x in res["rollouts"]] == [7, 8]
    k = res["successes"]
    assert res["success_rate"] == k / 2 and 0.0 <= res["wilson95"][0] <= k / 2 <= res["wilson95"][1] <= 1.0
    assert res["cameras"] == list(CAMS) and res["image_size"] == [SIZE, SIZE]
    for x in res["rollouts"]:
        assert (out / x["strip"]).exists() and 3 <= len(x["distractors"]) <= 5
    # the scenes are the seeds' scenes: the same distractors any other policy would face
    env = make_env(get_task("lift"))
    env.afp_reset(7, "ood")
    assert res["rollouts"][0]["distractors"] == env.afp_distractor_classes
    env.close()


def test_eval_names_bad_inputs(tmp_path):
    r = CliRunner().invoke(app, ["eval", "--policy", str(tmp_path), "--task", "lift"])
    assert r.exit_code == 2 and "not a saved LeRobot policy" in r.output
    r = CliRunner().invoke(app, ["eval", "--policy", str(tmp_path), "--task", "lift", "--adapter", "nope"])
    assert r.exit_code == 2 and "unknown adapter 'nope'" in r.output and "adapters with LeRobot checkpoints" in r.output
    r = CliRunner().invoke(app, ["eval", "--policy", str(tmp_path), "--task", "juggle"])
    assert r.exit_code == 2 and "unknown task" in r.output


def test_afp_finetune_trains_on_collected_data_and_eval_runs_the_result(dataset, tmp_path):
    """The benchmark loop end to end: sim demos + GT masks -> `afp finetune` (AFP loss on) -> `afp sim eval`."""
    from afp.config import load_config
    from afp.trainer import finetune

    out, _ = dataset
    sets = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4", "afp.lam=1", "log_every=1", "save_every=2"]  # fmt: skip
    cfg = load_config(options={"adapter": "act", "dataset": str(out), "masks": str(out / "afp_masks"), "output_dir": str(tmp_path / "run"),
                               "steps": 2, "batch_size": 2}, sets=sets)  # fmt: skip
    res = finetune(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert rows and all(r["empty_mask_samples"] == 0 and np.isfinite(r["afp_loss"]) for r in rows)
    r = CliRunner().invoke(app, ["eval", "--policy", str(res.policy_dir), "--task", "lift", "--episodes", "1", "--horizon", "4", "--out", str(tmp_path / "eval")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["episodes"] == 1


def test_diagnose_reads_frames_straight_from_the_simulator(tiny_act, tmp_path):
    """`afp diagnose --data id=sim:lift:1:64 --data ood=sim:lift:1:64`: collected once, same layouts, reused."""
    from afp.cli.main import app as afp_app

    out = tmp_path / "diag"
    args = ["diagnose", "--adapter", "act", "--policy", f"p={tiny_act}", "--data", "id=sim:lift:1:64:4",
            "--data", "ood=sim:lift:1:64:4", "--out", str(out), "--frames", "6"]
    r = CliRunner().invoke(afp_app, args)
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["results"]["p"]) == {"id", "ood"} and rep["results"]["p"]["ood"]["soft_iou"]["n"] == 6
    ood = json.loads((out / "sim_data" / "ood" / "afp_sim.json").read_text())
    idd = json.loads((out / "sim_data" / "id" / "afp_sim.json").read_text())
    assert ood["kept_seeds"] == idd["kept_seeds"] == [4] and ood["setting"] == "ood"
    r = CliRunner().invoke(afp_app, args)
    assert r.exit_code == 0 and "collecting" in r.output  # announced, but the stamp means nothing is re-simulated
    assert json.loads((out / "sim_data" / "ood" / "afp_sim.json").read_text()) == ood


def test_sim_sources_are_checked():
    from afp.diagnose.sim_source import SimSource, parse_sim_spec

    assert parse_sim_spec("ood", "sim:lift_cue") == SimSource("lift_cue", "ood")
    assert parse_sim_spec("id", "sim:lift:2:64:9") == SimSource("lift", "id", 2, 64, 9)
    for label, spec, msg in (("ood", "sim:", "name a task"), ("train", "sim:lift", "a scene setting as its label"),
                             ("id", "sim:lift:two", "integers"), ("id", "sim:lift:1:2:3:4", "expected")):
        with pytest.raises(ValueError, match=msg):
            parse_sim_spec(label, spec)
