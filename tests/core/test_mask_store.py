import errno
import pickle
import random

import pytest
import torch
from safetensors.torch import save_file

from afp.atomic import DiskFullError, storage_errors
from afp.errors import UserError
from afp.mask_store import MaskStore, MaskStoreError, camera_short_name, mask_feature_key


def test_round_trip_and_resume_listing(tmp_path):
    s = MaskStore(tmp_path / "m", create=True)
    m = torch.rand(5, 8, 6)
    s.write_episode(3, {"observation.images.top": m, "wrist": torch.zeros(5, 4, 4)})
    s2 = MaskStore(tmp_path / "m")
    assert s2.episodes() == [3] and s2.has_episode(3) and not s2.has_episode(0)
    assert s2.cameras == {"top": [8, 6], "wrist": [4, 4]}
    assert torch.allclose(s2.get(3, 2, "top"), m[2], atol=1e-3)  # float16 storage
    assert camera_short_name("observation.images.top") == "top"
    assert mask_feature_key("observation.images.top") == "observation.afp_mask.top"


@pytest.mark.parametrize(
    "masks,match",
    [
        ({"top": torch.rand(5, 8)}, "expected"),
        ({"top": torch.full((2, 4, 4), 2.0)}, r"\[0, 1\]"),
        ({"top": torch.full((2, 4, 4), float("nan"))}, "NaN"),
        ({"top": torch.rand(2, 4, 4), "wrist": torch.rand(3, 4, 4)}, "frame counts"),
        ({}, "no cameras"),
        ({"top": torch.rand(0, 4, 4)}, "zero frames"),
    ],
)
def test_bad_masks_are_refused(tmp_path, masks, match):
    s = MaskStore(tmp_path / "m", create=True)
    with pytest.raises(MaskStoreError, match=match):
        s.write_episode(0, masks)
    assert s.episodes() == []  # nothing half-written


def test_corrupt_and_missing(tmp_path):
    s = MaskStore(tmp_path / "m", create=True)
    s.write_episode(0, {"top": torch.rand(2, 4, 4)})
    s.episode_path(0).write_bytes(b"\x00garbage")
    with pytest.raises(MaskStoreError, match="corrupt"):
        MaskStore(tmp_path / "m").get(0, 0, "top")
    with pytest.raises(MaskStoreError, match="no masks for episode 7"):
        s.get(7, 0, "top")
    with pytest.raises(MaskStoreError, match="not a mask store"):
        MaskStore(tmp_path / "nothing")
    s.write_episode(1, {"top": torch.rand(2, 4, 4)})
    with pytest.raises(MaskStoreError, match="out of range"):
        s.get(1, 5, "top")
    with pytest.raises(MaskStoreError, match="size"):
        s.write_episode(2, {"top": torch.rand(2, 5, 5)})


# -- per-frame reads, bounded open files, crash-safe writes --------------------------------------------------


def _store_with(tmp_path, n_episodes=5, frames=7):
    s = MaskStore(tmp_path / "m", create=True)
    g = torch.Generator().manual_seed(0)
    truth = {}
    for ep in range(n_episodes):
        truth[ep] = {"top": torch.rand(frames + ep, 6, 5, generator=g), "wrist": torch.rand(frames + ep, 3, 4, generator=g)}
        s.write_episode(ep, truth[ep])
    return s, truth


def test_random_frame_reads_match_the_written_masks_with_a_bounded_number_of_open_files(tmp_path):
    _, truth = _store_with(tmp_path)
    s = MaskStore(tmp_path / "m", open_files=2)
    rnd = random.Random(0)
    for _ in range(60):
        ep = rnd.randrange(5)
        cam = rnd.choice(["top", "observation.images.wrist"])
        f = rnd.randrange(truth[ep]["top"].shape[0])
        got = s.get(ep, f, cam)
        ref = truth[ep][cam.rsplit(".", 1)[-1]][f].half().float()  # float16 storage, exactly
        assert got.dtype == torch.float32 and torch.equal(got, ref)
        assert len(s._files) <= 2
    full = s.read_episode(3)
    assert torch.equal(full["wrist"], truth[3]["wrist"].half().float())
    # pickled for spawned loader workers: no open files travel, reads reopen them
    s2 = pickle.loads(pickle.dumps(s))
    assert not s2._files and torch.equal(s2.get(4, 2, "top"), truth[4]["top"][2].half().float())


def test_forked_loader_workers_read_the_right_frames(tmp_path):
    _, truth = _store_with(tmp_path, n_episodes=3)
    s = MaskStore(tmp_path / "m")
    s.get(0, 0, "top")  # a file opened before the fork is inherited by the workers
    keys = [(ep, f) for ep in range(3) for f in range(truth[ep]["top"].shape[0])]

    class DS(torch.utils.data.Dataset):
        def __len__(self):
            return len(keys)

        def __getitem__(self, i):
            return i, s.get(*keys[i], "top")

    loader = torch.utils.data.DataLoader(DS(), batch_size=4, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(0))
    seen = 0
    for idx, masks in loader:
        for i, m in zip(idx.tolist(), masks):
            ep, f = keys[i]
            assert torch.equal(m, truth[ep]["top"][f].half().float()), (ep, f)
            seen += 1
    assert seen == len(keys)


