"""Samples/s of the fine-tuning loader with masks from a mask store vs the LeRobot dataset alone.

Both read the same random batches (``StepBatches``: the trainer's seeded permutation), interleaved batch by
batch so machine noise hits them alike, in one process with one torch thread (as a loader worker runs).
``whole-episode`` is the store as it was before per-frame reads (load and convert the whole episode file
whenever the episode changes, one episode cached), for reference.

    python benchmarks/loader_masks.py [--dataset DIR_WITH_afp_masks] [--size 128] [--episodes 24] [--frames 40]
                                      [--mask-hw 480 640]

``--mask-hw`` rewrites the store with masks resized to that size (a real camera's resolution: the file
and per-frame read sizes of a real dataset's store) while the images stay small.
Target (issue 15): masks / alone >= 0.9.

Measured 2026-12-16 on the shared 2-core CPU box (no GPU, loaded by other jobs), toy dataset with 2 cameras:
- 12 episodes x 30 frames, 128 px images and masks, 20 batches of 8: alone 41.4, masks 41.2, whole-episode
  39.6 samples/s: ratio 0.995 (whole-episode 0.957);
- 16 episodes x 60 frames, 128 px images, masks at 480x640 (``--mask-hw 480 640``), 40 batches of 8:
  alone 17.3, masks 15.7, whole-episode 4.1 samples/s: ratio 0.909 (whole-episode 0.235).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from afp.data import MaskedLeRobotDataset, StepBatches
from afp.mask_store import MaskStore, camera_short_name
from afp.toydata import ToySpec, build_toy_dataset


class WholeEpisodeStore(MaskStore):
    """The previous reader: the whole episode file loaded and converted per episode change (one cached)."""

    _cache: tuple[int, dict[str, torch.Tensor]] | None = None

    def get(self, episode: int, frame: int, camera: str) -> torch.Tensor:
        if self._cache is None or self._cache[0] != episode:
            data = {k: v.float() for k, v in load_file(str(self.episode_path(episode))).items()}
            self._cache = (episode, data)
        return self._cache[1][camera_short_name(camera)][int(frame)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="a LeRobot v3 folder with an afp_masks store (default: build a toy one)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--chunk", type=int, default=10, help="action chunk read per sample (ACT-style delta timestamps)")
    ap.add_argument("--mask-hw", type=int, nargs=2, metavar=("H", "W"), help="resize the stored masks to H x W")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()
    torch.set_num_threads(1)

    tmp = None
    root = args.dataset
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="afp_loader_bench_")
        root = Path(tmp.name) / "toy"
        t0 = time.perf_counter()
        build_toy_dataset(root, ToySpec(episodes=args.episodes, frames=args.frames, size=args.size, masks="store"))
        print(f"built toy dataset: {args.episodes} episodes x {args.frames} frames, 2 cameras at {args.size} px "
              f"({time.perf_counter() - t0:.1f} s)")
    store_path = root / "afp_masks"
    store = MaskStore(store_path)
    if args.mask_hw:
        big = MaskStore(root / "afp_masks_big", create=True)
        for ep in store.episodes():
            masks = store.read_episode(ep)
            big.write_episode(ep, {c: torch.nn.functional.interpolate(m[:, None], size=tuple(args.mask_hw))[:, 0]
                                   for c, m in masks.items()})
        store_path, store = big.root, big
    cameras = [f"observation.images.{c}" for c in store.cameras]
    fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    delta = {"action": [i / fps for i in range(args.chunk)]} if args.chunk > 1 else None

    def make(masks: str) -> MaskedLeRobotDataset:
        return MaskedLeRobotDataset(str(root), cameras=cameras, delta_timestamps=delta, masks=masks,
                                    require_masks=masks != "none")

    alone, with_masks, whole = make("none"), make(str(store_path)), make(str(store_path))
    whole.source = WholeEpisodeStore(store_path)
    variants = {"alone": alone, "masks": with_masks, "whole-episode": whole}
    batches = {k: StepBatches(ds, batch_size=args.batch_size, seed=0, first_step=0, last_step=args.batches)
               for k, ds in variants.items()}
    for b in batches.values():  # warm-up: file handles, page cache, parquet
        b[0]
    times: dict[str, list[float]] = {k: [] for k in variants}
    for step in range(args.batches):
        for k, b in batches.items():
            t0 = time.perf_counter()
            b[step]
            times[k].append(time.perf_counter() - t0)
    rate = {k: args.batch_size / statistics.median(v) for k, v in times.items()}
    shape = next(iter(store.cameras.values()))
    print(f"{len(alone)} frames, {len(cameras)} cameras, masks {shape[0]}x{shape[1]} float16, batch {args.batch_size}, "
          f"{args.batches} random batches each, median batch time")
    for k, r in rate.items():
        print(f"  {k:14s} {r:8.1f} samples/s")
    ratio = rate["masks"] / rate["alone"]
    print(f"ratio masks / alone = {ratio:.3f} (target >= 0.9); whole-episode / alone = "
          f"{rate['whole-episode'] / rate['alone']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"samples_per_s": rate, "ratio": ratio, "frames": len(alone),
                                         "mask_hw": shape, "batch_size": args.batch_size}, indent=2))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
