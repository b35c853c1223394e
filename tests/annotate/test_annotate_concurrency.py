"""8 concurrent clients on one annotation server, with malformed, oversized and path-traversal requests mixed in.

Checks: every bad request gets its 4xx (never a 5xx or a dropped connection), no response carries a file
from outside the project folders, a reader never sees half a save, the last save is on disk exactly
(episode folder and mask store), no temporary is left, nothing outside the output folders changed, and
the server keeps serving. ``benchmarks/annotate_load.py`` runs the same driver for a full minute.
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np
from annotate_helpers import Client
from PIL import Image

from afp.annotate.export import to_u8
from afp.annotate.loadtest import run_load, warm_up
from afp.mask_store import MaskStore

SECONDS = float(os.environ.get("AFP_ANNOTATE_LOAD_SECONDS", "8"))


def _tree(root: Path, skip: tuple[Path, ...]) -> dict[str, tuple[int, int]]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not any(s == p or s in p.parents for s in skip):
            st = p.stat()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns)
    return out


def check_final_save(c: Client, out: Path, store: Path, scenario_episode: str) -> None:
    """Propagate, save into both targets, then compare the disk with the session's masks."""
    deadline = time.time() + 300
    while any(j.state == "running" for j in c.app.jobs.values()) and time.time() < deadline:
        time.sleep(0.2)  # a propagation some client started
    if c.app.session.propagation_stale() or not c.app.session.propagated:
        job = c.post("/api/propagate", {})["job"]
        while job["state"] == "running" and time.time() < deadline:
            time.sleep(0.2)
            job = c.get(f"/api/jobs/{job['id']}")
        assert job["state"] == "done", job
    saved = c.post("/api/save", {"mask_store": True})
    assert saved["_status"] == 200, saved
    s = c.app.session
    masks = s.all_masks()
    merged = np.maximum.reduce(list(masks.values()))
    ep = out / scenario_episode
    for i in range(s.source.n_frames):
        alpha = np.asarray(Image.open(ep / "alpha" / f"{i:05d}.png"))
        assert np.array_equal(alpha, to_u8(merged[i])), f"frame {i}: saved alpha differs from the session"
    back = MaskStore(store).read_episode(0)["main"].numpy()
    assert np.allclose(back, merged, atol=1e-3), "mask store episode differs from the last save"
    leftovers = [p for p in list(out.rglob(".*")) + list(store.glob(".*"))
                 if ".tmp" in p.name or ".old-" in p.name or p.name.startswith(".episode_")]
    assert not leftovers, leftovers


def test_eight_clients_editing_saving_and_attacking_at_once(frames_dir: Path, tmp_path: Path) -> None:
    secret = b"SECRET-" + os.urandom(8).hex().encode()
    (frames_dir.parent / "secret.txt").write_bytes(secret)  # beside the source folder
    (tmp_path / "secret.txt").write_bytes(secret)  # beside the output folder
    out, store = tmp_path / "out", tmp_path / "store"
    before = _tree(tmp_path, (out, store))
    c = Client(frames_dir, out, mask_store=store)
    try:
        warm_up(c.url, 48, 36)
        r = run_load(c.url, clients=8, seconds=SECONDS, seed=0, n_frames=16, size=(72, 96),
                     episode_files="kitchen/ep_000", secret=secret, secret_name="secret.txt")
        print(f"{r.total()} requests in {r.seconds:.1f} s, {len(r.saves)} saves, reads {dict(r.reads)}")
        for kind, statuses in r.by_kind().items():
            print(f"  {kind}: {statuses}")
        assert not r.failures, r.failures[:10]
        kinds = {k for k, _ in r.requests}
        assert {"add point", "undo", "state", "image"} <= kinds and r.total() > 40
        assert r.saves, "no save succeeded during the load"
        from afp.annotate.loadtest import _RAW, bad_requests

        assert {b[0] for b in bad_requests("x")} | {raw[0] for raw in _RAW} <= kinds  # each bad request sent
        st = c.get("/api/state")  # still serving
        assert st["_status"] == 200 and st["ok"]
        check_final_save(c, out, store, "kitchen/ep_000")
        status, body, _ = c.raw("/api/frame/0.png")
        assert status == 200 and Image.open(io.BytesIO(body)).size == (96, 72)
    finally:
        c.close()
    assert _tree(tmp_path, (out, store)) == before, "files outside the output folders changed"
