"""The bad-input campaign through the CLI (docs/reliability.md, "Bad input"): `masks predict`, `masker train`,
`sim collect`, `sim eval`, `diagnose`, `demo` and `finetune`.

Each case runs the real command in-process (typer's CliRunner) on the built-in toy dataset or a damaged copy of
it and checks: exit code 2, one ``error:`` line naming the problem and the fix, no traceback, and the output tree
unchanged (or, where a run had to stop half-way, that the next run ends where an uninterrupted one does).
"""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest
import torch
from bad_input_helpers import (
    copy_dataset,
    one_error,
    one_error_unchanged,
    runner,
    tree,
    truncate,
    truncated_parquet_copy,
)
from safetensors.torch import load_file, save_file
from torch_threads import _one_thread  # noqa: F401 (autouse fixture)

from afp.cli.main import app
from afp.masker.synthetic import write_lerobot

MASKER = ["--preset", "small", "--text-encoder", "hashing", "--batch-size", "2", "--no-progress",
          "--set", "model.num_frames=2", "--set", "data.short_side=32", "--set", "data.val_fraction=0.25"]


@pytest.fixture(scope="module")
def masker_run(tmp_path_factory, toy_dataset: Path) -> Path:
    """A masker trained for one step on the toy dataset (checkpoint step 1)."""
    run = tmp_path_factory.mktemp("masker") / "run"
    r = runner.invoke(app, ["masker", "train", "--data", str(toy_dataset), "--out", str(run), "--max-steps", "1", *MASKER])
    assert r.exit_code == 0, r.output
    return run


@pytest.fixture(scope="module")
def damaged_parquet(tmp_path_factory, toy_dataset: Path) -> Path:
    return truncated_parquet_copy(toy_dataset, tmp_path_factory.mktemp("bad") / "ds")


@pytest.fixture(scope="module")
def front_camera_dataset(tmp_path_factory) -> Path:
    """A small LeRobot dataset whose only camera is ``front`` (the toy policy reads ``top`` and ``wrist``)."""
    return write_lerobot(tmp_path_factory.mktemp("front") / "ds", episodes=2, n_frames=6, size=(32, 32),
                         cameras=("front",), masks="store", seed=5)


def _ckpt(run: Path, step: int) -> Path:
    return run / "checkpoints" / f"step_{step:07d}"


# -- afp masks predict ------------------------------------------------------------------------------------
def test_masks_predict_refuses_missing_and_wrong_datasets(tmp_path, masker_run, toy_dataset, damaged_parquet):
    out = tmp_path / "store"
    base = ["masks", "predict", "--model", masker_run, "--out", out, "--no-progress"]
    one_error_unchanged([*base, "--dataset", tmp_path / "nope"], [out], "does not exist", "--dataset")
    (tmp_path / "empty").mkdir()
    one_error_unchanged([*base, "--dataset", tmp_path / "empty"], [out], "not a LeRobot v3 dataset", "--dataset")
    one_error_unchanged([*base, "--dataset", toy_dataset, "--camera", "front"], [out], "unknown cameras ['front']",
                        "top", "wrist")
    one_error_unchanged([*base, "--dataset", toy_dataset, "--episode", "99"], [out], "episodes [99] are not in")
    one_error_unchanged([*base, "--dataset", damaged_parquet], [out], "truncated or corrupt", "re-create")


def test_masks_predict_refuses_bad_shards(tmp_path, masker_run, toy_dataset):
    out = tmp_path / "store"
    base = ["masks", "predict", "--model", masker_run, "--dataset", toy_dataset, "--out", out, "--no-progress"]
    one_error_unchanged([*base, "--shard", "2/2"], [out], "--shard '2/2'", "0 <= I < N")
    one_error_unchanged([*base, "--shard", "first"], [out], "--shard 'first' is not I/N")


def test_masks_predict_refuses_bad_checkpoints(tmp_path, masker_run, toy_dataset):
    out = tmp_path / "store"
    base = ["masks", "predict", "--dataset", toy_dataset, "--out", out, "--no-progress", "--model"]
    # Not a masker checkpoint at all (a dataset folder).
    one_error_unchanged([*base, toy_dataset], [out], "not a masker checkpoint", "afp masker train")
    # Truncated weights: the sha256 recorded in masker.json catches it before any tensor is read.
    bad = tmp_path / "truncated"
    shutil.copytree(_ckpt(masker_run, 1), bad)
    truncate(bad / "model.safetensors")
    one_error_unchanged([*base, bad], [out, bad], "is corrupt", "model.safetensors", "sha256")
    # Weights of another configuration: masker.json says d_model=32, the weights are 64 wide.
    other = tmp_path / "other_config"
    shutil.copytree(_ckpt(masker_run, 1), other)
    meta = json.loads((other / "masker.json").read_text())
    meta["model"]["d_model"] = 32
    (other / "masker.json").write_text(json.dumps(meta))
    one_error_unchanged([*base, other], [out, other], "does not match the model built from its config",
                        "another masker configuration")
    # masker.json garbage.
    junk = tmp_path / "junk_meta"
    shutil.copytree(_ckpt(masker_run, 1), junk)
    (junk / "masker.json").write_text("{not json")
    one_error_unchanged([*base, junk], [out, junk], "masker.json is corrupt")


