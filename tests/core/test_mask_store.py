import pytest
import torch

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
