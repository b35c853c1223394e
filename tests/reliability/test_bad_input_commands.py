"""The bad-input campaign, continued: `finetune`, `diagnose`, `sim eval`, `sim collect` and `demo` through the CLI.

Same checks as ``test_bad_input_cli.py``: exit code 2, one ``error:`` line naming the problem and the fix, no
traceback, the output tree unchanged. No case here steps the simulator: each refusal happens before it would.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from bad_input_helpers import (
    TINY_ACT,
    copy_dataset,
    one_error,
    one_error_unchanged,
    sets,
    tree,
    truncated_parquet_copy,
)
from torch_threads import _one_thread  # noqa: F401 (autouse fixture)

from afp.mask_store import MaskStore
from afp.masker.synthetic import write_lerobot


@pytest.fixture(scope="module")
def act_policy(tmp_path_factory, toy_dataset: Path) -> Path:
    """A tiny ACT policy fine-tuned for one step on the toy dataset (cameras top + wrist, 64 px)."""
    from afp.config import load_config
    from afp.trainer import finetune

    out = tmp_path_factory.mktemp("act") / "run"
    cfg = load_config(options={"adapter": "act", "dataset": str(toy_dataset), "output_dir": str(out), "steps": 1,
                               "batch_size": 2}, sets=TINY_ACT)
    res = finetune(cfg, progress=False)
    return Path(res.policy_dir)


@pytest.fixture(scope="module")
def damaged_parquet(tmp_path_factory, toy_dataset: Path) -> Path:
    return truncated_parquet_copy(toy_dataset, tmp_path_factory.mktemp("bad") / "ds")


@pytest.fixture(scope="module")
def other_store(tmp_path_factory) -> Path:
    """A mask store with the toy dataset's cameras and size but 5-frame episodes (the toy's have 12)."""
    store = MaskStore(tmp_path_factory.mktemp("other") / "afp_masks", create=True)
    for ep in range(4):
        store.write_episode(ep, {"top": torch.zeros(5, 64, 64), "wrist": torch.zeros(5, 64, 64)})
    return store.root


def _empty_or_absent(path: Path) -> bool:
    return not path.exists() or not any(path.iterdir())


# -- afp finetune -----------------------------------------------------------------------------------------
def test_finetune_refuses_a_store_for_another_dataset(tmp_path, toy_dataset, other_store):
    out = tmp_path / "run"
    before = tree(other_store)
    one_error(["finetune", "-a", "act", "-d", toy_dataset, "-o", out, "--steps", "1", "--batch-size", "2",
               "--masks", other_store, "--no-progress", *sets(TINY_ACT)],
              "does not match the dataset", "episode 0 camera", "has 5 frames, the dataset 12", "afp masks predict")
    assert _empty_or_absent(out) and tree(other_store) == before


def test_finetune_refuses_a_truncated_parquet_file(tmp_path, damaged_parquet):
    out = tmp_path / "run"
    one_error(["finetune", "-a", "act", "-d", damaged_parquet, "-o", out, "--steps", "1", "--batch-size", "2",
               "--no-progress", *sets(TINY_ACT)], str(damaged_parquet), "truncated or corrupt", "re-create")
    assert _empty_or_absent(out)


def test_finetune_stops_on_nan_actions_without_a_checkpoint(tmp_path, toy_dataset):
    import pyarrow.parquet as pq

    ds = copy_dataset(toy_dataset, tmp_path / "ds")
    for f in (ds / "data").rglob("*.parquet"):
        table = pq.read_table(f)
        col = table.column("action").to_pylist()
        col = [[float("nan")] * len(a) for a in col]
        import pyarrow as pa

        i = table.schema.get_field_index("action")
        table = table.set_column(i, table.schema.field(i), pa.array(col, type=table.schema.field(i).type))
        pq.write_table(table, f)
    out = tmp_path / "run"
    one_error(["finetune", "-a", "act", "-d", ds, "-o", out, "--steps", "2", "--batch-size", "2", "--no-progress",
               "--set", "save_every=1", *sets(TINY_ACT)], "step 1", "action loss is not finite", "last checkpoint kept",
              "skip_nonfinite=true")
    assert not list(out.glob("checkpoints/step_*"))


# -- afp diagnose -----------------------------------------------------------------------------------------
def test_diagnose_refuses_missing_damaged_and_mismatched_data(tmp_path, act_policy, toy_dataset, damaged_parquet,
                                                              other_store):
    out = tmp_path / "diag"
    base = ["diagnose", "-a", "act", "-p", f"act={act_policy}", "-o", out, "--frames", "4"]
    one_error_unchanged([*base, "-d", f"id={tmp_path / 'nope'}"], [out], "not found", "LeRobot v3 folder")
    one_error_unchanged([*base, "-d", f"id={toy_dataset}", "-d", f"ood={damaged_parquet}"], [out],
                        str(damaged_parquet), "truncated or corrupt")
    one_error_unchanged([*base, "-d", f"id={toy_dataset}", "--masks", other_store], [out, other_store],
                        "does not match the dataset", "afp masks predict")


def test_diagnose_refuses_a_dataset_without_the_policys_cameras(tmp_path, act_policy):
    ds = write_lerobot(tmp_path / "front", episodes=2, n_frames=6, size=(64, 64), cameras=("front",), masks="store",
                       seed=5)
    out = tmp_path / "diag"
    one_error_unchanged(["diagnose", "-a", "act", "-p", f"act={act_policy}", "-d", f"id={ds}", "-o", out,
                         "--frames", "4"], [out, ds], "has no camera", "observation.images.top", "trained with")


# -- afp sim eval -----------------------------------------------------------------------------------------
def test_sim_eval_refuses_bad_requests_before_anything_runs(tmp_path, act_policy):
    out = tmp_path / "eval"
    base = ["sim", "eval", "-o", out]
    one_error_unchanged([*base, "-p", act_policy, "--task", "juggle"], [out], "unknown task 'juggle'")
    one_error_unchanged([*base, "-p", act_policy, "--task", "lift", "--setting", "mars"], [out], "setting")
    one_error_unchanged([*base, "-p", act_policy, "--task", "lift", "--episodes", "0"], [out], "--episodes must be >= 1")
    one_error_unchanged([*base, "-p", tmp_path / "nope", "--task", "lift"], [out], "not a saved LeRobot policy",
                        "save_pretrained")
    one_error_unchanged([*base, "-p", act_policy, "--task", "lift", "--adapter", "nope"], [out], "unknown adapter",
                        "--adapter lerobot")


def test_sim_eval_refuses_a_policy_trained_for_another_robot(tmp_path, act_policy):
    """The toy policy reads a 2-d state; afp sim's robot gives 9: refused before a simulator is built."""
    out = tmp_path / "eval"
    one_error_unchanged(["sim", "eval", "-p", act_policy, "--task", "lift", "-o", out], [out, act_policy],
                        "observation.state has", "afp sim provides 9")