# -- afp masker train -------------------------------------------------------------------------------------
def test_masker_train_refuses_bad_data_and_output_paths(tmp_path, toy_dataset):
    run = tmp_path / "run"
    base = ["masker", "train", "--out", run, "--max-steps", "1", *MASKER, "--data"]
    one_error_unchanged([*base, tmp_path / "nope"], [run], "does not exist", "--dataset")
    (tmp_path / "empty").mkdir()
    one_error_unchanged([*base, tmp_path / "empty"], [run], "holds no episodes")
    for sub in ("image", "alpha"):  # one scenario with one episode that has no frames
        (tmp_path / "hollow" / "scene" / "ep0" / sub).mkdir(parents=True)
    one_error_unchanged([*base, tmp_path / "hollow"], [run], "holds no episodes")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    one_error_unchanged(["masker", "train", "--out", blocker / "run", "--max-steps", "1", *MASKER, "--data", toy_dataset],
                        [blocker], "part of the path is a file", "another output folder")


def test_masker_train_refuses_nan_masks(tmp_path, toy_dataset):
    ds = copy_dataset(toy_dataset, tmp_path / "ds")
    for f in (ds / "afp_masks").glob("episode_*.safetensors"):
        t = load_file(str(f))
        for cam in t:
            t[cam][:, 0, 0] = float("nan")  # written by another tool: MaskStore.write_episode would refuse it
        save_file(t, str(f))
    run = tmp_path / "run"
    one_error(["masker", "train", "--out", run, "--max-steps", "1", *MASKER, "--data", ds],
              "the mask contains NaN or inf", "afp masks predict --overwrite")
    assert not list(run.glob("checkpoints/step_*"))  # stopped at the first batch, before any checkpoint


def test_masker_resume_refuses_no_checkpoint_and_another_config(tmp_path, masker_run, toy_dataset):
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    one_error_unchanged(["masker", "train", "--data", toy_dataset, "--out", fresh, "--resume", "--max-steps", "2", *MASKER],
                        [fresh], "no checkpoints to resume from", "drop --resume")
    run = tmp_path / "run"
    shutil.copytree(masker_run, run)
    one_error_unchanged(["masker", "train", "--data", toy_dataset, "--out", run, "--resume", "--max-steps", "2", *MASKER,
                         "--set", "model.d_model=32"], [run], "model config differs", "d_model")


def test_masker_resume_skips_a_corrupt_latest_and_ends_as_an_uninterrupted_run(tmp_path, masker_run, toy_dataset):
    """Newest checkpoint damaged, an older one intact: warning naming both, resume from the older one, and the
    retrained step equals the one an uninterrupted run wrote, bit for bit."""
    run = tmp_path / "run"
    shutil.copytree(masker_run, run)
    args = ["masker", "train", "--data", str(toy_dataset), "--out", str(run), "--resume", "--max-steps", "2", *MASKER]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    # (cloned: load_file maps the file, and the byte flipped below would show through)
    want = {k: v.clone() for k, v in load_file(str(_ckpt(run, 2) / "model.safetensors")).items()}
    f = _ckpt(run, 2) / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[-5] ^= 0xFF
    f.write_bytes(bytes(data))
    (run / "checkpoints" / ".tmp_step_0000003_999").mkdir()  # left by a save that was killed
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "step_0000002 is unusable" in r.output and "falling back to step_0000001" in r.output
    got = load_file(str(_ckpt(run, 2) / "model.safetensors"))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert not list((run / "checkpoints").glob(".tmp_*"))


def test_masker_resume_with_no_intact_checkpoint_changes_nothing(tmp_path, masker_run, toy_dataset):
    run = tmp_path / "run"
    shutil.copytree(masker_run, run)
    truncate(_ckpt(run, 1) / "trainer.safetensors")
    one_error_unchanged(["masker", "train", "--data", toy_dataset, "--out", run, "--resume", "--max-steps", "2", *MASKER],
                        [run], "no intact masker checkpoint", "trainer.safetensors")


