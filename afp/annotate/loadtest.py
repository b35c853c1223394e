"""A load and abuse driver for the annotation server: N clients editing one episode at once, plus bad requests.

Used by ``tests/annotate/test_annotate_concurrency.py`` (a few seconds) and ``benchmarks/annotate_load.py``
(a minute). Each client thread loops, for a bounded time, over the page's real requests (add a point,
undo, redo, propagate, save with and without the mask store, read state, masks and overlays) mixed with
malformed, oversized, wrong-method and path-traversal requests, each with the 4xx it must get. A reader
thread polls the saved episode meanwhile: a save must be seen whole or not at all. Standard library only.
"""

from __future__ import annotations

import http.client
import io
import json
import random
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from urllib.parse import urlparse

# Bad requests: (name, method, path, headers, body, statuses it may get).
_BIG = 100 << 20


def bad_requests(secret_name: str) -> list[tuple[str, str, str, dict, bytes | None, set[int]]]:
    """``secret_name`` is a file beside the source and output folders: no response may contain it."""
    j = {"Content-Type": "application/json"}
    return [
        ("invalid json", "POST", "/api/points", j, b"{not json", {400}),
        ("json list", "POST", "/api/points", j, b"[1, 2]", {400}),
        ("not utf-8", "POST", "/api/instruction", j, b"\xff\xfe\x00{", {400}),
        ("wrong types", "POST", "/api/points", j, json.dumps({"frame": "0", "layer": 5, "x": "a", "y": None}).encode(), {400}),
        ("missing fields", "POST", "/api/points", j, b"{}", {400}),
        ("frame out of range", "POST", "/api/points", j, json.dumps({"frame": 10**9, "layer": "L1", "x": 1, "y": 1}).encode(), {400}),
        ("unknown layer", "POST", "/api/points", j, json.dumps({"frame": 0, "layer": "L999", "x": 1, "y": 1}).encode(), {400}),
        ("bad action", "POST", "/api/layers", j, json.dumps({"action": "explode"}).encode(), {400}),
        ("huge instruction", "POST", "/api/instruction", j, json.dumps({"text": "x" * 5000}).encode(), {400}),
        ("oversized body", "POST", "/api/points", j, b" " * ((1 << 20) + 1), {413}),
        ("oversized, body not sent", "POST", "/api/save", {**j, "Content-Length": str(_BIG)}, None, {413}),
        ("negative length", "POST", "/api/points", {**j, "Content-Length": "-5"}, None, {400}),
        ("garbage length", "POST", "/api/points", {**j, "Content-Length": "12abc"}, None, {400}),
        ("unknown route", "GET", "/api/nothing", {}, None, {404}),
        ("bad frame name", "GET", "/api/frame/abc.png", {}, None, {400}),
        ("frame -1", "GET", "/api/frame/-1.png", {}, None, {400}),
        ("unknown job", "GET", "/api/jobs/none", {}, None, {404}),
        ("PUT", "PUT", "/api/save", j, b"{}", {405}),
        ("DELETE", "DELETE", "/files/out/x", {}, None, {405}),
        ("URL too long", "GET", "/api/state?" + "a" * 5000, {}, None, {414}),
        ("dotdot", "GET", f"/files/source/../{secret_name}", {}, None, {403, 404}),
        ("dotdot out", "GET", f"/files/out/../{secret_name}", {}, None, {403, 404}),
        ("encoded dotdot", "GET", f"/files/source/..%2F{secret_name}", {}, None, {403, 404}),
        ("double encoded", "GET", f"/files/source/%252E%252E%252F{secret_name}", {}, None, {403, 404}),
        ("absolute", "GET", "/files/source/%2Fetc%2Fpasswd", {}, None, {403, 404}),
        ("double slash", "GET", "/files/out//etc/passwd", {}, None, {403, 404}),
        ("nul byte", "GET", "/files/source/a%00b", {}, None, {403, 404}),
        ("static escape", "GET", "/static/..%2F..%2F__init__.py", {}, None, {403, 404}),
        ("backslash", "GET", f"/files/source/..%5C{secret_name}", {}, None, {403, 404}),
    ]