def test_sim_eval_refuses_a_damaged_policy_config(tmp_path, act_policy):
    import shutil

    bad = tmp_path / "policy"
    shutil.copytree(act_policy, bad)
    (bad / "config.json").write_text("{truncated")
    out = tmp_path / "eval"
    one_error_unchanged(["sim", "eval", "-p", bad, "--task", "lift", "-o", out], [out, bad], "could not load", "config.json")


# -- afp sim collect --------------------------------------------------------------------------------------
def test_sim_collect_refuses_bad_requests_before_simulating(tmp_path):
    out = tmp_path / "ds"
    base = ["sim", "collect", "-o", out, "--task"]
    one_error_unchanged([*base, "juggle"], [out], "unknown task 'juggle'")
    one_error_unchanged([*base, "lift", "--cameras", "agentview,backview"], [out], "unknown camera(s) ['backview']",
                        "known:")
    one_error_unchanged([*base, "lift", "--episodes", "0"], [out], "--episodes must be >= 1")
    one_error_unchanged([*base, "lift", "--size", "8"], [out], "--size must be in 16..1024")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    one_error_unchanged(["sim", "collect", "-o", blocker / "ds", "--task", "lift"], [blocker], "is a file",
                        "another --out")
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    one_error_unchanged([*base, "lift"], [out], "already exists", "--overwrite")