def test_masker_disk_full_during_a_checkpoint_keeps_the_previous_one_then_resumes(tmp_path, masker_run, toy_dataset,
                                                                                  monkeypatch):
    """ENOSPC injected inside the checkpoint writer: DiskFullError (exit 2), the step-1 checkpoint byte-identical,
    no temporary folder; the next run then ends with the weights of an uninterrupted run."""
    import afp.masker.checkpoint as mc

    ref = tmp_path / "ref"
    shutil.copytree(masker_run, ref)
    args = ["masker", "train", "--data", str(toy_dataset), "--resume", "--max-steps", "2", *MASKER]
    assert runner.invoke(app, [*args, "--out", str(ref)]).exit_code == 0
    run = tmp_path / "run"
    shutil.copytree(masker_run, run)
    before = tree(run / "checkpoints")
    real = mc.save_file

    def full_disk(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 100)  # part of the file made it to the disk
        raise OSError(errno.ENOSPC, "No space left on device", filename)

    monkeypatch.setattr(mc, "save_file", full_disk)
    one_error([*args, "--out", run], "no space left on the device", "free some space")
    assert tree(run / "checkpoints") == before  # step 1 intact, nothing half-written, no temporary
    monkeypatch.setattr(mc, "save_file", real)
    r = runner.invoke(app, [*args, "--out", str(run)])
    assert r.exit_code == 0, r.output
    want = load_file(str(_ckpt(ref, 2) / "model.safetensors"))
    got = load_file(str(_ckpt(run, 2) / "model.safetensors"))
    assert all(torch.equal(got[k], want[k]) for k in want)


def test_masks_predict_stops_at_a_truncated_video_and_the_rerun_matches(tmp_path, masker_run):
    """A video file cut short: exit 2 naming the frame and the fix; once the file is restored, the rerun resumes and
    the store equals an uninterrupted run's, mask for mask."""
    from afp.mask_store import MaskStore

    ds = write_lerobot(tmp_path / "video", episodes=2, n_frames=5, size=(32, 48), cameras=("top",), masks="none",
                       seed=6, video=True)
    base = ["masks", "predict", "--model", str(masker_run), "--dataset", str(ds), "--no-progress", "--batch-size", "2"]
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "ref")])
    assert r.exit_code == 0, r.output
    videos = sorted((ds / "videos").rglob("*.mp4"))
    assert videos
    saved = {v: v.read_bytes() for v in videos}
    for v in videos:
        truncate(v, 0.3)
    out = tmp_path / "store"
    one_error([*base, "--out", out], "could not read frame", "truncated or corrupt", "re-create it")
    assert not list(out.glob(".episode_*"))  # no half-written episode file
    for v, data in saved.items():
        v.write_bytes(data)
    r = runner.invoke(app, [*base, "--out", str(out)])
    assert r.exit_code == 0, r.output
    a, b = MaskStore(out), MaskStore(tmp_path / "ref")
    assert a.episodes() == b.episodes() == [0, 1]
    for ep in (0, 1):
        assert torch.equal(a.read_episode(ep)["top"], b.read_episode(ep)["top"])


def test_masks_verify_and_show_refuse_incomplete_stores_and_bad_paths(tmp_path, toy_dataset):
    store = tmp_path / "store"
    shutil.copytree(toy_dataset / "afp_masks", store)
    (store / "episode_000002.safetensors").unlink()
    one_error_unchanged(["masks", "verify", "--store", store, "--dataset", toy_dataset], [store],
                        "is incomplete", "episodes missing [2]", "rerun afp masks predict")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    base = ["masks", "show", "--store", toy_dataset / "afp_masks", "--dataset", toy_dataset, "--no-gif"]
    one_error_unchanged([*base, "-o", blocker / "strip.png"], [blocker], "part of the path is a file")
    one_error_unchanged([*base, "--episode", "99", "-o", tmp_path / "s.png"], [tmp_path / "s.png"], "episode 99 is not in")


def test_masks_predict_refuses_an_existing_dataset_copy_before_predicting(tmp_path, masker_run, toy_dataset):
    out, copy = tmp_path / "store", tmp_path / "copy"
    copy.mkdir()
    one_error_unchanged(["masks", "predict", "--model", masker_run, "--dataset", toy_dataset, "--out", out,
                         "--no-progress", "--write-dataset", copy], [out, copy], "already exists", "--write-dataset")
