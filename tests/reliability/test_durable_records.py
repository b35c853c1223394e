"""fsync discipline beyond the fine-tuning checkpoints: the masker's checkpoints, the demo's stage record and
`sim collect`'s partial cache and dataset. Files and folders are synced before the name that publishes them
moves, a full disk leaves the previous state intact, and temporaries of a killed writer are removed at start.

Disk-full cases inject ENOSPC at the writer (no mounts); `sim collect` runs on a cache filled with synthetic
episodes, so its dataset writing is exercised without stepping the simulator.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from bad_input_helpers import one_error, runner, tree

import afp.atomic
from afp.atomic import DiskFullError
from afp.cli.main import app


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


# -- masker checkpoints -----------------------------------------------------------------------------------
def _small_masker():
    from afp.masker.config import preset
    from afp.masker.model import AFPMasker

    torch.manual_seed(0)
    cfg = preset("small", text_dim=16, text_encoder="hashing", num_frames=2)
    return AFPMasker(cfg), cfg


def test_masker_checkpoint_is_synced_before_it_is_renamed_into_place(tmp_path, monkeypatch):
    import afp.masker.checkpoint as mc

    model, cfg = _small_masker()
    events: list[tuple[str, str]] = []
    real_tree, real_dir, real_replace = mc.fsync_tree, mc.fsync_dir, os.replace
    monkeypatch.setattr(mc, "fsync_tree", lambda p: (events.append(("fsync_tree", Path(p).name)), real_tree(p)))
    monkeypatch.setattr(mc, "fsync_dir", lambda p: (events.append(("fsync_dir", Path(p).name)), real_dir(p)))
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("rename", Path(b).name)), real_replace(a, b)))
    path = mc.save_checkpoint(tmp_path / "checkpoints" / "step_0000001", model, cfg)
    tmp_name = f"{mc.TMP_PREFIX}step_0000001_{os.getpid()}"
    assert events == [("fsync_tree", tmp_name), ("rename", "step_0000001"), ("fsync_dir", "checkpoints")]
    meta = mc.verify_checkpoint(path)
    assert set(meta["files"]) == {"model.safetensors"}


def test_masker_checkpoint_disk_full_keeps_the_previous_one_and_no_temporary(tmp_path, monkeypatch):
    import afp.masker.checkpoint as mc

    model, cfg = _small_masker()
    root = tmp_path / "checkpoints"
    mc.save_checkpoint(root / "step_0000001", model, cfg)
    before = tree(root)

    def full(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 64)
        raise OSError(errno.ENOSPC, "No space left on device", filename)

    monkeypatch.setattr(mc, "save_file", full)
    with pytest.raises(DiskFullError, match="no space left"):
        mc.save_checkpoint(root / "step_0000002", model, cfg)
    with pytest.raises(DiskFullError):  # overwriting a step in place: the old folder survives too
        mc.save_checkpoint(root / "step_0000001", model, cfg)
    assert tree(root) == before


def test_stale_masker_temporaries_are_removed_and_a_corrupt_newest_falls_back(tmp_path):
    import afp.masker.checkpoint as mc

    model, cfg = _small_masker()
    run = tmp_path / "run"
    mc.save_checkpoint(run / "checkpoints" / "step_0000001", model, cfg)
    mc.save_checkpoint(run / "checkpoints" / "step_0000002", model, cfg)
    stale = run / "checkpoints" / ".tmp_step_0000003_4242"
    stale.mkdir()
    (stale / "model.safetensors").write_bytes(b"half")
    assert mc.remove_stale(run) == [stale] and not stale.exists()
    (run / "checkpoints" / "step_0000002" / "model.safetensors").write_bytes(b"\0" * 10)
    warned: list[str] = []
    assert mc.latest_checkpoint(run, warn=warned.append).name == "step_0000001"
    assert "step_0000002 is unusable" in warned[0] and "falling back to step_0000001" in warned[0]
    with pytest.warns(UserWarning, match="falling back to step_0000001"):
        assert mc.checkpoint_dir(run).name == "step_0000001"  # `--model RUN` resolves the same way


# -- demo stage records -----------------------------------------------------------------------------------
def test_a_stage_record_that_hits_a_full_disk_keeps_the_previous_record(tmp_path, monkeypatch):
    from afp.demo.stages import StageRunner

    out = tmp_path / "demo"
    out.mkdir()
    r = StageRunner(out, "fp", 2, log=lambda m: None)
    r.run("one", "first", lambda: {"x": 1})
    before = (out / "stages.json").read_bytes()
    monkeypatch.setattr(afp.atomic, "fsync_file", _enospc)  # the record's data cannot reach the disk
    with pytest.raises(DiskFullError, match="stages.json"):
        r.run("two", "second", lambda: {"x": 2})
    monkeypatch.undo()
    assert (out / "stages.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["stages.json"]  # no temporary left
    again = StageRunner(out, "fp", 2, log=lambda m: None)
    assert again.stages.keys() == {"one"}  # the next run redoes stage two only


def test_a_stage_runner_removes_temporaries_of_a_killed_record_write(tmp_path):
    from afp.demo.stages import StageRunner

    out = tmp_path / "demo"
    out.mkdir()
    StageRunner(out, "fp", 1, log=lambda m: None).run("one", "first", lambda: {"x": 1})
    stale = out / ".stages.json.abc123.tmp"
    stale.write_text('{"fingerprint": "fp", "stag')
    runner2 = StageRunner(out, "fp", 1, log=lambda m: None)
    assert not stale.exists() and runner2.stages["one"]["result"] == {"x": 1}


def test_demo_refusal_leaves_the_folder_and_its_config_untouched(tmp_path):
    """A demo folder of another configuration is refused before demo_config.json is rewritten."""
    from afp.demo.config import demo_config
    from afp.demo.pipeline import run_demo
    from afp.demo.stages import DemoStateError, StageRunner

    out = tmp_path / "demo"
    out.mkdir()
    mine = demo_config(True, {"policy": {"lam": 7.0}})
    (out / "demo_config.json").write_text(json.dumps(mine.model_dump(mode="json")))
    StageRunner(out, mine.fingerprint(), 1, log=lambda m: None).run("collect_masker", "x", lambda: {})
    before = tree(out)
    with pytest.raises(DemoStateError, match="another configuration"):
        run_demo(demo_config(True), out, log=lambda m: None)
    assert tree(out) == before


# -- sim collect: partial cache and dataset ---------------------------------------------------------------
CAMS = ("agentview",)
SIZE = 32


def _fake_episode(seed: int, n: int = 4) -> dict[str, np.ndarray]:
    """Arrays of the shape a rendered seed leaves in the cache (made up: no simulator needed)."""
    rng = np.random.default_rng(seed)
    arrays = {"robot_states": rng.normal(size=(n, 9)).astype(np.float64),
              "actions": rng.uniform(-1, 1, size=(n, 7)).astype(np.float64)}
    for c in CAMS:
        arrays[f"rgb__{c}"] = rng.integers(0, 256, size=(n, SIZE, SIZE, 3), dtype=np.uint8)
        arrays[f"mask__{c}"] = rng.uniform(0, 1, size=(n, SIZE, SIZE)).astype(np.float16)
    return arrays


def _parquet_content(root: Path) -> list:
    """The dataset's rows with each image as its PNG bytes only (without LeRobot's scratch path)."""
    import pyarrow.parquet as pq

    rows = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    return [{k: (v["bytes"] if isinstance(v, dict) and "bytes" in v else v) for k, v in r.items()} for r in rows]


def _fill_cache(out: Path, seeds: list[int]) -> Path:
    from afp.sim.collect import CollectConfig, _prepare_cache, write_cached_episode

    cache = _prepare_cache(out, CollectConfig("lift", len(seeds), "id", CAMS, SIZE, seed=seeds[0]))
    for s in seeds:
        write_cached_episode(cache / f"seed_{s:07d}.npz", _fake_episode(s))
    return cache


def test_a_cached_episode_write_that_hits_a_full_disk_leaves_no_temporary(tmp_path, monkeypatch):
    from afp.sim.collect import _cached_episode_ok, write_cached_episode

    path = tmp_path / "seed_0000001.npz"
    write_cached_episode(path, _fake_episode(1))
    before = path.read_bytes()
    monkeypatch.setattr(np, "savez_compressed", lambda f, **a: (f.write(b"PK\3\4 half"), _enospc()))
    with pytest.raises(DiskFullError, match="seed_0000001.npz"):
        write_cached_episode(path, _fake_episode(2))
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    assert _cached_episode_ok(path, CAMS)
    path.write_bytes(before[: len(before) // 2])  # torn by a power loss before the atomic writer existed
    assert not _cached_episode_ok(path, CAMS)


def test_the_partial_cache_sheds_temporaries_of_a_killed_run(tmp_path):
    from afp.sim.collect import CollectConfig, _prepare_cache

    out = tmp_path / "ds"
    cache = _fill_cache(out, [0])
    leftovers = [cache / ".seed_0000001.npz.x1y2.tmp", cache / "seed_0000002.tmp.npz", cache / ".config.json.q.tmp"]
    for p in leftovers:
        p.write_bytes(b"half")
    _prepare_cache(out, CollectConfig("lift", 1, "id", CAMS, SIZE))
    assert sorted(p.name for p in cache.iterdir()) == ["config.json", "seed_0000000.npz"]


def test_collect_writes_its_dataset_whole_or_not_at_all_and_the_rerun_matches(tmp_path, monkeypatch):
    """ENOSPC while the dataset is written: exit 2, the old dataset (--overwrite) intact, no half folder, the cache
    kept; the rerun then writes the dataset an uninterrupted run writes (same files, byte for byte)."""
    from afp.mask_store import MaskStore

    args = ["sim", "collect", "--task", "lift", "-n", "2", "--cameras", ",".join(CAMS), "--size", str(SIZE)]
    ref = tmp_path / "ref"
    _fill_cache(ref, [0, 1])
    r = runner.invoke(app, [*args, "-o", str(ref)])
    assert r.exit_code == 0, r.output
    assert "wrote 2 episodes" in r.output and not (tmp_path / "ref.partial").exists()

    out = tmp_path / "ds"
    out.mkdir()
    (out / "old.txt").write_text("the previous dataset")
    cache = _fill_cache(out, [0, 1])
    cache_before = tree(cache)
    monkeypatch.setattr(MaskStore, "write_episode", lambda self, ep, masks: _enospc())
    one_error([*args, "-o", out, "--overwrite"], "no space left on the device", "free some space")
    monkeypatch.undo()
    assert tree(out) == {"old.txt": tree(out / "old.txt")["."]}  # the old dataset, untouched
    assert tree(cache) == cache_before and not (tmp_path / ".ds.writing").exists()
    r = runner.invoke(app, [*args, "-o", str(out), "--overwrite"])
    assert r.exit_code == 0, r.output
    got, want = tree(out), tree(ref)
    assert got.keys() == want.keys()
    differ = [k for k in want if got[k] != want[k]]
    # safetensors writes __metadata__ keys in a per-process hash order; afp_sim.json names the output folder and
    # LeRobot keeps each PNG's scratch path beside its bytes in the parquet file: those are compared by content
    assert all(k.startswith("afp_masks/") or k in ("afp_sim.json", "data/chunk-000/file-000.parquet") for k in differ)
    assert _parquet_content(out) == _parquet_content(ref)
    a, b = MaskStore(out / "afp_masks"), MaskStore(ref / "afp_masks")
    for ep in (0, 1):
        assert torch.equal(a.read_episode(ep)["agentview"], b.read_episode(ep)["agentview"])
    assert json.loads((out / "afp_sim.json").read_text())["kept_seeds"] == [0, 1]
