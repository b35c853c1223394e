"""Step time and peak memory of direct fine-tuning vs AFP weighted vs AFP + PCGrad, for one adapter.

All three modes run in the same process on the same batches, interleaved round-robin so that machine noise
hits them alike; the script prints medians and the ratios against direct fine-tuning. Peak memory is the
CPU resident-set peak above its level at the start of the step, sampled every millisecond or CUDA's peak allocation.

    python benchmarks/step_overhead.py --adapter act [--steps 20] [--size 64] [--batch-size 8]
Targets (issue 2): weighted <= 1.15x, PCGrad <= 1.6x direct.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import default_collate

import afp
from afp.data import MaskedLeRobotDataset, load_metadata
from afp.mask_store import mask_feature_key
from afp.toydata import ToySpec, build_toy_dataset

# Offline tiny builds of the real architectures (no hub here); pass --policy '{}' JSON to change sizes.
TINY: dict[str, dict] = {
    "act": {},
    "smolvla": {"tiny": True},
    "pi05": {"tiny": True},
    "fastwam": {"tiny": True},
    "openvla": {},
    "motus": {"tiny": True},
}


def _rss_bytes() -> int:
    with open(f"/proc/{os.getpid()}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _PeakRSS:
    """Samples the process's resident set every millisecond while a step runs (CPU peak memory)."""

    def __init__(self) -> None:
        import threading

        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.001)

    def __enter__(self) -> "_PeakRSS":
        self.base = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def run_step(adapter, policy, raw, params, mode: str, lam: float) -> None:
    masks = {c: raw[mask_feature_key(c)] for c in adapter.camera_keys(policy)}
    batch = adapter.preprocess(policy, raw)
    out = adapter.forward(policy, batch, capture=mode != "direct")
    if mode == "direct":
        out.action_loss.backward()
    else:
        w = afp.pool_mask_to_grid(masks, out.grid).to(out.attention.device)
        afp.afp_backward(out.action_loss, afp.afp_loss(out.attention, w), params, lam=lam, mode=mode)
    for _, p in params:
        p.grad = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--adapter", default="act")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per mode")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--policy", default="{}", help="JSON policy overrides (e.g. tiny builds)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (1 is the stable choice on a shared machine: OpenMP spinning under "
                         "contention makes 2-thread timings swing by 10x)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=2, frames=args.batch_size * 2, size=args.size))
        adapter = afp.get_adapter(args.adapter)
        meta = load_metadata(str(root))
        overrides = {**TINY.get(args.adapter, {}), **json.loads(args.policy)}
        policy = adapter.build_policy(meta, overrides).to(args.device).train()
        ds = MaskedLeRobotDataset(str(root), cameras=adapter.camera_keys(policy),
                                  delta_timestamps=adapter.delta_timestamps(policy, meta))
        raw = default_collate([ds[i] for i in range(args.batch_size)])
    params = adapter.trainable_parameters(policy)
    modes = ["direct", "weighted", "pcgrad"]
    times: dict[str, list[float]] = {m: [] for m in modes}
    mem: dict[str, list[int]] = {m: [] for m in modes}
    cuda = args.device.startswith("cuda")
    for i in range(args.warmup + args.steps):
        for m in modes:  # round-robin: noise hits every mode alike
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
                t0 = time.perf_counter()
                run_step(adapter, policy, raw, params, m, lam=1.0)
                torch.cuda.synchronize()
                dt = time.perf_counter() - t0
                peak = torch.cuda.max_memory_allocated() - base
            else:
                with _PeakRSS() as rss:
                    t0 = time.perf_counter()
                    run_step(adapter, policy, raw, params, m, lam=1.0)
                    dt = time.perf_counter() - t0
                peak = max(0, rss.peak - rss.base)
            if i >= args.warmup:
                times[m].append(dt)
                mem[m].append(peak)
    med = {m: statistics.median(times[m]) for m in modes}
    res = {
        "adapter": args.adapter, "device": args.device, "batch_size": args.batch_size, "size": args.size,
        "steps": args.steps, "threads": torch.get_num_threads(),
        "median_step_s": med,
        "ratio_weighted": med["weighted"] / med["direct"],
        "ratio_pcgrad": med["pcgrad"] / med["direct"],
        "peak_mem_bytes": {m: max(mem[m]) for m in modes},
    }
    print(f"adapter={args.adapter} device={args.device} batch={args.batch_size} image={args.size}px "
          f"threads={torch.get_num_threads()} steps/mode={args.steps}")
    for m in modes:
        print(f"  {m:9s} median {med[m] * 1000:8.1f} ms   peak mem +{max(mem[m]) / 2**20:7.1f} MiB")
    print(f"ratio weighted/direct = {res['ratio_weighted']:.3f}  (target <= 1.15)")
    print(f"ratio pcgrad/direct   = {res['ratio_pcgrad']:.3f}  (target <= 1.6)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