def test_rewriting_an_episode_is_seen_by_an_open_reader(tmp_path):
    s, truth = _store_with(tmp_path, n_episodes=1)
    assert torch.equal(s.get(0, 1, "top"), truth[0]["top"][1].half().float())
    s.write_episode(0, {"top": torch.zeros(7, 6, 5), "wrist": torch.ones(7, 3, 4)})
    assert torch.equal(s.get(0, 1, "top"), torch.zeros(6, 5))


@pytest.mark.parametrize("damage,match", [
    (lambda b: b[: len(b) - 50], "ends at byte"),
    (lambda b: b[:5], "no safetensors header"),
    (lambda b: b"\xff" * 8 + b[8:], "header length"),
    (lambda b: b[:8] + b"x" + b[9:], "unreadable header"),
])
def test_truncated_or_damaged_files_are_clear_user_errors(tmp_path, damage, match):
    s, _ = _store_with(tmp_path, n_episodes=1)
    p = s.episode_path(0)
    p.write_bytes(damage(p.read_bytes()))
    with pytest.raises(MaskStoreError, match=match) as e:
        MaskStore(tmp_path / "m").get(0, 0, "top")
    assert isinstance(e.value, UserError) and "\n" not in str(e.value) and "write the episode again" in str(e.value)


@pytest.mark.parametrize("tensor,match", [
    (torch.zeros(3, 4, 4, dtype=torch.int8), "dtype"),
    (torch.zeros(4, 4, dtype=torch.float16), "shape"),
])
def test_files_of_the_wrong_dtype_or_shape_are_refused(tmp_path, tensor, match):
    s = MaskStore(tmp_path / "m", create=True)
    save_file({"top": tensor}, str(s.episode_path(0)))  # written by something other than MaskStore
    with pytest.raises(MaskStoreError, match=match):
        s.get(0, 0, "top")


def test_disk_full_while_writing_leaves_the_store_unchanged(tmp_path, monkeypatch):
    s, _ = _store_with(tmp_path, n_episodes=1)
    before = {p.name: p.read_bytes() for p in (tmp_path / "m").iterdir()}

    def full_disk(tensors, filename, metadata=None):  # what a full disk does: part of the file, then ENOSPC
        with open(filename, "wb") as f:
            f.write(b"\0" * 100)
        raise OSError(errno.ENOSPC, "No space left on device", filename)

    monkeypatch.setattr("afp.mask_store.save_file", full_disk)
    with pytest.raises(DiskFullError, match="no space left on the device .*free some space") as e:
        s.write_episode(1, {"top": torch.rand(7, 6, 5), "wrist": torch.rand(7, 3, 4)})
    assert isinstance(e.value, UserError)
    assert {p.name: p.read_bytes() for p in (tmp_path / "m").iterdir()} == before


def test_a_real_enospc_from_dev_full_becomes_a_disk_full_user_error():
    with pytest.raises(DiskFullError, match="/dev/full"):
        with storage_errors("/dev/full"):
            with open("/dev/full", "wb") as f:
                f.write(b"x" * 10)
                f.flush()


def test_the_writer_removes_temporaries_left_by_a_killed_writer(tmp_path):
    _store_with(tmp_path, n_episodes=1)
    (tmp_path / "m" / ".episode_000001.safetensors.k2j3.tmp").write_bytes(b"\0" * 64)
    (tmp_path / "m" / ".index.json.x1.tmp").write_text("{")
    MaskStore(tmp_path / "m")  # a reader leaves them (a writer may be running)
    assert len(list((tmp_path / "m").glob(".*"))) == 2
    MaskStore(tmp_path / "m", create=True)
    assert not list((tmp_path / "m").glob(".*")) and MaskStore(tmp_path / "m").episodes() == [0]


def test_a_store_for_another_dataset_is_refused_up_front(tmp_path):
    s, _ = _store_with(tmp_path, n_episodes=2)  # episode 0: 7 frames, episode 1: 8 frames
    s.check_matches({0: 7, 1: 8}, ["observation.images.top", "wrist"])
    for lengths, cams, match in [({0: 7, 1: 9}, ["top"], "episode 1 camera 'top' has 8 frames, the dataset 9"),
                                 ({0: 7, 5: 3}, ["top"], "episode 5 missing"),
                                 ({0: 7}, ["front"], "no camera 'front'")]:
        with pytest.raises(MaskStoreError, match=match) as e:
            s.check_matches(lengths, cams)
        assert isinstance(e.value, UserError) and "another dataset" in str(e.value)


def test_nan_in_a_store_written_by_something_else_stops_at_pooling(tmp_path):
    from afp import pool_mask_to_grid
    from afp.grounding import MaskError
    from afp.protocol import TokenGrid, ViewGrid

    s = MaskStore(tmp_path / "m", create=True)
    bad = torch.rand(3, 4, 4, dtype=torch.float16)
    bad[1, 2, 2] = float("nan")
    save_file({"top": bad}, str(s.episode_path(0)))
    m = s.get(0, 1, "top")
    grid = TokenGrid((ViewGrid("observation.images.top", 0, 2, 2),))
    with pytest.raises(MaskError, match="'observation.images.top' contains NaN"):
        pool_mask_to_grid({"observation.images.top": m[None]}, grid)
