"""The gpu preset's hand-off between this machine and a device machine (afp/demo/gpu.py says why and how).

Here:   python scripts/gpu_demo.py pack runs/demo_gpu          # after `afp demo --preset gpu` stopped
        python scripts/gpu_demo.py unpack runs/demo_gpu DIR... # the files_at folders the calls returned
There (through scripts/gpu_demo.sh): receive | run | fetch NAME | run-one DEMO NAME
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    from afp.errors import UserError

    ap = argparse.ArgumentParser(prog="gpu_demo.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack", help="split what the fine-tunes need into loads under .gpu/ and print the device calls")
    p.add_argument("demo", type=Path)
    p.add_argument("--no-wheels", action="store_true", help="leave the wheels out (a device that has LeRobot)")
    p.add_argument("--budget", type=int, default=480, help="seconds the fine-tunes may take on the device (default 480)")
    p.add_argument("--probe-steps", type=int, default=200, help="steps after which the rate is checked against the budget")
    u = sub.add_parser("unpack", help="put the returned policies into the demo folder and record their stages")
    u.add_argument("demo", type=Path)
    u.add_argument("returned", type=Path, nargs="+")
    sub.add_parser("receive", help="(device) take in the loads that arrived")
    r = sub.add_parser("run", help="(device) run every fine-tune and return the first policy")
    r.add_argument("--device", default=None, help="override the plan's device (cpu: check the hand-off without a GPU)")
    f = sub.add_parser("fetch", help="(device) return one more policy")
    f.add_argument("name")
    o = sub.add_parser("run-one", help="(device) one fine-tune, in its own process")
    o.add_argument("demo", type=Path)
    o.add_argument("name")
    o.add_argument("--device", default=None)
    a = ap.parse_args(argv)
    from afp.demo import gpu

    gpu_dir = Path(os.environ.get("AFP_GPU_DIR", REPO / gpu.GPU_DIR))
    out = Path(os.environ.get("OUT", REPO / gpu.GPU_DIR / "out"))
    try:
        if a.cmd == "pack":
            gpu.pack(a.demo, REPO, wheels=not a.no_wheels, budget_s=a.budget, probe_steps=a.probe_steps)
        elif a.cmd == "unpack":
            gpu.unpack(a.demo, a.returned)
        elif a.cmd == "receive":
            gpu.receive(gpu_dir)
        elif a.cmd == "run":
            t0 = os.environ.get("AFP_CALL_T0")
            gpu.run_device(gpu_dir, out, device=a.device, started=float(t0) if t0 else None)
        elif a.cmd == "fetch":
            gpu.fetch(gpu_dir, a.name, out)
        else:
            gpu.run_one(a.demo, a.name, device=a.device)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
