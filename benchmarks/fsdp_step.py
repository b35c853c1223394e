"""Step time of `afp finetune --set fsdp=true` (FSDP2) against the replicated path, 2 processes, in one run.

Both runs are the real CLI under ``torchrun --standalone --nproc-per-node 2`` (gloo on the CPU, NCCL with
``--device cuda``) on the same toy dataset, tiny ACT, global batch and seed, with one-sided PCGrad
(``afp.mode=pcgrad``) unless ``--mode`` says otherwise. The step time is the trainer's own
``step_time`` (forward + backward passes + communication + optimiser step, loader excluded), averaged
over the steps after ``--warmup``; the runs alternate ``--repeats`` times so machine-load drifts hit both.
The two runs' final policies are also compared (plain SGD, so they should agree to float tolerance).

    OMP_NUM_THREADS=1 python benchmarks/fsdp_step.py --steps 8 --repeats 2
    python benchmarks/fsdp_step.py --device cuda --dim-model 512 --steps 20   # one GPU per process

Measured 2026-12-23 on this project's 2-core CPU VM (no GPU), shared with other jobs (load average 20-24,
so the absolute times are inflated and noisy), defaults (tiny ACT dim_model=64, 2+2 layers, global batch 4,
PCGrad): ``--steps 6 --warmup 2 --repeats 1``: replicated 4.43 s/step, FSDP 6.93 s/step, **1.57x**, final
weights within 1.3e-7. An earlier run with AdamW (8 timed steps) gave 1.35x (4.99 vs 6.76 s). See
docs/distributed.md ("FSDP2: what it costs").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(dataset: Path, out: Path, args: argparse.Namespace, fsdp: bool) -> list[float]:
    sets = [f"policy.dim_model={args.dim_model}", "policy.n_heads=4", f"policy.dim_feedforward={2 * args.dim_model}",
            "policy.n_encoder_layers=2", "policy.n_decoder_layers=2", "policy.chunk_size=1", "policy.n_action_steps=1",
            "policy.dropout=0", f"afp.mode={args.mode}", "afp.lam=1", "log_every=1", f"save_every={args.steps}",
            f"fsdp={'true' if fsdp else 'false'}",
            # SGD as in the tests: its update is linear in the gradient, so the weight comparison below shows
            # rounding (Adam's first steps move near-zero-gradient entries by about +-lr whatever their sign noise).
            "optim.name=sgd", "optim.momentum=0", "optim.lr=0.01", "optim.weight_decay=0"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "afp.cli.main",
           "finetune", "--adapter", "act", "--dataset", str(dataset), "-o", str(out), "--steps", str(args.steps),
           "--batch-size", str(args.batch_size), "--device", args.device, "--no-progress",
           *sum([["--set", s] for s in sets], [])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"run failed ({'fsdp' if fsdp else 'replicated'}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    return [r["step_time"] for r in rows if r["step"] > args.warmup]


def max_diff(a: Path, b: Path) -> float:
    from safetensors.torch import load_file

    x, y = load_file(str(a / "policy" / "model.safetensors")), load_file(str(b / "policy" / "model.safetensors"))
    return max(float((x[k].float() - y[k].float()).abs().max()) for k in x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2, help="leading steps left out of the mean")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=4, help="global batch")
    ap.add_argument("--dim-model", type=int, default=64)
    ap.add_argument("--mode", default="pcgrad", choices=["pcgrad", "weighted", "off"])
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    from afp.toydata import ToySpec, build_toy_dataset

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        dataset = build_toy_dataset(work / "toy", ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))
        times: dict[str, list[float]] = {"replicated": [], "fsdp": []}
        diffs = []
        for r in range(args.repeats):
            outs = {}
            for name in ("replicated", "fsdp"):
                outs[name] = work / f"{name}{r}"
                times[name] += run(dataset, outs[name], args, fsdp=name == "fsdp")
            diffs.append(max_diff(outs["replicated"], outs["fsdp"]))
        rep, fs = statistics.mean(times["replicated"]), statistics.mean(times["fsdp"])
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, device {args.device}, "
              f"load {os.getloadavg()[0]:.1f}")
        print(f"tiny ACT dim_model={args.dim_model}, global batch {args.batch_size}, mode {args.mode}, 2 processes, "
              f"{len(times['fsdp'])} timed steps each")
        for name, ts in times.items():
            print(f"  {name:10s} step {statistics.mean(ts) * 1000:8.1f} ms (median {statistics.median(ts) * 1000:.1f}, "
                  f"stdev {statistics.stdev(ts) * 1000 if len(ts) > 1 else 0:.1f})")
        print(f"  fsdp / replicated step time: {fs / rep:.2f}x; max |w_fsdp - w_replicated| = {max(diffs):.2e}")


if __name__ == "__main__":
    main()
