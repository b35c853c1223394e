"""Simulation speed: env steps/s with cameras off, with 2 cameras (RGB), with 2 cameras + segmentation
masks, and `afp sim collect` throughput in episodes/min. Ratios are against the cameras-off baseline
measured in the same run.

    python benchmarks/sim_speed.py --task stack --size 128 --steps 200 --collect-episodes 3
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _steps_per_s(env, task, steps: int, seed: int, render=None) -> float:
    from afp.sim.experts import Sim

    env.afp_reset(seed, "ood")
    sim = Sim(env)
    expert = task.expert_factory(sim)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(expert.act(sim))
        if render is not None:
            render()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="stack")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--collect-episodes", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    from afp.sim.collect import CollectConfig, collect
    from afp.sim.episode import make_env
    from afp.sim.masks import geom_relevance_lut, soft_mask
    from afp.sim.render import SceneRenderer
    from afp.sim.tasks import get_task

    task = get_task(args.task)
    cams = ("agentview", "robot0_eye_in_hand")
    env = make_env(task)
    res: dict[str, float] = {}
    res["cameras_off_steps_per_s"] = _steps_per_s(env, task, args.steps, args.seed)

    env.afp_reset(args.seed, "ood")
    renderer = SceneRenderer(env.sim.model._model, args.size, args.size)
    data = env.sim.data._data
    res["rgb_2cam_steps_per_s"] = _steps_per_s(env, task, args.steps, args.seed, lambda: [renderer.render(data, c, segmentation=False) for c in cams])
    lut = geom_relevance_lut(env.sim.model._model, task.mask_prefixes)

    def rgb_seg_mask():
        for c in cams:
            f = renderer.render(data, c, segmentation=True)
            soft_mask(f.geom, lut)

    res["rgb_seg_mask_2cam_steps_per_s"] = _steps_per_s(env, task, args.steps, args.seed, rgb_seg_mask)
    renderer.close()
    env.close()
    base = res["cameras_off_steps_per_s"]
    res["rgb_2cam_ratio"] = res["rgb_2cam_steps_per_s"] / base
    res["rgb_seg_mask_2cam_ratio"] = res["rgb_seg_mask_2cam_steps_per_s"] / base

    tmp = Path(tempfile.mkdtemp(prefix="afp_sim_speed_"))
    try:
        t0 = time.perf_counter()
        rep = collect(CollectConfig(task.name, args.collect_episodes, "ood", cams, args.size, seed=args.seed), tmp / "ds", workers=args.workers)
        dt = time.perf_counter() - t0
        res["collect_episodes_per_min"] = rep.episodes / dt * 60
        res["collect_frames_per_s"] = rep.frames / dt
        res["collect_failures"] = rep.failures
        res["collect_workers"] = args.workers
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"afp sim speed: task {task.name}, {args.size} px, OOD scene seed {args.seed}, {args.steps} steps per figure")
    print(f"  cameras off                    {base:8.1f} steps/s")
    print(f"  2 cameras RGB                  {res['rgb_2cam_steps_per_s']:8.1f} steps/s  ({res['rgb_2cam_ratio']:.2f}x cameras off)")
    print(f"  2 cameras RGB + seg + masks    {res['rgb_seg_mask_2cam_steps_per_s']:8.1f} steps/s  ({res['rgb_seg_mask_2cam_ratio']:.2f}x cameras off)")
    print(f"  collect (OOD, {args.workers} worker(s))      {res['collect_episodes_per_min']:8.2f} episodes/min ({res['collect_frames_per_s']:.1f} frames/s, incl. dataset writing)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
