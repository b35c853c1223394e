"""Bad input to ``afp annotate`` (the rows of "Bad input: afp annotate" in docs/reliability.md).

Command-line problems: a one-line error naming the fix, exit code 2, no traceback, nothing written.
Problems with the data itself (a source or an autosave that cannot be used) are shown in the page, the
server keeps serving, and the files are left as they were.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from annotate_helpers import Client
from typer.testing import CliRunner

from afp.cli.main import app


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _invoke(args: list[str]):
    r = CliRunner().invoke(app, ["annotate", *args])
    return r.exit_code, r.output


def test_a_port_in_use_is_a_one_line_error(frames_dir: Path, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        before = _tree(tmp_path)
        code, out = _invoke([str(frames_dir), "--out", str(tmp_path / "o"), "--port", str(port)])
    assert code == 2 and out.count("\n") == 1 and "Traceback" not in out
    assert f"127.0.0.1:{port}" in out and "in use" in out and "--port 0" in out
    assert _tree(tmp_path) == before and not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, words", [
    (["--host", "no.such.host.invalid", "--port", "0"], ["cannot listen", "check --host"]),
    (["--out", "{tmp}/file/sub"], ["is a file, not a folder", "choose another --out"]),
    (["--mask-store", "{tmp}/file/store"], ["is a file, not a folder", "choose another --mask-store"]),
    (["--propagator", "nope"], ["unknown propagator", "flow"]),
    (["--segmenter", "sam2", "--sam2-checkpoint", "{tmp}/missing"], ["does not exist"]),
    (["--propagator", "matanyone"], ["MatAnyone", "--matanyone-checkpoint"]),
    (["--episode", "///"], ["no usable characters"]),
])
def test_bad_options_are_one_line_errors_and_write_nothing(frames_dir: Path, tmp_path: Path, args, words) -> None:
    (tmp_path / "file").write_text("a file where a folder is expected")
    before = _tree(tmp_path)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    extra = [] if "--out" in args else ["--out", str(tmp_path / "o")]
    code, out = _invoke([str(frames_dir), *extra, *args])
    assert code == 2 and out.count("\n") == 1 and "Traceback" not in out, out
    assert all(w in out for w in words), out
    assert _tree(tmp_path) == before and not (tmp_path / "o").exists()


def test_a_source_that_is_no_frames_video_or_dataset_is_explained_in_the_page(tmp_path: Path) -> None:
    src = tmp_path / "notes.txt"
    src.write_text("hello")
    c = Client(src, tmp_path / "o")
    try:
        st = c.get("/api/state")
        assert st["ok"] is False and "neither a folder of frames" in st["error"]
        r = c.post("/api/points", {"frame": 0, "layer": "L1", "x": 1, "y": 1})
        assert r["_status"] == 400 and "neither" in r["error"]
        assert c.get("/api/state")["_status"] == 200  # still serving
    finally:
        c.close()


@pytest.mark.parametrize("content, words", [
    ("{garbage", ["is unreadable", "move it away"]),
    (json.dumps({"fingerprint": {"n_frames": 99, "size": [72, 96]}, "doc": {}}), ["made for 99 frames", "another --out"]),
])
def test_an_unusable_autosave_is_explained_and_left_untouched(frames_dir: Path, tmp_path: Path, content: str, words) -> None:
    out = tmp_path / "o"
    first = Client(frames_dir, out)
    sd = first.app.session.session_dir
    first.close()
    sd.mkdir(parents=True, exist_ok=True)
    (sd / "session.json").write_text(content)
    before = _tree(out)
    c = Client(frames_dir, out)
    try:
        st = c.get("/api/state")
        assert st["ok"] is False and all(w in st["error"] for w in words), st["error"]
        assert c.post("/api/undo", {})["_status"] == 400
    finally:
        c.close()
    assert _tree(out) == before
