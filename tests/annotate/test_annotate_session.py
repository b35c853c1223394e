"""Session and export: layers, undo/redo, autosave and reopen, the paper's layout, mask stores, safe saves."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import iou
from PIL import Image

from afp.annotate import export as export_mod
from afp.annotate.export import ExportError, export_episode, safe_name, write_mask_store
from afp.annotate.propagate import FlowPropagator
from afp.annotate.segment import GrabCutSegmenter, RandomWalkerSegmenter
from afp.annotate.session import Session, SessionError, StoreTarget
from afp.annotate.sources import open_source
from afp.annotate.synthetic import prompt_points
from afp.mask_store import MaskStore


def make_session(frames_dir: Path, out: Path, **kw) -> Session:
    seg = kw.pop("segmenter", RandomWalkerSegmenter())
    return Session(open_source(frames_dir), out, scenario="kitchen", episode="ep_000", segmenter=seg,
                   propagator=FlowPropagator(seg), **kw)


def click(s: Session, ep, frame: int, layer: str = "L1") -> None:
    for x, y, lab in prompt_points(ep.masks[frame], seed=frame):
        s.add_point(frame, layer, x, y, lab)


def test_layers_undo_redo(frames_dir: Path, tmp_path: Path) -> None:
    s = make_session(frames_dir, tmp_path / "out")
    assert [l["name"] for l in s.doc["layers"]] == ["object"]
    mug = s.add_layer("mug")
    s.rename_layer(mug, "red mug")
    s.set_visible(mug, False)
    s.add_point(0, mug, 10, 10, 1)
    assert s.key_frames(mug) == [0]
    with pytest.raises(SessionError, match="already exists"):
        s.add_layer("red mug")
    with pytest.raises(SessionError, match="outside the 96x72 frame"):
        s.add_point(0, mug, 500, 10, 1)
    with pytest.raises(SessionError, match="no layer with id"):
        s.add_point(0, "L99", 1, 1, 1)
    s.delete_layer(mug)
    assert [l["name"] for l in s.doc["layers"]] == ["object"] and s.key_frames() == []
    s.undo()  # the layer and its point are back
    layer = s._layer(mug)
    assert layer["name"] == "red mug" and layer["visible"] is False and s.key_frames(mug) == [0]
    s.undo()  # before the point
    assert s.key_frames(mug) == []
    s.redo()
    assert s.key_frames(mug) == [0]
    s.add_layer("drawer handle")  # a new edit clears redo
    assert not s.redo()
    with pytest.raises(SessionError, match="at least one layer"):
        for l in list(s.doc["layers"]):
            s.delete_layer(l["id"])


def test_autosave_and_reopen(frames_dir: Path, tmp_path: Path, episode) -> None:
    out = tmp_path / "out"
    s = make_session(frames_dir, out)
    click(s, episode, 0)
    s.set_instruction("pick up the red disk")
    s.propagate()
    before = s.layer_mask(7, "L1")
    s2 = make_session(frames_dir, out)  # a new server on the same source and output: the work is back
    assert s2.restored and s2.doc == s.doc and s2.doc["instruction"] == "pick up the red disk"
    np.testing.assert_allclose(s2.layer_mask(7, "L1"), before, atol=1e-3)  # float16 on disk
    assert not s2.propagation_stale()
    s2.add_point(9, "L1", 3, 3, 0)  # correction on a propagated frame: its prior is the propagated mask
    assert s2.propagation_stale() and "9:L1" in s2.priors
    s3 = make_session(frames_dir, out)
    assert s3.propagation_stale() and "9:L1" in s3.priors


def test_reopen_refuses_a_different_episode(frames_dir: Path, tmp_path: Path, episode) -> None:
    out = tmp_path / "out"
    s = make_session(frames_dir, out)
    click(s, episode, 0)
    (frames_dir / "00015.png").unlink()
    with pytest.raises(SessionError, match="was made for 16 frames"):
        make_session(frames_dir, out)


def test_save_layout_and_metadata(frames_dir: Path, tmp_path: Path, episode) -> None:
    out = tmp_path / "out"
    store = tmp_path / "ds" / "afp_masks"
    s = make_session(frames_dir, out, store=StoreTarget(store, 3, "observation.images.front"))
    with pytest.raises(SessionError, match="no layer has any points"):
        s.save()
    click(s, episode, 0)
    with pytest.raises(SessionError, match="propagate before saving"):
        s.save()
    robot = s.add_layer("robot")
    s.add_point(0, robot, 90, 70, 1)
    s.set_instruction("pick up the red disk")
    s.propagate()
    res = s.save(mask_store=True)
    ep_dir = out / "kitchen" / "ep_000"
    assert Path(res["folder"]) == ep_dir
    for sub in ("image", "alpha", "foreground", "layers/object", "layers/robot"):
        assert sorted(p.name for p in (ep_dir / sub).iterdir()) == [f"{i:05d}.png" for i in range(16)], sub
    assert (ep_dir / "task_description.txt").read_text() == "pick up the red disk\n"
    meta = json.loads((ep_dir / "annotation.json").read_text())
    assert meta["backends"]["segmenter"] == "random-walker" and meta["backends"]["propagator"] == "flow"
    assert [l["name"] for l in meta["layers"]] == ["object", "robot"] and meta["layers"][0]["key_frames"] == [0]
    np.testing.assert_array_equal(np.asarray(Image.open(ep_dir / "image" / "00004.png")), episode.frames[4])
    alpha = np.asarray(Image.open(ep_dir / "alpha" / "00004.png"), np.float32) / 255
    obj = np.asarray(Image.open(ep_dir / "layers" / "object" / "00004.png"), np.float32) / 255
    rob = np.asarray(Image.open(ep_dir / "layers" / "robot" / "00004.png"), np.float32) / 255
    np.testing.assert_allclose(alpha, np.maximum(obj, rob), atol=1 / 255)  # merged = max over layers
    assert iou(obj, episode.masks[4]) > 0.85
    fg = np.asarray(Image.open(ep_dir / "foreground" / "00004.png"), np.float32)
    np.testing.assert_allclose(fg, episode.frames[4] * alpha[..., None], atol=1.5)
    assert ((alpha > 0.02) & (alpha < 0.98)).any()  # continuous alpha, not a binary mask
    # mask store: the merged mask, under the episode index and camera short name
    ms = MaskStore(store)
    assert ms.episodes() == [3] and ms.cameras == {"front": [72, 96]}
    np.testing.assert_allclose(ms.get(3, 4, "front").numpy(), alpha, atol=3e-3)


def test_mask_store_keeps_other_cameras(tmp_path: Path) -> None:
    a = np.random.default_rng(0).random((4, 8, 8)).astype(np.float32)
    write_mask_store(tmp_path / "st", 0, "front", a)
    write_mask_store(tmp_path / "st", 0, "observation.images.wrist", 1 - a)
    ep = MaskStore(tmp_path / "st").read_episode(0)
    assert sorted(ep) == ["front", "wrist"]
    np.testing.assert_allclose(ep["front"].numpy(), a, atol=1e-3)
    with pytest.raises(ExportError, match="has 4 frames"):
        write_mask_store(tmp_path / "st", 0, "top", a[:2])


def test_concurrent_saves_never_mix(frames_dir: Path, tmp_path: Path, episode) -> None:
    """Two tabs (two sessions with different masks) saving the same episode at once, many times: every
    saved episode is entirely one save's masks, never frames from both."""
    out = tmp_path / "out"
    n, (h, w) = 16, episode.frames.shape[1:3]
    masks = {"A": np.zeros((n, h, w), np.float32), "B": np.ones((n, h, w), np.float32) * 0.6}
    read = lambda i: episode.frames[i]  # noqa: E731
    errors: list[BaseException] = []
    seen: set[str] = set()

    def saver(tag: str) -> None:
        try:
            for _ in range(6):
                export_episode(out, "kitchen", "ep_000", read, n, {"object": masks[tag]}, tag, {"tag": tag}, write_images=False)
        except BaseException as e:  # noqa: BLE001 — reported below
            errors.append(e)

    def reader() -> None:
        for _ in range(40):
            time.sleep(0.02)
            d = out / "kitchen" / "ep_000"
            try:
                tag = json.loads((d / "annotation.json").read_text())["tag"]
                vals = {int(np.asarray(Image.open(d / "alpha" / f"{i:05d}.png")).max()) for i in range(n)}
            except (FileNotFoundError, json.JSONDecodeError, OSError):
                continue  # between the two renames of a swap the folder is briefly absent: never torn
            if json.loads((d / "annotation.json").read_text())["tag"] != tag:
                continue  # swapped while reading; the next look checks it again
            seen.add(tag)
            assert vals == ({0} if tag == "A" else {153}), (tag, vals)

    threads = [threading.Thread(target=saver, args=(t,)) for t in ("A", "B")] + [threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert seen  # the reader did look at finished saves while both writers were going
    d = out / "kitchen" / "ep_000"
    tag = json.loads((d / "annotation.json").read_text())["tag"]
    vals = {int(np.asarray(Image.open(d / "alpha" / f"{i:05d}.png")).max()) for i in range(n)}
    assert vals == ({0} if tag == "A" else {153})
    assert [p.name for p in (out / "kitchen").iterdir()] == ["ep_000"]  # no temporary folders left


def test_crash_mid_save_keeps_the_previous_save(frames_dir: Path, tmp_path: Path, episode, monkeypatch) -> None:
    out = tmp_path / "out"
    n, (h, w) = 16, episode.frames.shape[1:3]
    read = lambda i: episode.frames[i]  # noqa: E731
    export_episode(out, "kitchen", "ep_000", read, n, {"object": np.zeros((n, h, w), np.float32)}, "first", {})
    calls = {"n": 0}
    real = export_mod.to_u8

    def dying(a):
        calls["n"] += 1
        if calls["n"] > 5:
            raise OSError("disk full")
        return real(a)

    monkeypatch.setattr(export_mod, "to_u8", dying)
    with pytest.raises(OSError, match="disk full"):
        export_episode(out, "kitchen", "ep_000", read, n, {"object": np.ones((n, h, w), np.float32)}, "second", {})
    d = out / "kitchen" / "ep_000"
    assert (d / "task_description.txt").read_text() == "first\n"
    assert all(np.asarray(Image.open(d / "alpha" / f"{i:05d}.png")).max() == 0 for i in range(n))
    assert [p.name for p in (out / "kitchen").iterdir()] == ["ep_000"]


def test_export_rejects_bad_input(tmp_path: Path) -> None:
    read = lambda i: np.zeros((4, 4, 3), np.uint8)  # noqa: E731
    with pytest.raises(ExportError, match="no layers"):
        export_episode(tmp_path, "s", "e", read, 2, {}, "", {})
    with pytest.raises(ExportError, match=r"in \[0, 1\]"):
        export_episode(tmp_path, "s", "e", read, 2, {"x": np.full((2, 4, 4), 2.0)}, "", {})
    with pytest.raises(ExportError, match="expected"):
        export_episode(tmp_path, "s", "e", read, 3, {"x": np.zeros((2, 4, 4))}, "", {})
    assert safe_name("../../etc") == "etc" and safe_name("drawer handle") == "drawer_handle"
    with pytest.raises(ExportError, match="no usable characters"):
        safe_name("..")


def test_grabcut_session_records_its_backend(frames_dir: Path, tmp_path: Path, episode) -> None:
    s = make_session(frames_dir, tmp_path / "out", segmenter=GrabCutSegmenter())
    click(s, episode, 0)
    s.propagate()
    meta = json.loads((Path(s.save()["folder"]) / "annotation.json").read_text())
    assert meta["backends"] == {"segmenter": "grabcut", "propagator": "flow", "segmenter_checkpoint": None,
                                "propagator_checkpoint": None}
