"""Bugs found by benchmarks/fault_campaign.py (SIGKILL, then resume), each pinned by a test.

- The demo's fine-tune and masker stages decided "resume" from the mere existence of ``checkpoints/``,
  which a save creates before its temporary; a SIGKILL inside the first save left only that temporary,
  and every rerun of the demo then stopped with "--resume: no checkpoint" until ``--fresh``.
- ``afp sim collect`` wrote its dataset in place: a kill while writing left a half dataset at ``--out``,
  and the rerun refused it ("already exists; pass --overwrite").
- safetensors' ``save_file`` writes a ``.tmpXXXXXX`` file beside its target first; a kill inside a mask
  store write left it in the store for good (the store removed only its own temporaries' names).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch

from afp.demo.config import demo_config
from afp.demo.pipeline import DemoPaths, finetune_stage
from afp.mask_store import MaskStore

TINY = {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "chunk_size": 4, "n_action_steps": 4}


@pytest.mark.slow
def test_a_kill_inside_the_first_checkpoint_save_does_not_block_the_rerun(tmp_path: Path, toy_dataset: Path) -> None:
    cfg = demo_config(True, {"policy": {"steps": 2, "batch_size": 2, "log_every": 1, "overrides": TINY}})
    paths = DemoPaths(tmp_path / "demo")
    paths.train_set.parent.mkdir(parents=True)
    os.symlink(toy_dataset, paths.train_set)
    # What the SIGKILL left: the run folder, its log, and a half-written first checkpoint.
    run = paths.runs["direct"]
    (run / "checkpoints" / ".tmp_step_00000001_4242").mkdir(parents=True)
    (run / "checkpoints" / ".tmp_step_00000001_4242" / "trainable.safetensors").write_bytes(b"\0" * 10)
    (run / "log.jsonl").write_text('{"step": 1}\n')
    res = finetune_stage(cfg, paths, "direct", str(toy_dataset / "afp_masks"))
    assert res["steps"] == 2 and Path(res["policy"]).is_dir()
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_a_kill_inside_the_masker_checkpoint_save_does_not_block_the_rerun(tmp_path: Path, toy_dataset: Path) -> None:
    from afp.demo.pipeline import masker_train_stage

    cfg = demo_config(True, {"data": {"size": 32}, "masker": {"max_steps": 1, "batch_size": 1, "text_encoder": "hashing"}})
    paths = DemoPaths(tmp_path / "demo")
    paths.masker_set.parent.mkdir(parents=True)
    os.symlink(toy_dataset, paths.masker_set)
    half = paths.masker_run / "checkpoints" / ".step_000001.k3x9q2ab"  # masker checkpoints' mkdtemp name
    half.mkdir(parents=True)
    (half / "model.safetensors").write_bytes(b"\0" * 10)
    res = masker_train_stage(cfg.masker, cfg.data.size, paths.masker_set, paths.masker_run)
    assert res["steps"] == 1 and Path(res["checkpoint"]).is_dir()
    assert not half.exists()


def test_a_safetensors_temporary_left_by_a_killed_store_writer_is_removed(tmp_path: Path) -> None:
    import torch

    store = MaskStore(tmp_path / "store", create=True)
    store.write_episode(0, {"top": torch.full((2, 4, 4), 0.5)})
    store.close()
    left = tmp_path / "store" / ".tmpmMiPqf"  # what a SIGKILL inside save_file left (campaign case 5)
    left.write_bytes(b"")
    before = sorted(p.name for p in (tmp_path / "store").iterdir() if p != left)
    MaskStore(tmp_path / "store", create=True).close()  # the next writer (a resumed `afp masks predict`)
    assert sorted(p.name for p in (tmp_path / "store").iterdir()) == before


def test_a_collect_killed_while_writing_its_dataset_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import afp.sim.collect as col

    real = col._write_dataset

    killed = tmp_path / "killed"

    def dies_after_writing(task, config, cache, kept, writing, *rest):
        real(task, config, cache, kept, writing, *rest)
        shutil.copytree(writing, killed)  # what a SIGKILL leaves: no handler runs to clean it up
        raise KeyboardInterrupt  # stands for the SIGKILL: dataset written, not yet in place

    out = tmp_path / "data"
    config = col.CollectConfig("lift", 1, "id", ("agentview",), 32, seed=0)
    monkeypatch.setattr(col, "_write_dataset", dies_after_writing)
    with pytest.raises(KeyboardInterrupt):
        col.collect(config, out)
    # An exception in-process removes the half-built folder; SIGKILL would not: put back what it leaves.
    shutil.rmtree(tmp_path / ".data.writing", ignore_errors=True)
    killed.rename(tmp_path / ".data.writing")
    assert not out.exists() and (tmp_path / ".data.writing").is_dir() and (tmp_path / "data.partial").is_dir()
    monkeypatch.setattr(col, "_write_dataset", real)
    report = col.collect(config, out)  # the same command again
    assert report.reused_from_cache == 1 and report.episodes == 1 and (out / "afp_sim.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]

    # A kill between the rename and the cache's removal leaves the finished dataset and its cache (as
    # keep_cache does): the same command then finishes the cleanup and reports the dataset, which it keeps.
    col.collect(config, out, overwrite=True, keep_cache=True)
    record = (out / "afp_sim.json").read_bytes()
    with pytest.raises(col.CollectError, match="already exists"):  # another collection into it is still refused
        col.collect(col.CollectConfig("lift", 2, "id", ("agentview",), 32, seed=0), out)
    again = col.collect(config, out)
    assert again.episodes == 1 and again.kept_seeds == report.kept_seeds and (out / "afp_sim.json").read_bytes() == record
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


@pytest.mark.slow
def test_a_kill_inside_the_final_policy_save_leaves_no_temporary(tmp_path: Path, toy_dataset: Path) -> None:
    """The fine-tune campaign killed ``afp finetune`` inside its final ``save_pretrained``: safetensors'
    ``.tmpXXXXXX`` stayed in ``policy/`` for good. The policy is now written beside and renamed."""
    from safetensors.torch import load_file

    from afp.config import load_config
    from afp.trainer import finetune

    out = tmp_path / "run"
    opts = {"adapter": "act", "dataset": str(toy_dataset), "output_dir": str(out), "steps": 2, "batch_size": 2}
    sets = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4", "afp.lam=10", "save_every=1"]
    finetune(load_config(options=opts, sets=sets), progress=False, log=lambda m: None)
    ref = load_file(str(out / "policy" / "model.safetensors"))
    # What the SIGKILL left: the half-written folder beside the (earlier, complete) policy, with the writer's temporary.
    (out / ".policy.writing").mkdir()
    (out / ".policy.writing" / ".tmp0DchTt").write_bytes(b"\0" * 10)
    messages: list[str] = []
    finetune(load_config(options=opts, sets=sets), progress=False, resume=True, log=messages.append)
    assert not (out / ".policy.writing").exists()
    assert not [p.name for p in (out / "policy").iterdir() if p.name.startswith(".")]
    assert any(".policy.writing" in m for m in messages)
    got = load_file(str(out / "policy" / "model.safetensors"))
    assert all(torch.equal(ref[k], got[k]) for k in ref)


def test_atomic_temporaries_a_kill_left_in_a_demo_folder_are_removed(tmp_path: Path) -> None:
    """The demo --quick campaign killed a demo while it wrote report.json: the atomic writer's
    ``.report.json.xxxxxxxx.tmp`` stayed for good. The stage runner (demo and study) removes such leftovers."""
    from afp.demo.stages import StageRunner

    out = tmp_path / "demo"
    out.mkdir()
    left = [out / ".report.json.pvmx4x2r.tmp", out / ".stages.json.op9wy9kf.tmp", out / ".report.html.a1b2c3d4.tmp",
            out / ".demo_config.json.zz9x8y7w.tmp"]
    for p in left:
        p.write_text("{half")
    (out / "report.json").write_text("{}")
    StageRunner(out, "f" * 16, 1, log=lambda m: None)
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
