"""``afp masks predict --shard I/N``: N concurrent writers fill one store, which equals a one-process run's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from afp.cli.masker import app as masker_app
from afp.cli.masks import app as masks_app
from afp.mask_store import MaskStore
from afp.masker.predict import ShardError, parse_shard
from afp.masker.synthetic import write_lerobot

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
EPISODES = 5


@pytest.fixture(scope="module")
def masker_run(tmp_path_factory, lerobot_feature_root: Path) -> Path:
    run = tmp_path_factory.mktemp("masker") / "run"
    res = runner.invoke(masker_app, [
        "train", "--data", str(lerobot_feature_root), "--out", str(run), "--preset", "small", "--text-encoder", "hashing",
        "--max-steps", "2", "--batch-size", "2", "--no-progress",
        "--set", "model.num_frames=3", "--set", "data.short_side=32", "--set", "data.val_fraction=0.5",
    ])  # fmt: skip
    assert res.exit_code == 0, res.output
    return run


def _predict_cmd(run: Path, ds: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "afp.cli.main", "masks", "predict", "--model", str(run), "--dataset", str(ds),
            "--out", str(out), "--batch-size", "2", "--no-progress", *extra]


def _files(store: Path) -> dict[str, tuple[dict, dict[str, bytes]]]:
    """Each episode file's metadata and the raw float16 bytes of each camera's masks.

    (Not the whole file's bytes: safetensors writes its ``__metadata__`` keys in a per-process hash
    order, so even two one-process runs differ there; the header is compared as a dict instead.)
    """
    from safetensors import safe_open

    out = {}
    for p in sorted(store.glob("episode_*.safetensors")):
        with safe_open(str(p), "pt") as f:
            out[p.name] = (f.metadata(), {k: f.get_tensor(k).numpy().tobytes() for k in sorted(f.keys())})
    return out


def test_two_concurrent_shards_equal_one_run(tmp_path: Path, masker_run: Path):
    ds = write_lerobot(tmp_path / "ds", episodes=EPISODES, n_frames=5, size=(32, 40), cameras=("top", "wrist"),
                       masks="none", seed=7)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}  # one thread, as this test process runs (conftest)
    single, shared = tmp_path / "single", tmp_path / "shared"
    t0 = time.perf_counter()
    procs = [subprocess.Popen(_predict_cmd(masker_run, ds, shared, "--shard", sh), env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for sh in ("0/2", "1/2")]  # both at the same time
    # Meanwhile the reference: one process, no shards (this one, also with one torch thread).
    res = runner.invoke(masks_app, _predict_cmd(masker_run, ds, single)[4:])
    assert res.exit_code == 0, res.output
    outs = [p.communicate(timeout=300)[0] for p in procs]
    print(f"two concurrent shard processes: {time.perf_counter() - t0:.1f}s")
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out
    assert "shard 0/2: 3 of 5 episodes" in outs[0] and "shard 1/2: 2 of 5 episodes" in outs[1]
    assert any("store complete: all 5 episodes present" in o for o in outs)  # the shard that ended last saw them all

    want = _files(single)
    assert len(want) == EPISODES and _files(shared) == want  # bitwise, mask for mask
    assert json.loads((shared / "index.json").read_text()) == json.loads((single / "index.json").read_text())
    assert MaskStore(shared).cameras == {"top": [32, 40], "wrist": [32, 40]}
    res = runner.invoke(masks_app, ["verify", "--store", str(shared), "--dataset", str(ds)])
    assert res.exit_code == 0 and "complete, 5 episodes, 25 frames" in res.output, res.output

    # Resumable: a lost and a truncated episode are named by verify, then redone by their own shards only.
    (shared / "episode_000003.safetensors").unlink()
    damaged = shared / "episode_000000.safetensors"
    damaged.write_bytes(damaged.read_bytes()[:200])
    res = runner.invoke(masks_app, ["verify", "--store", str(shared), "--dataset", str(ds)])
    assert res.exit_code == 2 and "missing [3]" in res.output and "damaged or with the wrong frames [0]" in res.output
    args = ["predict", "--model", str(masker_run), "--dataset", str(ds), "--out", str(shared), "--batch-size", "2", "--no-progress"]
    res = runner.invoke(masks_app, [*args, "--shard", "1/2"])
    assert res.exit_code == 0 and "skipping 1 episode(s)" in res.output and "wrote 1 episode(s)" in res.output, res.output
    assert "1 of 5 episodes not (intact) in the store yet" in res.output  # episode 0 is shard 0's
    res = runner.invoke(masks_app, [*args, "--shard", "0/2"])
    assert res.exit_code == 0 and "redoing 1 damaged" in res.output and "store complete" in res.output, res.output
    assert _files(shared) == want


def test_a_new_writer_leaves_a_live_writers_temporary_alone(tmp_path: Path):
    first = MaskStore(tmp_path / "s", create=True)
    tmp = tmp_path / "s" / ".episode_000004.safetensors.abc.tmp"  # as atomic_write_with names a file being written
    tmp.write_bytes(b"half")
    with first._writing():  # the lock write_episode holds from its temporary file to the rename
        MaskStore(tmp_path / "s", create=True)  # another writer starts meanwhile
        assert tmp.exists()
    MaskStore(tmp_path / "s", create=True)  # no write in progress: the leftover is a dead writer's and goes
    assert not tmp.exists()


def test_index_updates_from_two_writers_merge(tmp_path: Path):
    import torch

    a, b = MaskStore(tmp_path / "s", create=True), MaskStore(tmp_path / "s", create=True)
    a.set_meta(model="m")
    b.write_episode(1, {"wrist": torch.zeros(2, 4, 6)})  # b opened before a's update; it must not drop it
    a.write_episode(0, {"top": torch.zeros(2, 3, 5)})
    s = MaskStore(tmp_path / "s")
    assert s.cameras == {"top": [3, 5], "wrist": [4, 6]} and s.meta["model"] == "m" and s.episodes() == [0, 1]


@pytest.mark.parametrize("bad", ["2/2", "a/b", "0/0", "-1/2", "1", "1/2/3"])
def test_bad_shards_are_one_line_usage_errors(bad: str, tmp_path: Path):
    with pytest.raises(ShardError, match="--shard"):
        parse_shard(bad)
    res = runner.invoke(masks_app, ["predict", "--model", str(tmp_path), "--dataset", str(tmp_path), "--shard", bad])
    assert res.exit_code == 2 and "--shard" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1, res.output


def test_good_shards_parse():
    assert parse_shard("0/1") == (0, 1) and parse_shard(" 3/4 ") == (3, 4)
