"""The JSON API and the CLI: the whole flow over HTTP, refused paths, size limits, errors shown in the page."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import Client, iou
from PIL import Image

from afp.annotate.server import MAX_BODY, PathRefused, safe_path
from afp.annotate.synthetic import prompt_points


@pytest.fixture()
def client(frames_dir: Path, tmp_path: Path):
    c = Client(frames_dir, tmp_path / "out")
    yield c
    c.close()


def test_full_flow_over_http(client: Client, episode, tmp_path: Path) -> None:
    st = client.get("/api/state")
    assert st["ok"] and st["session"]["n_frames"] == 16 and st["session"]["backends"]["segmenter"] == "random-walker"
    status, body, ctype = client.raw("/")
    assert status == 200 and b"afp annotate" in body and ctype.startswith("text/html")
    for asset in ("/static/app.js", "/static/style.css"):
        assert client.raw(asset)[0] == 200
    status, body, ctype = client.raw("/api/frame/3.png")
    assert status == 200 and ctype == "image/png"
    layer = st["session"]["doc"]["layers"][0]["id"]
    for x, y, lab in prompt_points(episode.masks[0]):
        r = client.post("/api/points", {"frame": 0, "layer": layer, "x": x, "y": y, "label": lab})
        assert r["ok"], r
    mask = np.asarray(Image.open(__import__("io").BytesIO(client.raw(f"/api/mask/0.png?layer={layer}")[1])), np.float32) / 255
    assert iou(mask, episode.masks[0]) > 0.85
    ov = Image.open(__import__("io").BytesIO(client.raw("/api/overlay/0.png")[1]))
    assert ov.mode == "RGBA" and ov.size == (96, 72)
    r = client.post("/api/layers", {"action": "add", "name": "robot"})
    assert r["ok"] and r["layer"] == "L2"
    assert client.post("/api/layers", {"action": "rename", "layer": "L2", "name": "gripper"})["ok"]
    assert client.post("/api/layers", {"action": "visible", "layer": "L2", "visible": False})["ok"]
    assert client.post("/api/layers", {"action": "delete", "layer": "L2"})["ok"]
    assert client.post("/api/undo", {})["session"]["doc"]["layers"][1]["name"] == "gripper"
    assert len(client.post("/api/redo", {})["session"]["doc"]["layers"]) == 1
    assert client.post("/api/instruction", {"text": "pick up the red disk"})["ok"]
    job = client.post("/api/propagate", {})["job"]
    deadline = time.time() + 120
    while job["state"] == "running" and time.time() < deadline:
        time.sleep(0.1)
        job = client.get(f"/api/jobs/{job['id']}")
    assert job["state"] == "done" and job["done"] == job["total"], job
    saved = client.post("/api/save", {})
    assert saved["ok"] and saved["saved"]["backends"]["propagator"] == "flow"
    ep_dir = Path(saved["saved"]["folder"])
    alphas = np.stack([np.asarray(Image.open(ep_dir / "alpha" / f"{i:05d}.png"), np.float32) / 255 for i in range(16)])
    assert np.mean([iou(a, g) for a, g in zip(alphas, episode.masks)]) > 0.85
    # the saved output is readable through /files/out, the source through /files/source
    assert client.raw("/files/out/kitchen/ep_000/task_description.txt")[1] == b"pick up the red disk\n"
    assert client.raw("/files/source/00000.png")[0] == 200
    # mask store not configured for a frame folder without --mask-store: a clear error
    r = client.post("/api/save", {"mask_store": True})
    assert r["_status"] == 400 and "no mask store configured" in r["error"]


@pytest.mark.parametrize("path", [
    "/files/source/../out/x", "/files/source/..%2F..%2Fetc%2Fpasswd", "/files/source/%2Fetc%2Fpasswd",
    "/files/source//etc/passwd", "/files/out/..%2f..%2f..%2fetc/hostname", "/static/..%2F__init__.py",
    "/files/source/sub/..%2F..%2F..%2Fsecret", "/files/source/%00x",
])
def test_path_traversal_and_absolute_paths_are_refused(client: Client, path: str, tmp_path: Path) -> None:
    (tmp_path / "secret").write_text("do not serve")
    status, body, _ = client.raw(path)
    assert status in (403, 404), (path, status)
    assert b"do not serve" not in body and b"root:" not in body


def test_symlink_out_of_the_source_is_refused(frames_dir: Path, tmp_path: Path) -> None:
    (tmp_path / "secret.txt").write_text("do not serve")
    os.symlink(tmp_path / "secret.txt", frames_dir / "link.txt")
    with pytest.raises(PathRefused, match="leaves its folder"):
        safe_path(frames_dir, "link.txt")
    with pytest.raises(PathRefused, match="absolute"):
        safe_path(frames_dir, "/etc/passwd")
    with pytest.raises(PathRefused, match=r"'\.\.'"):
        safe_path(frames_dir, "a/../../x")


def test_limits_and_bad_requests(client: Client) -> None:
    status, body, _ = client.raw("/api/points", b"x" * (MAX_BODY + 1), {"Content-Type": "application/json"})
    assert status == 413 and b"too large" in body
    status, body, _ = client.raw("/api/points", b"{not json", {"Content-Type": "application/json"})
    assert status == 400 and b"not valid JSON" in body
    assert client.post("/api/points", {"frame": 999, "layer": "L1", "x": 1, "y": 1})["_status"] == 400
    assert client.post("/api/points", {"frame": 0, "layer": "L1"})["_status"] == 400  # missing x, y
    assert client.post("/api/layers", {"action": "explode"})["_status"] == 400
    assert client.get("/api/nothing")["_status"] == 404
    assert client.get("/api/jobs/nope")["_status"] == 404
    assert client.get("/state")["_status"] == 404  # API routes only under /api
    r = client.post("/api/propagate", {})
    assert r["_status"] == 400 and "no points yet" in r["error"]
    assert client.raw("/api/frame/abc.png")[0] == 400


@pytest.mark.parametrize("problem, message", [
    ("empty", "holds no image frames"), ("unreadable", "unreadable frame"), ("mixed", "mixed resolutions"),
])
def test_bad_sources_are_explained_in_the_page(tmp_path: Path, problem: str, message: str) -> None:
    d = tmp_path / "frames"
    d.mkdir()
    if problem != "empty":
        for i in range(3):
            Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / f"{i}.png")
    if problem == "unreadable":
        (d / "1.png").write_bytes(b"garbage")
    if problem == "mixed":
        Image.fromarray(np.zeros((9, 8, 3), np.uint8)).save(d / "2.png")
    c = Client(d, tmp_path / "out")
    try:
        st = c.get("/api/state")
        assert st["ok"] is False and message in st["error"]
        r = c.post("/api/points", {"frame": 0, "layer": "L1", "x": 1, "y": 1})
        assert r["_status"] == 400 and message in r["error"]
    finally:
        c.close()


def test_cli_prints_url_and_serves(frames_dir: Path, tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "afp.cli.main", "annotate", str(frames_dir), "--out", str(tmp_path / "o"),
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("afp annotate: http://127.0.0.1:"), line
        url = line.split()[2]
        with urllib.request.urlopen(url + "api/state", timeout=30) as r:
            assert json.loads(r.read())["ok"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_cli_user_errors_exit_cleanly(frames_dir: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from afp.cli.main import app

    runner = CliRunner()
    r = runner.invoke(app, ["annotate", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "does not exist" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["annotate", str(frames_dir), "--segmenter", "sam9"])
    assert r.exit_code == 2 and "unknown segmenter" in r.output
    r = runner.invoke(app, ["annotate", str(frames_dir), "--segmenter", "sam2"])
    assert r.exit_code == 2 and "--sam2-checkpoint" in r.output
    r = runner.invoke(app, ["annotate", str(frames_dir), "--port", "70000"])
    assert r.exit_code == 2 and "--port" in r.output


def test_reads_racing_folder_swaps_get_the_file_or_a_404(client: Client) -> None:
    """A save swaps the episode folder with renames; a read caught between them gets 404, never a 500.

    The CI run that found this saw one 500 in 367 reads under 8 clients; here a thread swaps a folder
    in a tight loop while 1500 reads race it, so the window between checking a path and reading it is hit.
    """
    parent = client.app.out_dir / "kitchen"
    (parent / "ep").mkdir(parents=True)
    (parent / "ep" / "a.bin").write_bytes(b"A" * 4096)
    stop = threading.Event()

    def swap() -> None:
        n = 0
        while not stop.is_set():
            new = parent / f".ep.tmp-{n}"
            new.mkdir()
            (new / "a.bin").write_bytes(b"A" * 4096)
            old = parent / f".ep.old-{n}"
            os.replace(parent / "ep", old)
            os.replace(new, parent / "ep")
            shutil.rmtree(old)
            n += 1

    t = threading.Thread(target=swap, daemon=True)
    t.start()
    seen: dict[int, int] = {}
    try:
        for _ in range(1500):
            status, body, _ = client.raw("/files/out/kitchen/ep/a.bin")
            seen[status] = seen.get(status, 0) + 1
            assert status == 404 or (status == 200 and body == b"A" * 4096), (status, body[:200])
    finally:
        stop.set()
        t.join()
    assert seen.get(200, 0) > 0, seen


def test_a_file_removed_between_check_and_read_is_a_404(client: Client, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same race made deterministic: the file is removed right after the path check (inside
    ``safe_path``), so the read lands after the rename; it is a 404, and so is a folder."""
    import afp.annotate.server as server

    target = client.app.out_dir / "kitchen" / "gone.png"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(b"\x89PNG")
    assert client.raw("/files/out/kitchen/gone.png")[0] == 200
    real = server.safe_path

    def check_then_rename(root: Path, rel: str) -> Path:
        p = real(root, rel)
        p.unlink(missing_ok=True)
        return p

    monkeypatch.setattr(server, "safe_path", check_then_rename)
    status, body, _ = client.raw("/files/out/kitchen/gone.png")
    assert status == 404 and b"no file" in body, (status, body)
    monkeypatch.setattr(server, "safe_path", real)
    (client.app.out_dir / "kitchen" / "adir").mkdir()
    assert client.raw("/files/out/kitchen/adir")[0] == 404
