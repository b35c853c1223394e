"""Fine-tuning throughput of `afp finetune` under torchrun with 2 processes against 1 process, as a ratio.

Both runs train the same tiny ACT (LeRobot's, ResNet-18 backbone, random init) with AFP + PCGrad on afp's
toy dataset, same global batch and seed, gloo on the CPU. Samples/s come from the runs' own log rows
(``log_every=1``: ``wall_s`` is the wall time of one step, data loading included), as the median over the
steps after ``--warmup``; start-up (imports, policy build, process group) is reported apart, as the
difference between the whole command's wall time and the steps'. The one-process run uses
``--threads`` torch threads, each of the 2 processes ``--threads // 2`` (so both use the same cores); a
second one-process run with ``--threads // 2`` threads is the per-core baseline (on a loaded machine a
multi-threaded process suffers most from oversubscription, so both ratios are printed).

    python benchmarks/ddp_throughput.py --steps 12 --batch-size 8

Measured: see docs/distributed.md ("Throughput").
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
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY_ACT = ["policy.dim_model=64", "policy.n_heads=4", "policy.dim_feedforward=128", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]


def run(nproc: int, dataset: Path, out: Path, args: argparse.Namespace, threads: int) -> dict[str, float]:
    sets = [*TINY_ACT, "afp.lam=10", "log_every=1", f"save_every={args.steps}", "log.tensorboard=false"]
    cli = ["-m", "afp.cli.main", "finetune", "--adapter", "act", "--dataset", str(dataset), "-o", str(out),
           "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--no-progress",
           *sum([["--set", s] for s in sets], [])]
    launcher = ([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc)]
                if nproc > 1 else [sys.executable])
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    t0 = time.perf_counter()
    proc = subprocess.run([*launcher, *cli], env=env, cwd=ROOT, capture_output=True, text=True)
    total = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{nproc} process(es) failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines() if x.strip()]
    walls = [r["wall_s"] for r in rows if r["step"] > args.warmup]
    step_s = statistics.median(walls)
    return {"processes": nproc, "threads_each": threads, "median_step_s": step_s,
            "samples_per_s": args.batch_size / step_s, "steps_s": sum(r["wall_s"] for r in rows),
            "startup_s": total - sum(r["wall_s"] for r in rows), "total_s": total,
            "final_action_loss": rows[-1]["action_loss"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=2, help="steps left out of the median")
    ap.add_argument("--batch-size", type=int, default=8, help="the global batch (split over the processes)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads in all (per process: threads // N)")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()

    from afp.toydata import ToySpec, build_toy_dataset

    with tempfile.TemporaryDirectory() as tmp:
        dataset = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))
        half = max(1, args.threads // 2)
        one = run(1, dataset, Path(tmp) / "one", args, args.threads)
        two = run(2, dataset, Path(tmp) / "two", args, half)
        one_half = run(1, dataset, Path(tmp) / "one_half", args, half) if half != args.threads else one
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    for r in (one, one_half, two) if one_half is not one else (one, two):
        print(f"{r['processes']} process(es) x {r['threads_each']} thread(s): {r['samples_per_s']:.2f} samples/s "
              f"(median step {r['median_step_s']:.3f} s), start-up {r['startup_s']:.1f} s, total {r['total_s']:.1f} s")
    ratio = two["samples_per_s"] / one["samples_per_s"]
    print(f"ratio 2 processes / 1 process x {one['threads_each']} threads: {ratio:.2f}x samples/s (steady state); "
          f"end to end {one['total_s'] / two['total_s']:.2f}x")
    ratio_half = two["samples_per_s"] / one_half["samples_per_s"]
    if one_half is not one:
        print(f"ratio 2 processes / 1 process x {one_half['threads_each']} thread(s): {ratio_half:.2f}x samples/s")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at the end; "
          f"steps {args.steps} (median after {args.warmup}), global batch {args.batch_size}, seed 0")
    if args.json:
        args.json.write_text(json.dumps({"one": one, "one_half": one_half, "two": two, "ratio": ratio, "ratio_per_core": ratio_half,
                                          "load": load}, indent=2))


if __name__ == "__main__":
    main()
