"""Fault campaign for `afp finetune`: SIGKILL at random moments, then resume; the result must not change.

One uninterrupted reference run, then ``--kills`` runs of the real CLI (ACT adapter, toy dataset), each
SIGKILLed at a uniformly random moment of its expected wall time (``save_every=1``, so many kills land inside a
checkpoint save; ``--in-save`` of them are aimed: killed the moment a ``.tmp_step_*`` folder appears, after a
random number of completed saves), then continued: ``--resume`` when the run left a checkpoint, a plain rerun otherwise. Every
case must end with trainable weights bit-identical to the reference and no temporary folder left. Prints
one line per case and the counts; ``--json`` writes them.

    python benchmarks/fault_campaign.py [--kills 20] [--in-save 0.5] [--steps 4] [--seed 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from afp.checkpoint import has_checkpoints
from afp.toydata import ToySpec, build_toy_dataset

REPO = Path(__file__).resolve().parents[1]
TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4", "afp.lam=10", "log_every=1", "save_every=1"]


def cli(dataset: Path, out: Path, steps: int, *extra: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "afp.cli.main", "finetune", "--adapter", "act", "--dataset", str(dataset),
            "-o", str(out), "--steps", str(steps), "--batch-size", "2", "--no-progress",
            *sum([["--set", s] for s in TINY_ACT], []), *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)


def final_weights(out: Path, steps: int) -> dict[str, torch.Tensor]:
    return load_file(str(out / "checkpoints" / f"step_{steps:08d}" / "trainable.safetensors"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--in-save", type=float, default=0.5, help="fraction of kills aimed inside a checkpoint save")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rnd = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="afp_fault_campaign_"))
    dataset = build_toy_dataset(work / "toy", ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))

    t0 = time.perf_counter()
    ref = work / "reference"
    assert cli(dataset, ref, args.steps).wait() == 0, "reference run failed"
    wall = time.perf_counter() - t0
    reference = final_weights(ref, args.steps)
    print(f"reference: {args.steps} steps in {wall:.1f} s")

    cases = []
    for i in range(args.kills):
        out = work / f"case{i:02d}"
        ckpts = out / "checkpoints"
        aimed = rnd.random() < args.in_save
        at = rnd.uniform(0.0, 0.9 * wall)
        nth_save = rnd.randrange(args.steps)  # kill inside the save of step nth_save + 1
        proc = cli(dataset, out, args.steps)
        start = time.perf_counter()

        def saving() -> bool:
            try:
                return any(p.name.startswith(f".tmp_step_{nth_save + 1:08d}") for p in ckpts.iterdir())
            except FileNotFoundError:
                return False

        while proc.poll() is None and not (saving() if aimed else time.perf_counter() - start >= at):
            time.sleep(0.002)
        in_save = saving()
        at = time.perf_counter() - start
        finished = proc.poll() is not None
        if not finished:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        stale = sorted(p.name for p in ckpts.iterdir() if p.name.startswith(".")) if ckpts.is_dir() else []
        steps_before = len([ln for ln in (out / "log.jsonl").read_text().splitlines()]) if (out / "log.jsonl").exists() else 0
        resumed = has_checkpoints(out)
        rc = cli(dataset, out, args.steps, *(["--resume"] if resumed else [])).wait() if not finished else 0
        ok = rc == 0 and (out / "policy").is_dir()
        identical = ok and all(torch.equal(reference[k], v) for k, v in final_weights(out, args.steps).items())
        left = sorted(p.name for p in ckpts.iterdir() if p.name.startswith(".")) if ckpts.is_dir() else []
        case = {"case": i, "aimed_at_save": aimed, "kill_at_s": round(at, 2), "finished_before_kill": finished, "inside_save": in_save,
                "logged_steps_at_kill": steps_before, "stale_after_kill": stale, "resumed": resumed, "rc": rc,
                "bit_identical": identical, "stale_at_end": left}
        cases.append(case)
        print(json.dumps(case))
    killed = [c for c in cases if not c["finished_before_kill"]]
    summary = {
        "kills": len(killed), "inside_checkpoint_save": sum(c["inside_save"] for c in killed),
        "left_stale_temp_at_kill": sum(bool(c["stale_after_kill"]) for c in killed),
        "before_first_checkpoint": sum(not c["resumed"] for c in killed),
        "bit_identical": sum(c["bit_identical"] for c in killed),
        "stale_temp_at_end": sum(bool(c["stale_at_end"]) for c in killed),
        "finished_before_kill": len(cases) - len(killed),
    }
    print(json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "cases": cases, "reference_wall_s": wall}, indent=2))


if __name__ == "__main__":
    main()
