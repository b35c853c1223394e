"""How good are `afp annotate`'s masks? Prompt frame 0 from ground truth, propagate, score every frame.

For each episode the script places the points an annotator would (one positive deep inside each visible
piece of the ground-truth mask of frame 0, three negatives well outside it, seed 0;
``afp.annotate.synthetic.prompt_points``; then up to ``--corrections`` clicks on the largest wrong region,
``corrective_clicks``), segments frame 0
with the key-frame backend, propagates through the episode with the propagation backend, and compares
every frame with the ground truth: Soft-IoU (``afp.metrics.soft_iou`` with no rescaling: both are
masks in [0, 1]), IoU of the masks thresholded at 0.5, and seconds per frame (key frame + propagation,
wall clock). Frames whose ground truth is empty (object fully out of view) are left out and counted.
A "copy key frame" row (frame 0's mask repeated, no propagation) shows what propagation adds.

Episodes:
  * default: synthetic episodes (a disk moving over a textured table, a moving distractor, an occluding
    bar; colours, sizes, paths and speeds drawn from the seed), seeds 0..N-1: nothing to download;
  * ``--dataset DIR --masks DIR/afp_masks``: a LeRobot dataset and a mask store with ground-truth masks
    (e.g. written by ``afp sim``), for ``--camera`` and ``--episodes``.

Examples::

    python benchmarks/annotate_quality.py
    python benchmarks/annotate_quality.py --episodes 5 --frames 48 --json runs/annotate_quality.json
    python benchmarks/annotate_quality.py --dataset data/lift --masks data/lift/afp_masks --camera agentview
    python benchmarks/annotate_quality.py --sam2-checkpoint ~/models/sam2.1-hiera-tiny   # adds sam2 rows
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from afp.annotate.propagate import KeyFrame, PropagationError, make_propagator
from afp.annotate.segment import SegmenterError, make_segmenter
from afp.annotate.synthetic import corrective_clicks, make_episode, prompt_points
from afp.metrics import soft_iou

DEFAULT_BACKENDS = ("random-walker+flow", "grabcut+flow", "random-walker+flow-farneback", "random-walker+copy")
SAM2_BACKENDS = ("sam2+flow", "sam2+sam2-video")


@dataclass
class Episode:
    name: str
    frames: np.ndarray  # [T, H, W, 3] uint8
    masks: np.ndarray  # [T, H, W] float32 ground truth


@dataclass
class Row:
    backend: str
    episodes: int = 0
    frames: int = 0
    empty_gt_frames: int = 0
    soft_iou: float = float("nan")
    iou: float = float("nan")
    key_frame_iou: float = float("nan")
    seconds_per_frame: float = float("nan")
    note: str = ""
    per_episode: list[dict] = field(default_factory=list)


def synthetic_episodes(n: int, frames: int, size: tuple[int, int]) -> Iterator[Episode]:
    for seed in range(n):
        ep = make_episode(frames, size, seed=seed, vary=True)
        yield Episode(f"synthetic-seed{seed}", ep.frames, ep.masks)


def dataset_episodes(root: Path, masks: Path, camera: str | None, episodes: list[int] | None) -> Iterator[Episode]:
    from afp.annotate.sources import LeRobotInfo, open_lerobot
    from afp.mask_store import MaskStore

    info = LeRobotInfo.read(root)
    store = MaskStore(masks)
    cam = camera or next(iter(store.cameras), None) or info.cameras[0].rsplit(".", 1)[-1]
    for e in episodes if episodes is not None else store.episodes():
        src = open_lerobot(root, e, cam)
        gt = store.read_episode(e)
        if cam not in gt:
            raise SystemExit(f"mask store {masks} has no camera {cam!r} for episode {e} (has {sorted(gt)})")
        m = gt[cam].numpy()
        if m.shape[0] != src.n_frames or m.shape[1:] != src.size:
            raise SystemExit(f"episode {e}: masks {m.shape} do not match frames {src.n_frames}x{src.size}")
        yield Episode(f"episode_{e:06d}/{cam}", src.frames, m.astype(np.float32))


def score(pred: np.ndarray, gt: np.ndarray) -> tuple[list[float], list[float], int]:
    """Per-frame Soft-IoU and IoU over frames whose ground truth is not empty; and how many were empty."""
    keep = gt.reshape(len(gt), -1).sum(1) >= 1.0
    p = torch.from_numpy(np.clip(pred[keep], 0, 1).reshape(int(keep.sum()), -1).astype(np.float64))
    g = torch.from_numpy(gt[keep].reshape(int(keep.sum()), -1).astype(np.float64))
    soft = soft_iou(p, g, rescale="none").tolist() if keep.any() else []
    pb, gb = p > 0.5, g > 0.5
    union = (pb | gb).sum(1).clamp_min(1)
    hard = ((pb & gb).sum(1) / union).tolist() if keep.any() else []
    return soft, hard, int((~keep).sum())


def run_backend(spec: str, episodes: list[Episode], checkpoint: str | None,
                progress: Callable[[str, int], None], corrections: int = 2) -> Row:
    seg_name, prop_name = spec.split("+", 1)
    row = Row(spec)
    try:
        seg = make_segmenter(seg_name, checkpoint=checkpoint)
        prop = None if prop_name == "copy" else make_propagator(prop_name, seg, checkpoint=checkpoint)
    except (SegmenterError, PropagationError, ImportError) as e:
        row.note = f"unavailable: {e}"
        return row
    softs: list[float] = []
    hards: list[float] = []
    keys: list[float] = []
    seconds = 0.0
    for ep in episodes:
        if ep.masks[0].sum() < 1:
            raise SystemExit(f"{ep.name}: frame 0 has an empty ground-truth mask; nothing to prompt")
        t0 = time.perf_counter()
        pts, key = corrective_clicks(seg.segment, ep.frames[0], ep.masks[0],
                                     prompt_points(ep.masks[0], n_pos=1, n_neg=3, seed=0), n_clicks=corrections)
        if prop is None:
            pred = np.repeat(key[None], len(ep.frames), axis=0)
        else:
            pred = prop.propagate(lambda i, f=ep.frames: f[i], len(ep.frames), {0: KeyFrame(key, tuple(pts))})
        dt = time.perf_counter() - t0
        s, h, empty = score(pred, ep.masks)
        _, kh, _ = score(key[None], ep.masks[:1])
        softs += s
        hards += h
        keys += kh
        seconds += dt
        row.frames += len(ep.frames)
        row.empty_gt_frames += empty
        row.episodes += 1
        if not row.per_episode:
            row.example = (ep, pred)  # type: ignore[attr-defined]
        row.per_episode.append({"episode": ep.name, "soft_iou": float(np.mean(s)), "iou": float(np.mean(h)),
                                "min_iou": float(np.min(h)), "seconds": round(dt, 3), "frames": len(ep.frames)})
        progress(spec, 1)
    row.soft_iou, row.iou = float(np.mean(softs)), float(np.mean(hards))
    row.key_frame_iou = float(np.mean(keys))
    row.seconds_per_frame = seconds / max(row.frames, 1)
    return row


def contact_sheet(rows: list[Row], path: Path, n_cols: int = 6) -> None:
    """PNG: for the first episode, frames across; rows = image, ground truth, then each backend's alpha."""
    from PIL import Image, ImageDraw

    examples = [(r.backend, getattr(r, "example", None)) for r in rows]
    examples = [(b, e) for b, e in examples if e is not None]
    if not examples:
        return
    ep = examples[0][1][0]
    t_idx = np.linspace(0, len(ep.frames) - 1, n_cols).round().astype(int)
    h, w = ep.masks.shape[1:]
    label_w = 210
    lines = [("image", [ep.frames[t] for t in t_idx]),
             ("ground truth", [np.repeat((ep.masks[t] * 255).astype(np.uint8)[..., None], 3, -1) for t in t_idx])]
    for backend, (_, pred) in examples:
        lines.append((backend, [np.repeat((np.clip(pred[t], 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
                                for t in t_idx]))
    sheet = Image.new("RGB", (label_w + n_cols * (w + 4), 18 + len(lines) * (h + 4)), (24, 24, 28))
    draw = ImageDraw.Draw(sheet)
    for j, t in enumerate(t_idx):
        draw.text((label_w + j * (w + 4) + 2, 3), f"frame {t}", fill=(220, 220, 220))
    for i, (name, tiles) in enumerate(lines):
        y = 18 + i * (h + 4)
        draw.text((6, y + h // 2 - 6), name, fill=(230, 230, 230))
        for j, tile in enumerate(tiles):
            sheet.paste(Image.fromarray(tile), (label_w + j * (w + 4), y))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", help="synthetic: how many (seeds 0..N-1, default 3); "
                                       "dataset: comma-separated indices (default all)")
    ap.add_argument("--frames", type=int, default=32, help="synthetic episode length")
    ap.add_argument("--size", default="96x128", help="synthetic frame size HxW")
    ap.add_argument("--dataset", type=Path, help="LeRobot dataset root (with --masks)")
    ap.add_argument("--masks", type=Path, help="mask store with ground-truth masks (default <dataset>/afp_masks)")
    ap.add_argument("--camera", help="camera short name in the dataset / mask store")
    ap.add_argument("--backends", default=",".join(DEFAULT_BACKENDS),
                    help="comma-separated SEGMENTER+PROPAGATOR (PROPAGATOR 'copy' = no propagation)")
    ap.add_argument("--sam2-checkpoint", help="local SAM 2 folder: adds " + ", ".join(SAM2_BACKENDS))
    ap.add_argument("--corrections", type=int, default=2,
                    help="corrective clicks on frame 0 after the first prompt (largest error region, as annotators do)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--markdown", type=Path, help="also write the table as Markdown here")
    ap.add_argument("--png", type=Path, help="also write a contact sheet (first episode: image, truth, each backend)")
    args = ap.parse_args(argv)

    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 130)
    if args.dataset:
        masks = args.masks or args.dataset / "afp_masks"
        idx = None if args.episodes in (None, "", "all") else [int(x) for x in args.episodes.split(",")]
        episodes = list(dataset_episodes(args.dataset, masks, args.camera, idx))
        source = f"dataset {args.dataset} (masks {masks})"
    else:
        h, w = (int(x) for x in args.size.lower().split("x"))
        episodes = list(synthetic_episodes(int(args.episodes or 3), args.frames, (h, w)))
        source = f"synthetic: {len(episodes)} episodes x {args.frames} frames at {w}x{h}, seeds 0..{len(episodes) - 1}"
    if not episodes:
        console.print("[red]no episodes to score[/red]")
        return 1
    specs = [s.strip() for s in args.backends.split(",") if s.strip()]
    if args.sam2_checkpoint:
        specs += [s for s in SAM2_BACKENDS if s not in specs]
    rows: list[Row] = []
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("scoring", total=len(specs) * len(episodes))
        for spec in specs:
            bar.update(task, description=spec)
            rows.append(run_backend(spec, episodes, args.sam2_checkpoint, lambda s, n: bar.advance(task, n),
                                    args.corrections))
    table = Table(title=f"afp annotate quality — {source}")
    cols = ("backend (key frame + propagation)", "Soft-IoU", "IoU", "key-frame IoU", "s / frame", "scored frames",
            "note")
    for col in cols:
        table.add_column(col, no_wrap=col != "note")
    for r in rows:
        table.add_row(r.backend, f"{r.soft_iou:.3f}", f"{r.iou:.3f}", f"{r.key_frame_iou:.3f}",
                      f"{r.seconds_per_frame:.4f}", str(r.frames - r.empty_gt_frames), r.note)
    console.print(table)
    import os
    import platform

    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
               f"torch threads {torch.get_num_threads()}")
    console.print(f"machine: {machine}; points on frame 0: 1 positive per visible piece + 3 negatives (seed 0), "
                  f"then up to {args.corrections} corrective clicks")
    if args.png:
        contact_sheet(rows, args.png)
    if args.markdown:
        lines = [f"{source}; {machine}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += [f"| {r.backend} | {r.soft_iou:.3f} | {r.iou:.3f} | {r.key_frame_iou:.3f} | "
                  f"{r.seconds_per_frame:.4f} | "
                  f"{r.frames - r.empty_gt_frames} | {r.note} |" for r in rows]
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text("\n".join(lines) + "\n")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"source": source, "machine": machine,
                                         "rows": [asdict(r) for r in rows]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
