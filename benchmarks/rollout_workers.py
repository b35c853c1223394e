"""Rollout throughput of `afp sim eval --workers 2` against `--workers 1`, in one run, as a ratio.

Both runs roll out the same saved policy over the same episode seeds (the per-episode results are
checked equal). Reported per run: episodes/s end to end (worker start, policy load and simulator
build included: what a user waits for) and episodes/s in steady state (from the moment every worker
has finished its first episode to the last episode). The fork server that the workers fork from is started before the timed runs
(it starts once per session), so the workers=2 time does not include that one-off import.

    MUJOCO_GL=egl python benchmarks/rollout_workers.py --episodes 6 --horizon 30
    MUJOCO_GL=egl python benchmarks/rollout_workers.py --policy runs/act/policy --task lift_cue

Without ``--policy`` a randomly initialised small ACT (LeRobot's, default ResNet-18 backbone at the
chosen image size) is saved to a temporary folder: it exercises the same code and costs as a
trained one of that size, though it never succeeds at the task.

Measured 2026-12-16 (``--episodes 8 --horizon 30``, lift ID, 64 px, two cameras, random ACT) on this
project's 2-core CPU VM (no GPU; MuJoCo rendering offscreen through EGL on the CPU), shared with other
jobs (load average ~6-7 during the run, so the absolute rates are low and noisy): workers=1 0.160
episodes/s end to end (0.180 steady), workers=2 0.206 end to end (0.326 steady): **1.29x end to end,
1.82x in steady state**; the per-episode results were equal. The serial run uses torch's default 2
threads, each worker 1. A worker's start (fork, policy load, simulator build) took ~10 s here, so short
evaluations gain less than long ones.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def tiny_act(path: Path, size: int, cameras: tuple[str, ...]) -> Path:
    import numpy as np
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, size, size)) for c in cameras}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    cfg = ACTConfig(input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
                    chunk_size=10, n_action_steps=10, dim_model=64, n_heads=4, dim_feedforward=128,
                    n_encoder_layers=1, n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None,
                    device="cpu")
    stats = {f"observation.images.{c}": {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.25)} for c in cameras}
    stats["observation.state"] = {"mean": np.zeros(9), "std": np.ones(9)}
    stats["action"] = {"mean": np.zeros(7), "std": np.full(7, 0.5)}
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


def timed_eval(policy: Path, args: argparse.Namespace, workers: int, out: Path) -> dict:
    from afp.sim.evaluate import evaluate_policy

    done: list[float] = []
    t0 = time.perf_counter()
    rep = evaluate_policy(policy, args.task, args.setting, args.episodes, args.seed, out, workers=workers,
                          horizon=args.horizon, on_rollout=lambda r: done.append(time.perf_counter()))
    wall = time.perf_counter() - t0
    # Steady state: once every worker has delivered its first episode (all are then past start-up).
    k = min(workers, len(done))
    steady = (len(done) - k) / (done[-1] - done[k - 1]) if len(done) > k and done[-1] > done[k - 1] else float("nan")
    return {"workers": workers, "episodes": rep.episodes, "steps": sum(r.steps for r in rep.rollouts),
            "wall_s": wall, "episodes_per_s": rep.episodes / wall, "steady_episodes_per_s": steady,
            "first_result_s": done[0] - t0, "rollouts": [(r.seed, r.success, r.steps) for r in rep.rollouts]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, default=None, help="Saved LeRobot policy (default: a small random ACT).")
    ap.add_argument("--task", default="lift")
    ap.add_argument("--setting", default="id")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--size", type=int, default=64, help="Image size of the random ACT.")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", type=Path, default=None, help="Also write the results here.")
    args = ap.parse_args()

    import torch

    from afp.sim.evaluate import map_in_workers

    tmp = Path(tempfile.mkdtemp(prefix="afp_rollout_bench_"))
    policy = args.policy or tiny_act(tmp / "act", args.size, ("agentview", "robot0_eye_in_hand"))
    map_in_workers(int, [("0",)], 1)  # start the fork server (a one-off per session) outside the timings
    runs = {w: timed_eval(policy, args, w, tmp / f"w{w}") for w in (1, 2)}
    same = runs[1]["rollouts"] == runs[2]["rollouts"]
    load = os.getloadavg()
    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads_serial": torch.get_num_threads(),
                    "loadavg_1_5_15_after": load},
        "config": {k: str(v) for k, v in vars(args).items()},
        "runs": runs, "same_per_episode_results": same,
        "ratio_end_to_end": runs[2]["episodes_per_s"] / runs[1]["episodes_per_s"],
        "ratio_steady": runs[2]["steady_episodes_per_s"] / runs[1]["steady_episodes_per_s"],
    }
    for w, r in runs.items():
        print(f"workers={w}: {r['episodes']} episodes ({r['steps']} steps) in {r['wall_s']:.1f}s = {r['episodes_per_s']:.3f} "
              f"episodes/s end to end; first result after {r['first_result_s']:.1f}s; steady {r['steady_episodes_per_s']:.3f} episodes/s")
    print(f"ratio workers 2 / 1: {result['ratio_end_to_end']:.2f}x end to end, {result['ratio_steady']:.2f}x steady state; "
          f"per-episode results equal: {same}; {os.cpu_count()} CPUs, load average after {load[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
