"""The local server: a JSON API over one :class:`~afp.annotate.session.Session`, plus the static page.

Standard library only (``http.server.ThreadingHTTPServer``): the tool must start on a fresh machine
with nothing but afp installed. It binds to 127.0.0.1 unless told otherwise. It serves the page's own
files, the frames and masks it renders, and files under the source and output folders only: paths are
resolved and must stay inside those roots (no ``..``, no absolute paths, no symlinks out). Request
bodies are capped, and all errors come back as ``{"error": message}`` for the page to show.
"""

from __future__ import annotations

import io
import json
import mimetypes
import os
import stat
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable
from urllib.parse import parse_qs, unquote, urlparse

import numpy as np
from PIL import Image

from afp.annotate.session import Session, SessionError
from afp.annotate.sources import SourceError
from afp.errors import UserError

STATIC_DIR = Path(__file__).parent / "static"
MAX_BODY = 1 << 20  # 1 MiB: the API takes small JSON; nothing is uploaded
MAX_JOBS = 16


class PathRefused(UserError, ValueError):
    """A requested path would leave the folder it must stay in."""


def safe_path(root: Path, rel: str) -> Path:
    """``root / rel`` if it stays inside ``root`` after resolving ``..`` and symlinks, else refuse."""
    rel = unquote(rel)
    if not rel or rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":") or "\x00" in rel:
        raise PathRefused(f"absolute or empty path refused: {rel!r}")
    parts = Path(rel).parts
    if any(p == ".." for p in parts):
        raise PathRefused(f"path with '..' refused: {rel!r}")
    root = root.resolve()
    target = (root / rel).resolve()
    if target != root and root not in target.parents:
        raise PathRefused(f"path leaves its folder: {rel!r}")
    return target


MAX_SERVED_FILE = 256 << 20


def _read_regular_file(p: Path, missing: str) -> bytes:
    """The bytes of regular file ``p``, else a 404 saying ``missing`` (413 over ``MAX_SERVED_FILE``).

    One open, then fstat and read on that descriptor: a save swaps the episode folder with renames, so a
    path checked first and read later can vanish in between (that was a 500, not a 404). ``O_NONBLOCK``:
    a FIFO planted in a served folder must not hang the handler.
    """
    try:
        f = os.fdopen(os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)), "rb")
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise _HttpError(404, missing) from None
    with f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise _HttpError(404, missing)
        if st.st_size > MAX_SERVED_FILE:
            raise _HttpError(413, "file too large to serve")
        return f.read()


@dataclass
class Job:
    id: str
    kind: str
    state: str = "running"  # running | done | error
    done: int = 0
    total: int = 1
    message: str = ""
    error: str | None = None
    started: float = field(default_factory=time.time)
    finished: float | None = None

    def view(self) -> dict:
        return {"id": self.id, "kind": self.kind, "state": self.state, "done": self.done, "total": self.total,
                "message": self.message, "error": self.error,
                "seconds": round((self.finished or time.time()) - self.started, 2)}


class AnnotateApp:
    """Holds the current session (or the reason there is none) and the background jobs."""

    def __init__(self, open_session: Callable[[int | None, str | None], Session], *, source_root: Path,
                 out_dir: Path, choices: dict | None = None) -> None:
        self._open = open_session
        self.source_root = source_root.resolve()
        self.out_dir = out_dir.resolve()
        self.choices = choices or {}  # LeRobot: {"episodes": n, "cameras": [...]}
        self.session: Session | None = None
        self.error: str | None = None
        self.jobs: dict[str, Job] = {}
        self.lock = threading.Lock()

    def open(self, episode: int | None = None, camera: str | None = None) -> None:
        try:
            self.session = self._open(episode, camera)
            self.error = None
        except (SourceError, SessionError) as e:
            self.session, self.error = None, str(e)

    def need_session(self) -> Session:
        if self.session is None:
            raise SessionError(self.error or "no episode is open")
        return self.session

    def start_job(self, kind: str, fn: Callable[[Job], None]) -> Job:
        with self.lock:
            if any(j.state == "running" and j.kind == kind for j in self.jobs.values()):
                raise SessionError(f"a {kind} job is already running; wait for it to finish")
            job = Job(uuid.uuid4().hex[:12], kind)
            self.jobs[job.id] = job
            for old in sorted(self.jobs.values(), key=lambda j: j.started)[:-MAX_JOBS]:
                self.jobs.pop(old.id, None)

        def run() -> None:
            try:
                fn(job)
                job.state = "done"
            except (SessionError, SourceError, ValueError, RuntimeError) as e:
                job.state, job.error = "error", str(e)
            except Exception as e:  # a backend bug must not kill the server; the page shows it
                job.state, job.error = "error", f"{e.__class__.__name__}: {e}"
                traceback.print_exc()
            finally:
                job.finished = time.time()

        threading.Thread(target=run, name=f"afp-{kind}-{job.id}", daemon=True).start()
        return job


