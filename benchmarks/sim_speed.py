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


def _steps_per_s(env, task, steps: int, seed: int, render=None, setting: str = "ood") -> tuple[float, float]:
    """(steps per wall-clock second, steps per CPU second of this process).

    Both are reported because a shared machine's wall clock measures the neighbours too; CPU time
    (all threads, so llvmpipe's render threads count) is what the simulation itself costs.
    """
    from afp.sim.experts import Sim

    env.afp_reset(seed, setting)
    sim = Sim(env)
    expert = task.expert_factory(sim)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        env.step(expert.act(sim))
        if render is not None:
            render()
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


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
    res["cameras_off_id_steps_per_s"], res["cameras_off_id_steps_per_cpu_s"] = _steps_per_s(env, task, args.steps, args.seed, setting="id")
    res["cameras_off_steps_per_s"], res["cameras_off_steps_per_cpu_s"] = _steps_per_s(env, task, args.steps, args.seed)

    env.afp_reset(args.seed, "ood")
    renderer = SceneRenderer(env.sim.model._model, args.size, args.size)
    data = env.sim.data._data
    res["rgb_2cam_steps_per_s"], res["rgb_2cam_steps_per_cpu_s"] = _steps_per_s(
        env, task, args.steps, args.seed, lambda: [renderer.render(data, c, segmentation=False) for c in cams]
    )
    lut = geom_relevance_lut(env.sim.model._model, task.mask_prefixes)

    def rgb_seg_mask():
        for c in cams:
            f = renderer.render(data, c, segmentation=True)
            soft_mask(f.geom, lut)

    res["rgb_seg_mask_2cam_steps_per_s"], res["rgb_seg_mask_2cam_steps_per_cpu_s"] = _steps_per_s(env, task, args.steps, args.seed, rgb_seg_mask)
    renderer.close()
    env.close()
    base, cbase = res["cameras_off_steps_per_s"], res["cameras_off_steps_per_cpu_s"]
    for k in ("rgb_2cam", "rgb_seg_mask_2cam"):
        res[f"{k}_ratio"] = res[f"{k}_steps_per_s"] / base
        res[f"{k}_cpu_ratio"] = res[f"{k}_steps_per_cpu_s"] / cbase

    tmp = Path(tempfile.mkdtemp(prefix="afp_sim_speed_"))
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        rep = collect(CollectConfig(task.name, args.collect_episodes, "ood", cams, args.size, seed=args.seed), tmp / "ds", workers=args.workers)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        res["collect_episodes_per_min"] = rep.episodes / dt * 60
        res["collect_frames_per_s"] = rep.frames / dt
        if args.workers <= 1:  # with worker processes this process's CPU time is not the work done
            res["collect_episodes_per_cpu_min"] = rep.episodes / dc * 60
        res["collect_failures"] = rep.failures
        res["collect_workers"] = args.workers
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"afp sim speed: task {task.name}, {args.size} px, scene seed {args.seed}, {args.steps} steps per figure (wall | per CPU second)")
    print(f"  cameras off, ID                {res['cameras_off_id_steps_per_s']:8.1f} | {res['cameras_off_id_steps_per_cpu_s']:8.1f} steps/s")
    print(f"  cameras off, OOD (baseline)    {base:8.1f} | {cbase:8.1f} steps/s")
    for k, label in (("rgb_2cam", "2 cameras RGB (OOD)"), ("rgb_seg_mask_2cam", "2 cameras RGB + seg + masks")):
        print(f"  {label:<30} {res[f'{k}_steps_per_s']:8.1f} | {res[f'{k}_steps_per_cpu_s']:8.1f} steps/s  "
              f"({res[f'{k}_ratio']:.2f}x | {res[f'{k}_cpu_ratio']:.2f}x cameras off)")
    cpu = f", {res['collect_episodes_per_cpu_min']:.2f} per CPU minute" if "collect_episodes_per_cpu_min" in res else ""
    print(f"  collect (OOD, {args.workers} worker(s))      {res['collect_episodes_per_min']:8.2f} episodes/min{cpu} "
          f"({res['collect_frames_per_s']:.1f} frames/s, incl. dataset writing; {res['collect_failures']} expert failures)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
