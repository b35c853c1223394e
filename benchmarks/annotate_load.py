"""The annotation server under load for a full minute: 8 clients saving, undoing, propagating, plus bad requests.

The same driver as ``tests/annotate/test_annotate_concurrency.py`` (:mod:`afp.annotate.loadtest`), for
longer: a synthetic 16-frame episode, the default backends (random walker, flow), a mask store target.
Prints the request counts by kind and status, the saves, what the reader saw, and every failure (an
unexpected status, a 5xx, a dropped connection, a half-written save, a leaked file); then checks that the
last save is on disk exactly. ``--json`` writes the counts.

    python benchmarks/annotate_load.py [--clients 8] [--seconds 60] [--seed 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

from afp.annotate.export import to_u8
from afp.annotate.launch import LaunchOptions, create_app
from afp.annotate.loadtest import run_load, warm_up
from afp.annotate.server import make_server, url_of
from afp.annotate.synthetic import make_episode, write_frames
from afp.mask_store import MaskStore


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="afp_annotate_load_"))
    src = tmp / "kitchen" / "ep_000"
    write_frames(make_episode(16, (72, 96), seed=0), src)
    secret = b"SECRET-" + os.urandom(8).hex().encode()
    (tmp / "kitchen" / "secret.txt").write_bytes(secret)
    (tmp / "secret.txt").write_bytes(secret)
    out, store = tmp / "out", tmp / "store"
    web = create_app(LaunchOptions(source=src, out=out, mask_store=store))
    server = make_server(web, port=0)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    url = url_of(server)
    warm_up(url, 48, 36)
    r = run_load(url, clients=args.clients, seconds=args.seconds, seed=args.seed, n_frames=16, size=(72, 96),
                 episode_files="kitchen/ep_000", secret=secret, secret_name="secret.txt")
    # the last save is on disk exactly: wait for running jobs, save once more, compare
    while any(j.state == "running" for j in web.jobs.values()):
        time.sleep(0.2)
    s = web.session
    result = s.save(mask_store=True)
    merged = np.maximum.reduce(list(s.all_masks().values()))
    ep = Path(result["folder"])
    exact = all(np.array_equal(np.asarray(Image.open(ep / "alpha" / f"{i:05d}.png")), to_u8(merged[i])) for i in range(16))
    store_ok = bool(np.allclose(MaskStore(store).read_episode(0)["main"].numpy(), merged, atol=1e-3))
    leftovers = [str(p) for p in list(out.rglob(".*")) + list(store.glob(".*"))
                 if ".tmp" in p.name or ".old-" in p.name or p.name.startswith(".episode_")]
    server.shutdown()
    server.server_close()
    bad = {k: v for k, v in r.by_kind().items() if k not in ("add point", "undo", "redo", "propagate", "save",
                                                              "save + mask store", "state", "image")}
    summary = {"clients": args.clients, "seconds": round(r.seconds, 1), "requests": r.total(),
               "requests_per_s": round(r.total() / r.seconds, 1), "bad_requests": sum(sum(v.values()) for v in bad.values()),
               "saves_ok": len(r.saves), "saves_with_mask_store": sum("mask_store" in s for s in r.saves),
               "reader": dict(r.reads), "failures": len(r.failures), "last_save_exact_on_disk": exact,
               "mask_store_matches": store_ok, "temporaries_left": len(leftovers), "seed": args.seed}
    for kind, statuses in r.by_kind().items():
        print(f"{kind:28s} {statuses}")
    for f in r.failures[:20]:
        print("FAILURE:", f)
    print(json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "by_kind": r.by_kind(), "failures": r.failures}, indent=2))
    return 0 if not r.failures and exact and store_ok and not leftovers else 1


if __name__ == "__main__":
    sys.exit(main())