def _png(arr: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr, mode=mode).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _hex_rgb(color: str) -> tuple[int, int, int]:
    c = color.lstrip("#")
    return int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)


def overlay_rgba(session: Session, frame: int) -> np.ndarray:
    """Visible layers coloured and stacked (alpha = 0.5 * mask), each outlined where it crosses 0.5.

    The outline keeps a mask visible when its colour happens to match the object's own colour.
    """
    from scipy import ndimage

    h, w = session.source.size
    rgb = np.zeros((h, w, 3), np.float32)
    acc = np.zeros((h, w), np.float32)
    edge_any = np.zeros((h, w), bool)
    edge_rgb = np.zeros((h, w, 3), np.float32)
    for layer in session.state()["doc"]["layers"]:
        if not layer["visible"]:
            continue
        m = session.layer_mask(frame, layer["id"])
        col = np.array(_hex_rgb(layer["color"]), np.float32)
        rgb = rgb * (1 - m[..., None]) + col * m[..., None]
        acc = np.maximum(acc, m)
        inside = m > 0.5
        edge = inside & ~ndimage.binary_erosion(inside, border_value=0)
        edge_rgb[edge] = col
        edge_any |= edge
    out = np.zeros((h, w, 4), np.uint8)
    out[..., :3] = np.clip(rgb, 0, 255).astype(np.uint8)
    out[..., 3] = np.clip(acc * 0.5 * 255 + 0.5, 0, 255).astype(np.uint8)
    out[edge_any, :3] = edge_rgb[edge_any].astype(np.uint8)
    out[edge_any, 3] = 235
    return out