# Malformed at the HTTP level (sent over a raw socket): (name, bytes, status).
_RAW = [("garbage request line", b"GARBAGE\r\n\r\n", 400), ("request line without path", b"GET\r\n\r\n", 400),
        ("HTTP/9.9", b"GET / HTTP/9.9\r\n\r\n", 505),
        ("request line over 64 KiB", b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n\r\n", 414),
        ("120 headers", b"POST /api/points HTTP/1.1\r\n" + b"X-A: b\r\n" * 120 + b"\r\n", 431)]


@dataclass
class LoadResult:
    seconds: float
    clients: int
    requests: Counter = field(default_factory=Counter)  # (kind, status) -> count
    failures: list[str] = field(default_factory=list)  # unexpected statuses, 5xx, broken connections, leaks
    saves: list[dict] = field(default_factory=list)  # successful saves' results
    reads: Counter = field(default_factory=Counter)  # reader: whole, absent (between renames), torn

    def total(self) -> int:
        return sum(self.requests.values())

    def by_kind(self) -> dict[str, dict[int, int]]:
        out: dict[str, dict[int, int]] = {}
        for (kind, status), n in sorted(self.requests.items()):
            out.setdefault(kind, {})[status] = n
        return out


def _request(host: str, port: int, method: str, path: str, headers: dict, body: bytes | None,
             timeout: float = 120) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection(host, port, timeout=timeout)
    try:
        if "Content-Length" in headers and body is None:  # a lying header: send it raw, no body
            conn.putrequest(method, path, skip_accept_encoding=True)
            for k, v in headers.items():
                conn.putheader(k, v)
            conn.endheaders()
        else:
            conn.request(method, path, body=body, headers=headers)
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def _raw(host: str, port: int, data: bytes) -> int:
    """Send raw bytes (a malformed request line); the status the server answers with."""
    with socket.create_connection((host, port), timeout=60) as s:
        s.sendall(data)
        head = s.recv(64)
    try:
        return int(head.split()[1])
    except (IndexError, ValueError):
        return -1


def run_load(url: str, *, clients: int = 8, seconds: float = 10.0, seed: int = 0, n_frames: int, size: tuple[int, int],
             episode_files: str, secret: bytes, secret_name: str) -> LoadResult:
    """Drive the server at ``url`` for ``seconds``; ``episode_files`` is the saved episode's path under /files/out/."""
    u = urlparse(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    res = LoadResult(seconds, clients)
    lock = threading.Lock()
    deadline = time.monotonic() + seconds
    bad = bad_requests(secret_name)
    h, w = size

    def note(kind: str, status: int, body: bytes, ok: set[int]) -> None:
        with lock:
            res.requests[(kind, status)] += 1
            if status not in ok:
                res.failures.append(f"{kind}: status {status} (expected {sorted(ok)}): {body[:160]!r}")
            if secret in body:
                res.failures.append(f"{kind}: response contains the secret file's content")

    def client(i: int) -> None:
        rng = random.Random(seed * 1000 + i)
        j = {"Content-Type": "application/json"}
        try:  # every bad request at least once (spread over the clients), then the random mix
            for name, method, path, headers, body, ok in bad[i::clients]:
                st, b = _request(host, port, method, path, headers, body)
                note(name, st, b, ok)
            for kind, data, ok_raw in _RAW[i::clients]:
                note(kind, _raw(host, port, data), b"", {ok_raw})
        except (OSError, http.client.HTTPException) as e:
            with lock:
                res.failures.append(f"client {i}: {e.__class__.__name__}: {e}")
        while time.monotonic() < deadline:
            r = rng.random()
            try:
                if r < 0.30:
                    body = {"frame": rng.randrange(n_frames), "layer": "L1", "x": rng.uniform(0, w - 1),
                            "y": rng.uniform(0, h - 1), "label": 1 if rng.random() < 0.8 else 0}
                    st, b = _request(host, port, "POST", "/api/points", j, json.dumps(body).encode())
                    note("add point", st, b, {200, 400})  # 400: the 200-points-per-frame cap
                elif r < 0.40:
                    st, b = _request(host, port, "POST", "/api/undo", j, b"{}")
                    note("undo", st, b, {200})
                elif r < 0.45:
                    st, b = _request(host, port, "POST", "/api/redo", j, b"{}")
                    note("redo", st, b, {200})
                elif r < 0.52:
                    st, b = _request(host, port, "POST", "/api/propagate", j, b"{}")
                    note("propagate", st, b, {200, 400})  # 400: no points yet, or a job already running
                elif r < 0.60:
                    store = rng.random() < 0.5
                    st, b = _request(host, port, "POST", "/api/save", j, json.dumps({"mask_store": store}).encode())
                    note("save" + (" + mask store" if store else ""), st, b, {200, 400})  # 400: propagate first
                    if st == 200:
                        with lock:
                            res.saves.append(json.loads(b)["saved"])
                elif r < 0.68:
                    st, b = _request(host, port, "GET", "/api/state", {}, None)
                    note("state", st, b, {200})
                elif r < 0.76:
                    f = rng.randrange(n_frames)
                    path = rng.choice([f"/api/mask/{f}.png", f"/api/overlay/{f}.png", f"/api/frame/{f}.png"])
                    st, b = _request(host, port, "GET", path, {}, None)
                    note("image", st, b, {200})
                elif r < 0.78:
                    kind, data, ok = rng.choice(_RAW)
                    note(kind, _raw(host, port, data), b"", {ok})
                else:
                    name, method, path, headers, body, ok = rng.choice(bad)
                    st, b = _request(host, port, method, path, headers, body)
                    note(name, st, b, ok)
            except (OSError, http.client.HTTPException) as e:
                with lock:
                    res.failures.append(f"client {i}: {e.__class__.__name__}: {e}")

    def reader() -> None:
        """A save is seen whole (its annotation and every alpha frame) or, between two renames, absent."""
        rng = random.Random(seed)
        while time.monotonic() < deadline:
            try:
                st, b = _request(host, port, "GET", f"/files/out/{episode_files}/annotation.json", {}, None)
                if st == 404:
                    res.reads["absent"] += 1
                    continue
                meta = json.loads(b)
                f = rng.randrange(n_frames)
                st2, png = _request(host, port, "GET", f"/files/out/{episode_files}/alpha/{f:05d}.png", {}, None)
                from PIL import Image

                if st2 not in (200, 404):  # a save in between may remove the file (404), never fail it
                    res.reads["error"] += 1
                    res.failures.append(f"reader: alpha frame {f} answered {st2}: {png[:200]!r}")
                    continue
                whole = (st == 200 and meta.get("n_frames") == n_frames and
                         (st2 == 404 or Image.open(io.BytesIO(png)).size == (w, h)))
                res.reads["whole" if whole else "torn"] += 1
                if not whole:
                    res.failures.append(f"reader: saved episode seen half-written ({st}, {st2})")
            except (OSError, ValueError, http.client.HTTPException) as e:
                res.reads["error"] += 1
                res.failures.append(f"reader: {e.__class__.__name__}: {e}")
            time.sleep(0.01)

    t0 = time.monotonic()
    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    threads.append(threading.Thread(target=reader, daemon=True))
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=seconds + 300)
        if t.is_alive():
            res.failures.append(f"{t.name} still running 300 s after the deadline (a request hung)")
    res.seconds = time.monotonic() - t0
    return res


def warm_up(url: str, x: float, y: float, timeout: float = 300) -> None:
    """One point and one finished propagation, so saves succeed from the first second of the load."""
    u = urlparse(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    j = {"Content-Type": "application/json"}
    st, b = _request(host, port, "POST", "/api/points", j, json.dumps({"frame": 0, "layer": "L1", "x": x, "y": y}).encode())
    assert st == 200, b
    st, b = _request(host, port, "POST", "/api/propagate", j, b"{}")
    assert st == 200, b
    job = json.loads(b)["job"]
    deadline = time.monotonic() + timeout
    while job["state"] == "running" and time.monotonic() < deadline:
        time.sleep(0.2)
        job = json.loads(_request(host, port, "GET", f"/api/jobs/{job['id']}", {}, None)[1])
    if job["state"] != "done":
        raise RuntimeError(f"warm-up propagation did not finish: {job}")
