"""Masker inference speed on this machine: parameters, frames/s at 224 px with T = 5, and where time goes.

    python benchmarks/masker_speed.py                       # reference + small presets, 1 and 2 threads
    python benchmarks/masker_speed.py --presets reference --threads 2 --batch 1 4 --json out.json

Frames/s counts output masks (batch * T frames per forward pass), text embedding excluded (it is cached
per instruction). Per-module times come from forward hooks on the model's top-level parts in the
same passes. The target from the issue is >= 25 frames/s on 2 CPU cores. Seeds are fixed (0); inputs
are random (speed does not depend on content). Numbers on a shared machine vary with its load: the
script prints the 1-minute load average next to its results.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections import defaultdict

import torch
import torch.nn.functional as F

from afp.masker.config import preset
from afp.masker.model import AFPMasker, count_parameters

PARTS = ("backbone", "input_proj", "encoder", "decoder", "head")


def _time_parts(model: AFPMasker) -> tuple[dict[str, list[float]], list]:
    """Attach hooks that accumulate wall time per top-level part."""
    times: dict[str, list[float]] = defaultdict(list)
    starts: dict[str, float] = {}
    handles = []
    for name in PARTS:
        mod = getattr(model, name)
        if isinstance(mod, torch.nn.ModuleDict):  # input_proj: one hook pair per level, summed
            for key, sub in mod.items():
                handles += _hook(sub, name, times, starts, f"{name}.{key}")
        else:
            handles += _hook(mod, name, times, starts, name)
    return times, handles


def _hook(mod, part, times, starts, key):
    def pre(_m, _i):
        starts[key] = time.perf_counter()

    def post(_m, _i, _o):
        times[part].append(time.perf_counter() - starts[key])

    return [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]


def gflops_per_frame(model: AFPMasker, size: int, t: int) -> dict[str, float]:
    """Matmul/conv GFLOPs per frame of each top-level part (torch's FlopCounterMode; load-independent)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False, depth=3)
    with torch.enable_grad(), counter:  # the counter's module tracker needs autograd nodes
        model(torch.rand(1, t, 3, size, size), F.normalize(torch.randn(1, model.config.text_dim), dim=-1))
    counts = counter.get_flop_counts()
    out = {}
    for part in PARTS:
        key = f"AFPMasker.{part}"
        if key in counts:
            out[part] = sum(counts[key].values()) / 1e9 / t
        else:  # a ModuleDict is never called itself: add up its children
            kids = [k for k in counts if k.startswith(key + ".") and k.count(".") == key.count(".") + 1]
            out[part] = sum(sum(counts[k].values()) for k in kids) / 1e9 / t
    out["total"] = sum(counts.get("Global", {}).values()) / 1e9 / t
    return out


@torch.no_grad()
def measure(name: str, batch: int, threads: int, size: int, t: int, repeats: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = preset(name, text_dim=384, num_frames=t, backbone_pretrained=False)
    model = AFPMasker(cfg).eval()
    frames = torch.rand(batch, t, 3, size, size)
    text = F.normalize(torch.randn(batch, 384), dim=-1)
    for _ in range(2):  # warm-up: oneDNN builds its kernels on the first passes
        model(frames, text)
    times, handles = _time_parts(model)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model(frames, text)
        walls.append(time.perf_counter() - t0)
    for h in handles:
        h.remove()
    wall = statistics.median(walls)
    flops = gflops_per_frame(model, size, t)
    parts = {k: sum(v) / repeats for k, v in times.items()}
    parts["rest (scores, upsample)"] = max(0.0, wall - sum(parts.values()))
    return {
        "preset": name, "batch": batch, "threads": threads, "size": size, "T": t,
        "params_without_text_encoder": count_parameters(model),
        "sec_per_pass_median": wall, "sec_per_pass_all": walls,
        "frames_per_s": batch * t / wall, "parts_sec": parts, "gflops_per_frame": flops,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["reference", "small"])
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 4])
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="write all results here")
    args = ap.parse_args()

    results = []
    print(f"masker speed, {args.size}x{args.size} px, T={args.frames}, torch {torch.__version__}, "
          f"{os.cpu_count()} CPUs, load average at start {os.getloadavg()[0]:.2f}")
    for name in args.presets:
        for threads in args.threads:
            for batch in args.batch:
                r = measure(name, batch, threads, args.size, args.frames, args.repeats)
                r["load_avg_1min"] = os.getloadavg()[0]
                results.append(r)
                parts = ", ".join(f"{k} {v * 1000:.0f} ms ({100 * v / r['sec_per_pass_median']:.0f}%)"
                                  for k, v in r["parts_sec"].items())
                print(f"{name:9s} params {r['params_without_text_encoder'] / 1e6:5.2f}M  threads {threads}  batch {batch}: "
                      f"{r['frames_per_s']:6.1f} frames/s ({r['frames_per_s'] / 25:.2f}x the 25 fps target; "
                      f"{r['sec_per_pass_median'] * 1000:.0f} ms per pass of {batch * args.frames} frames; "
                      f"load {r['load_avg_1min']:.2f})")
                print(f"          per pass: {parts}")
                fl = r["gflops_per_frame"]
                print(f"          GFLOPs per frame: {fl['total']:.2f} (" + ", ".join(f"{k} {fl[k]:.2f}" for k in PARTS) + ")",
                      flush=True)
                if args.json:  # after every result, so a long run that is stopped keeps what it measured
                    with open(args.json, "w") as f:
                        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