class Handler(BaseHTTPRequestHandler):
    server_version = "afp-annotate/1"
    app: AnnotateApp  # set on the subclass made by make_server
    timeout = 60  # seconds a connection may sit idle mid-request before its thread gives up on it
    # http.server's default (HTTP/0.9) answers a malformed request line with a bare HTML body and no
    # status line; as HTTP/1.0 the client gets a proper "400 Bad request syntax".
    default_request_version = "HTTP/1.0"

    def log_message(self, fmt: str, *args: Any) -> None:  # quiet: the CLI prints the URL, not every GET
        pass

    # -- plumbing -------------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' blob: data:")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: Any, status: int = 200) -> None:
        self._send(status, json.dumps(obj, default=str).encode(), "application/json")

    def _error(self, status: int, msg: str) -> None:
        self._json({"error": msg}, status)

    def _body(self) -> dict:
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            raise _HttpError(400, "bad Content-Length")
        if n < 0:  # read(-1) would block until the client closes the connection
            self.close_connection = True
            raise _HttpError(400, f"bad Content-Length {n}")
        if n > MAX_BODY:
            # Read (and drop) a moderately oversized body so the client sees the 413 instead of a reset
            # connection; anything far larger is not read at all and the connection is closed.
            self.close_connection = True
            if n <= 8 * MAX_BODY:
                left = n
                while left > 0:
                    chunk = self.rfile.read(min(left, 1 << 16))
                    if not chunk:
                        break
                    left -= len(chunk)
            raise _HttpError(413, f"request body too large ({n} bytes; the limit is {MAX_BODY})")
        raw = self.rfile.read(n) if n else b"{}"
        try:
            data = json.loads(raw or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise _HttpError(400, f"request body is not valid JSON: {e}")
        if not isinstance(data, dict):
            raise _HttpError(400, "request body must be a JSON object")
        return data

    def _dispatch(self, routes: dict[str, Callable[[list[str], dict], None]]) -> None:
        url = urlparse(self.path)
        parts = [p for p in url.path.split("/") if p != ""]
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        try:
            if len(self.path) > 4096:
                raise _HttpError(414, "URL too long")
            head = parts[0] if parts else ""
            if head == "api" and len(parts) >= 2:
                fn = routes.get(parts[1]) if parts[1] not in ("", "static", "files") else None
            else:
                fn = routes.get(head) if head in ("", "static", "files") else None
            if fn is None:
                raise _HttpError(404, f"no such route: {url.path}")
            fn(parts, query)
        except _HttpError as e:
            self._error(e.status, e.msg)
        except PathRefused as e:
            self._error(403, str(e))
        except (SessionError, SourceError) as e:
            self._error(400, str(e))
        except (KeyError, TypeError, ValueError) as e:
            self._error(400, f"bad request: {e}")
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as e:  # never a hung tab: report the failure
            traceback.print_exc()
            self._error(500, f"{e.__class__.__name__}: {e}")

    # -- GET ------------------------------------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._dispatch({"": self.get_index, "static": self.get_static, "files": self.get_file, "state": self.get_state,
                        "frame": self.get_frame, "mask": self.get_mask, "overlay": self.get_overlay,
                        "jobs": self.get_job})

    do_HEAD = do_GET

    def get_index(self, parts: list[str], q: dict) -> None:
        if parts:
            raise _HttpError(404, "not found")
        self._send(200, (STATIC_DIR / "index.html").read_bytes(), "text/html; charset=utf-8")

    def get_static(self, parts: list[str], q: dict) -> None:
        p = safe_path(STATIC_DIR, "/".join(parts[1:]))
        body = _read_regular_file(p, "not found")
        ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        self._send(200, body, ctype)

    def get_file(self, parts: list[str], q: dict) -> None:
        """``/files/source/<rel>`` and ``/files/out/<rel>``: the only way to read files from disk."""
        if len(parts) < 3 or parts[1] not in ("source", "out"):
            raise _HttpError(404, "use /files/source/<path> or /files/out/<path>")
        root = self.app.source_root if parts[1] == "source" else self.app.out_dir
        if root.is_file():
            root = root.parent
        raw = urlparse(self.path).path.split("/", 3)[3] if self.path.count("/") >= 3 else ""
        p = safe_path(root, raw)
        body = _read_regular_file(p, f"no file {raw!r}")
        self._send(200, body, mimetypes.guess_type(p.name)[0] or "application/octet-stream")

    def get_state(self, parts: list[str], q: dict) -> None:
        app = self.app
        s = app.session
        self._json({"ok": s is not None, "error": app.error, "choices": app.choices,
                    "session": s.state() if s else None})

    def _frame_index(self, parts: list[str]) -> int:
        if len(parts) < 3:
            raise _HttpError(404, "frame index missing")
        name = parts[2].removesuffix(".png")
        if not name.isdigit():
            raise _HttpError(400, f"frame index must be a number, got {parts[2]!r}")
        return int(name)

    def get_frame(self, parts: list[str], q: dict) -> None:
        s = self.app.need_session()
        i = self._frame_index(parts)
        s._check_frame(i)
        self._send(200, _png(s.source.frame(i)), "image/png")

    def get_mask(self, parts: list[str], q: dict) -> None:
        s = self.app.need_session()
        i = s._check_frame(self._frame_index(parts))
        layer = q.get("layer", "merged")
        if layer == "merged":
            ms = [s.layer_mask(i, l["id"]) for l in s.state()["doc"]["layers"]]
            m = np.maximum.reduce(ms)
        else:
            m = s.layer_mask(i, layer)
        self._send(200, _png(np.clip(m * 255 + 0.5, 0, 255).astype(np.uint8), "L"), "image/png")

    def get_overlay(self, parts: list[str], q: dict) -> None:
        s = self.app.need_session()
        i = s._check_frame(self._frame_index(parts))
        self._send(200, _png(overlay_rgba(s, i), "RGBA"), "image/png")

    def get_job(self, parts: list[str], q: dict) -> None:
        job = self.app.jobs.get(parts[2]) if len(parts) >= 3 else None
        if job is None:
            raise _HttpError(404, "no such job")
        self._json(job.view())

    # -- POST -----------------------------------------------------------------------------------------
    def do_POST(self) -> None:  # noqa: N802
        self._dispatch({"points": self.post_points, "layers": self.post_layers, "undo": self.post_undo,
                        "redo": self.post_redo, "instruction": self.post_instruction,
                        "propagate": self.post_propagate, "save": self.post_save, "open": self.post_open})

    def _not_allowed(self) -> None:
        self.close_connection = True  # any body is not read
        self._error(405, f"method {self.command} not allowed (the API takes GET and POST)")

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed

    def _ok(self) -> None:
        s = self.app.session
        self._json({"ok": True, "session": s.state() if s else None, "error": self.app.error})

    def post_points(self, parts: list[str], q: dict) -> None:
        s, b = self.app.need_session(), self._body()
        action = b.get("action", "add")
        if action == "add":
            s.add_point(b["frame"], b["layer"], b["x"], b["y"], b.get("label", 1))
        elif action == "clear":
            s.clear_points(b["frame"], b["layer"])
        else:
            raise _HttpError(400, f"unknown points action {action!r} (add, clear)")
        self._ok()

    def post_layers(self, parts: list[str], q: dict) -> None:
        s, b = self.app.need_session(), self._body()
        action = b.get("action")
        if action == "add":
            lid = s.add_layer(b.get("name") or f"layer {len(s.doc['layers']) + 1}")
            self._json({"ok": True, "layer": lid, "session": s.state()})
            return
        if action == "rename":
            s.rename_layer(b["layer"], b["name"])
        elif action == "visible":
            s.set_visible(b["layer"], bool(b["visible"]))
        elif action == "delete":
            s.delete_layer(b["layer"])
        else:
            raise _HttpError(400, f"unknown layers action {action!r} (add, rename, visible, delete)")
        self._ok()

    def post_undo(self, parts: list[str], q: dict) -> None:
        self.app.need_session().undo()
        self._ok()

    def post_redo(self, parts: list[str], q: dict) -> None:
        self.app.need_session().redo()
        self._ok()

    def post_instruction(self, parts: list[str], q: dict) -> None:
        s, b = self.app.need_session(), self._body()
        s.set_instruction(b.get("text", ""))
        self._ok()

    def post_propagate(self, parts: list[str], q: dict) -> None:
        s = self.app.need_session()
        self._body()
        if not s.key_frames():
            raise SessionError("no points yet: click on the object in some frame before propagating")

        def work(job: Job) -> None:
            def progress(done: int, total: int, msg: str) -> None:
                job.done, job.total, job.message = done, max(total, 1), msg

            s.propagate(progress)
            job.done, job.message = job.total, "done"

        self._json({"ok": True, "job": self.app.start_job("propagate", work).view()})

    def post_save(self, parts: list[str], q: dict) -> None:
        s, b = self.app.need_session(), self._body()
        result = s.save(mask_store=bool(b.get("mask_store", False)))
        self._json({"ok": True, "saved": result, "session": s.state()})

    def post_open(self, parts: list[str], q: dict) -> None:
        b = self._body()
        if not self.app.choices:
            raise _HttpError(400, "this source has no episodes or cameras to choose from")
        ep = b.get("episode")
        if not isinstance(ep, int):
            raise _HttpError(400, "episode must be an integer")
        self.app.open(ep, b.get("camera"))
        self._ok()


class _HttpError(UserError):
    def __init__(self, status: int, msg: str) -> None:
        super().__init__(msg)
        self.status, self.msg = status, msg


class _Server(ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that hangs up mid-answer (e.g. after a 414) is not a server error worth a traceback."""
        import sys

        if isinstance(sys.exc_info()[1], (ConnectionError, TimeoutError)):
            return
        super().handle_error(request, client_address)


def make_server(app: AnnotateApp, host: str = "127.0.0.1", port: int = 0) -> ThreadingHTTPServer:
    """A ready-to-serve server (``port=0`` picks a free one: read ``server.server_address``)."""
    handler = type("BoundHandler", (Handler,), {"app": app})
    server = _Server((host, port), handler)
    server.daemon_threads = True
    return server


def url_of(server: ThreadingHTTPServer) -> str:
    host, port = server.server_address[:2]
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
    return f"http://{shown}:{port}/"
