"""Sources: frame folders, videos and LeRobot episodes open, and bad input fails with a clear message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import make_lerobot_dataset
from PIL import Image

from afp.annotate.sources import FolderSource, LeRobotInfo, SourceError, open_source


def test_folder_natural_order_and_frames(frames_dir: Path, episode) -> None:
    src = open_source(frames_dir)
    assert isinstance(src, FolderSource)
    assert src.n_frames == len(episode.frames) and src.size == episode.frames.shape[1:3]
    np.testing.assert_array_equal(src.frame(3), episode.frames[3])
    # natural sort: 2.png before 10.png
    d = frames_dir.parent / "nat"
    d.mkdir()
    for i in (10, 2, 1):
        Image.fromarray(np.full((4, 4, 3), i, np.uint8)).save(d / f"{i}.png")
    s = open_source(d)
    assert [p.name for p in s.files] == ["1.png", "2.png", "10.png"]
    with pytest.raises(IndexError, match="out of range"):
        s.frame(3)


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no frames here")
    with pytest.raises(SourceError, match="holds no image frames"):
        open_source(tmp_path)


def test_unreadable_frame_is_named(frames_dir: Path) -> None:
    (frames_dir / "00003.png").write_bytes(b"this is not a png")
    with pytest.raises(SourceError, match=r"unreadable frame.*00003\.png"):
        open_source(frames_dir)


def test_mixed_resolutions(frames_dir: Path) -> None:
    Image.fromarray(np.zeros((10, 12, 3), np.uint8)).save(frames_dir / "00099.png")
    with pytest.raises(SourceError, match=r"mixed resolutions.*12x10"):
        open_source(frames_dir)


def test_missing_and_unsupported(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="does not exist"):
        open_source(tmp_path / "nope")
    f = tmp_path / "x.txt"
    f.write_text("hi")
    with pytest.raises(SourceError, match="neither a folder"):
        open_source(f)


def test_video_source(tmp_path: Path, episode) -> None:
    import cv2

    path = tmp_path / "clip.avi"
    h, w = episode.frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for f in episode.frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()
    src = open_source(path)
    assert src.n_frames == len(episode.frames) and src.size == (h, w)
    # lossy codec: close to the original, and RGB (not BGR) order
    err = np.abs(src.frame(5).astype(int) - episode.frames[5].astype(int)).mean()
    assert err < 12, err
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(SourceError):
        open_source(bad)


def test_lerobot_episode_and_camera(tmp_path: Path, episode) -> None:
    root = make_lerobot_dataset(tmp_path / "ds", [episode.frames[:5], episode.frames[5:12]])
    info = LeRobotInfo.read(root)
    assert info.cameras == ["observation.images.front", "observation.images.wrist"] and info.n_episodes == 2
    src = open_source(root, episode=1, camera="wrist")
    assert src.n_frames == 7 and src.describe()["camera"] == "wrist" and src.describe()["episode"] == 1
    np.testing.assert_array_equal(src.frame(0), 255 - episode.frames[5])
    with pytest.raises(SourceError, match="camera 'top' not in dataset"):
        open_source(root, episode=0, camera="top")
    with pytest.raises(SourceError, match="episode 5 not in dataset"):
        open_source(root, episode=5, camera="front")
