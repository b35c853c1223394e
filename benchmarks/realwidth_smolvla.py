"""Step time and peak memory of a SmolVLA training step, direct vs AFP, at the published width, batch 1.

The architecture is ``lerobot/smolvla_base``'s (SmolVLM2-500M-Video-Instruct widths: text 960-d, 15 heads /
5 KV heads of 64, MLP 2560; SigLIP 768-d, 12 heads, MLP 3072, 512 px, patch 16, pixel shuffle 4 -> 8x8
tokens per camera; expert 0.75 x width; chunk 50) with random weights, built offline through the adapter's
tiny-build machinery; ``--text-layers`` / ``--vision-layers`` set the depth (published: 16 of the VLM's 32
text layers are used, 12 vision layers). Data: afp's two-camera toy dataset, one sample.

- ``direct``: the policy's own loss (capture off), ``backward``, ``SGD.step``;
- ``afp``: the loss inside ``attention_capture``, ``afp_loss`` on the pooled mask, one-sided PCGrad
  (``afp_backward``, two backward passes), ``SGD.step``.

Each mode runs in its own subprocess (the same script), so its peak RSS (``resource.ru_maxrss``) is its
own; the "step" memory is the peak minus the RSS after the model was built and one batch prepared. Time is
the median of ``--steps`` steps after ``--warmup``. Ratios are AFP / direct from this one run.

    python benchmarks/realwidth_smolvla.py                       # 2 text layers, 1 vision layer
    python benchmarks/realwidth_smolvla.py --text-layers 16 --vision-layers 12 --steps 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

SMOLVLM2_500M = dict(text_hidden=960, text_heads=15, text_kv_heads=5, head_dim=64, text_intermediate=2560,
                     vision_hidden=768, vision_heads=12, vision_intermediate=3072, image_size=512, patch_size=16,
                     scale_factor=4)
SMOLVLA_BASE = dict(chunk_size=50, n_action_steps=50, max_state_dim=32, max_action_dim=32, tokenizer_max_length=48,
                    expert_width_multiplier=0.75, self_attn_every_n_layers=2, attention_mode="cross_attn",
                    resize_imgs_with_padding=(512, 512))


def _rss_mib() -> float:
    """Current resident set size (Linux /proc), MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def run_mode(mode: str, args: argparse.Namespace) -> dict[str, Any]:
    """One mode in this process: build, prepare one batch, time the steps, report memory."""
    from torch.utils.data import default_collate

    from afp import afp_backward, afp_loss, pool_mask_to_grid
    from afp.data import MaskedLeRobotDataset, load_metadata
    from afp.kit import toy_dataset
    from afp.mask_store import mask_feature_key
    from afp_adapters.smolvla.adapter import SmolVLAAdapter

    torch.set_num_threads(args.threads)
    root = toy_dataset(args.workdir)
    meta = load_metadata(str(root))
    adapter = SmolVLAAdapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(meta, {"tiny": {**SMOLVLM2_500M, "text_layers": args.text_layers,
                                                  "vision_layers": args.vision_layers}, **SMOLVLA_BASE})
    policy.train()
    cams = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(str(root), cameras=cams, delta_timestamps=adapter.delta_timestamps(policy, meta),
                              masks="feature")
    raw = default_collate([ds[5]])
    masks = {c: raw[mask_feature_key(c)] for c in cams}
    batch = adapter.preprocess(policy, dict(raw))
    named = adapter.trainable_parameters(policy)
    opt = torch.optim.SGD([p for _, p in named], lr=1e-4)
    n_params = sum(p.numel() for p in policy.parameters())

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        if mode == "direct":
            out = adapter.forward(policy, batch, capture=False)
            out.action_loss.backward()
        else:
            out = adapter.forward(policy, batch, capture=True)
            gl = afp_loss(out.attention, pool_mask_to_grid(masks, out.grid))
            afp_backward(out.action_loss, gl, named, lam=1.0, mode="pcgrad")
        opt.step()

    base_rss = _rss_mib()
    times = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        step()
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    peak = _peak_mib()
    return {"mode": mode, "step_s": statistics.median(times), "peak_rss_mib": peak, "step_mib": peak - base_rss,
            "params": n_params, "trainable": sum(p.numel() for _, p in named)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--text-layers", type=int, default=2)
    ap.add_argument("--vision-layers", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--mode", choices=("direct", "afp"), default=None, help=argparse.SUPPRESS)  # child process
    args = ap.parse_args()
    if args.mode:
        print("RESULT=" + json.dumps(run_mode(args.mode, args)))
        return
    workdir = args.workdir or tempfile.mkdtemp(prefix="afp-realwidth-")
    results = {}
    for mode in ("direct", "afp"):
        cmd = [sys.executable, __file__, "--mode", mode, "--workdir", workdir,
               *[f"--{k.replace('_', '-')}={getattr(args, k)}" for k in ("text_layers", "vision_layers", "steps",
                                                                            "warmup", "threads")]]
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])})
        if proc.returncode != 0:
            sys.exit(f"{mode} run failed:\n{proc.stderr[-3000:]}")
        results[mode] = json.loads(next(line for line in proc.stdout.splitlines() if line.startswith("RESULT="))[7:])
    d, a = results["direct"], results["afp"]
    print(f"SmolVLA at smolvla_base width, {args.text_layers} text / {args.vision_layers} vision layers, batch 1, "
          f"{args.threads} threads; {d['params'] / 1e6:.1f}M parameters ({d['trainable'] / 1e6:.1f}M trainable)")
    print(f"{'mode':<8}{'step s':>10}{'peak RSS MiB':>15}{'step MiB':>11}")
    for r in (d, a):
        print(f"{r['mode']:<8}{r['step_s']:>10.3f}{r['peak_rss_mib']:>15.0f}{r['step_mib']:>11.0f}")
    ratios = {"step_time": a["step_s"] / d["step_s"], "peak_rss": a["peak_rss_mib"] / d["peak_rss_mib"],
              "step_memory": a["step_mib"] / max(d["step_mib"], 1e-9)}
    print("AFP / direct: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results, "ratios": ratios}, indent=2))


if __name__ == "__main__":
    main()