def test_sim_collect_refuses_a_partial_cache_of_another_request(tmp_path):
    from afp.sim.collect import CollectConfig

    out = tmp_path / "ds"
    cache = tmp_path / "ds.partial"
    cache.mkdir()
    (cache / "config.json").write_text(json.dumps(CollectConfig("lift", 1, "ood", ("agentview",), 32).cache_key()))
    one_error_unchanged(["sim", "collect", "-o", out, "--task", "lift", "--setting", "id", "--cameras", "agentview",
                         "--size", "32"], [out, cache], "holds a partial collection", "delete it or choose another --out")


# -- afp demo ---------------------------------------------------------------------------------------------
def test_demo_refuses_another_configs_folder_a_corrupt_record_and_bad_paths(tmp_path):
    from afp.demo.config import demo_config
    from afp.demo.stages import StageRunner

    out = tmp_path / "demo"
    out.mkdir()
    other = demo_config(True, {"policy": {"lam": 7.0}})
    runner = StageRunner(out, other.fingerprint(), 1, log=lambda m: None)
    runner.run("collect_masker", "first stage", lambda: {"kept": 1})
    one_error_unchanged(["demo", "--quick", "-o", out], [out], "another configuration", "--fresh")
    (out / "stages.json").write_text('{"fingerprint": ')
    one_error_unchanged(["demo", "--quick", "-o", out], [out], "stages.json is corrupt", "--fresh")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    one_error_unchanged(["demo", "--quick", "-o", blocker], [blocker], "is a file", "another --out")
    one_error_unchanged(["demo", "--quick", "-o", blocker / "demo"], [blocker], "part of the path is a file")
    one_error_unchanged(["demo", "--quick", "-o", tmp_path / "new", "--set", "policy.lam=many"], [tmp_path / "new"],
                        "policy.lam")


def test_diagnose_stops_at_nan_masks_without_writing_a_report(tmp_path, act_policy, toy_dataset):
    from safetensors.torch import load_file, save_file

    store = tmp_path / "store"
    import shutil

    shutil.copytree(toy_dataset / "afp_masks", store)
    for f in store.glob("episode_*.safetensors"):
        t = load_file(str(f))
        save_file({k: torch.full_like(v, float("nan")) for k, v in t.items()}, str(f))  # another tool's store
    out = tmp_path / "diag"
    one_error_unchanged(["diagnose", "-a", "act", "-p", f"act={act_policy}", "-d", f"id={toy_dataset}", "-o", out,
                         "--frames", "4", "--masks", store], [out, store], "NaN or inf")


@pytest.mark.parametrize("damage, expect", [
    (lambda t: t.to(torch.int8), "dtype"),           # integer masks written by another tool
    (lambda t: t.float() * 3.0 + 0.5, "[0, 1]"),     # values outside [0, 1]
    (lambda t: t[:, :, :5].contiguous(), "holds 64x5 masks"),  # another width than the index gives
])
def test_finetune_refuses_masks_of_the_wrong_dtype_range_or_shape(tmp_path, toy_dataset, damage, expect):
    from safetensors.torch import load_file, save_file

    ds = copy_dataset(toy_dataset, tmp_path / "ds")
    for f in (ds / "afp_masks").glob("episode_*.safetensors"):
        t = load_file(str(f))
        save_file({k: damage(v.clone()) for k, v in t.items()}, str(f))
    out = tmp_path / "run"
    one_error(["finetune", "-a", "act", "-d", ds, "-o", out, "--steps", "1", "--batch-size", "2", "--no-progress",
               *sets(TINY_ACT)], expect)
    assert not list(out.glob("checkpoints/step_*"))
