"""The demo report's pictures: scenes with masks, predicted vs true masks, and the two runs' curves."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from afp.constants import MASK_STORE_DIRNAME, image_feature_key
from afp.curves import plot_runs, read_jsonl
from afp.diagnose.overlay import blend, save_grid
from afp.mask_store import MaskStore


def _frames(root: Path, episode: int, positions: Sequence[float], cameras: Sequence[str]) -> list[tuple[int, dict[str, np.ndarray]]]:
    """RGB frames (float [H, W, 3]) of one episode at relative positions in [0, 1], per camera."""
    from afp.masker.sources import episode_bounds, open_lerobot

    ds = open_lerobot(root)
    bounds = {b[0]: (b[1], b[2]) for b in episode_bounds(ds)}
    start, stop = bounds[episode]
    out = []
    for pos in positions:
        i = start + int(round(pos * (stop - start - 1)))
        item = ds[i]
        frame = int(item["frame_index"])
        out.append((frame, {c: item[image_feature_key(c)].permute(1, 2, 0).float().clamp(0, 1).numpy() for c in cameras}))
    return out


def scenes_figure(heldout: dict[str, Path], cameras: Sequence[str], png: Path) -> Path:
    """Held-out ID vs OOD (same seed, so the same layout): camera image and ground-truth mask."""
    rows, labels = [], []
    for setting, root in heldout.items():
        store = MaskStore(root / MASK_STORE_DIRNAME)
        for frame, imgs in _frames(root, 0, (0.0, 0.5), cameras):
            row = []
            for c in cameras:
                row += [imgs[c], blend(imgs[c], store.get(0, frame, c).float().numpy(), alpha=0.6)]
            rows.append(row)
            labels.append(f"{setting.upper()} frame {frame}")
    cols = sum([[c, f"{c}: ground-truth mask"] for c in cameras], [])
    return save_grid(rows, labels, cols, png, title="held-out scenes (same seed): ID vs OOD with distractors")


def masks_figure(train_root: Path, predicted: Path | None, cameras: Sequence[str], png: Path) -> Path:
    """Fine-tuning frames with the ground-truth mask and (when used) the masker's prediction."""
    truth = MaskStore(train_root / MASK_STORE_DIRNAME)
    pred = MaskStore(predicted) if predicted is not None else None
    rows, labels = [], []
    for frame, imgs in _frames(train_root, 0, (0.1, 0.5, 0.9), cameras):
        row = []
        for c in cameras:
            row += [imgs[c], blend(imgs[c], truth.get(0, frame, c).float().numpy(), alpha=0.6)]
            if pred is not None:
                row.append(blend(imgs[c], pred.get(0, frame, c).float().numpy(), alpha=0.6))
        rows.append(row)
        labels.append(f"episode 0 frame {frame}")
    cols = sum([[c, "ground truth"] + (["predicted (masker)"] if pred is not None else []) for c in cameras], [])
    title = "fine-tuning set: masker predictions (never trained on these episodes) vs ground truth" if pred else "fine-tuning set: ground-truth masks"
    return save_grid(rows, labels, cols, png, title=title)


def curves_figure(logs: dict[str, Path], png: Path) -> Path | None:
    """Both runs on shared axes: action loss, L_AFP, PCGrad cosine and trigger rate (the AFP run only)."""
    return plot_runs({name: read_jsonl(log) for name, log in logs.items()}, png,
                     title="direct vs AFP (the direct run's L_AFP is measured each step, never trained on)",
                     colours={"direct": "#888888", "afp": "#d0471b"})


def rollout_strips(eval_result: dict[str, Any], k: int) -> list[tuple[str, Path]]:
    """Up to ``k`` rollout strips of one evaluation: the first success and the first failure when there
    are both (a reader sees what each looks like), then the remaining rollouts in episode order."""
    rolls = [r for r in eval_result["rollouts"] if r.get("strip")]
    firsts = [next((r for r in rolls if r["success"] == ok), None) for ok in (True, False)]
    chosen = [r for r in firsts if r is not None]
    chosen += [r for r in rolls if r not in chosen]
    out = Path(eval_result["out"])
    return [(f"seed {r['seed']}: {'success' if r['success'] else 'fail'} ({r['steps']} steps)", out / r["strip"])
            for r in chosen[:k]]


def measures_figure(results: dict[str, dict[str, dict[str, Any]]], png: Path) -> Path | None:
    """Action error and cue share per held-out setting, one bar per policy with its 95% interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("action_error", "open-loop action error (lower is better)"), ("cue_share", "attention share on the cue"),
              ("object_soft_iou", "object-only Soft-IoU")]
    panels = [(m, t) for m, t in panels if any(m in r for per in results.values() for r in per.values())]
    if not panels:
        return None
    policies = list(results)
    settings = list(next(iter(results.values())))
    colours = {"direct": "#888888", "afp": "#d0471b"}
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    width = 0.8 / max(1, len(policies))
    for ax, (m, title) in zip(axes[0], panels):
        for k, p in enumerate(policies):
            xs, ys, lo, hi = [], [], [], []
            for i, s in enumerate(settings):
                r = results[p].get(s, {}).get(m)
                if r is None or r["mean"] != r["mean"]:
                    continue
                xs.append(i + (k - (len(policies) - 1) / 2) * width)
                ys.append(r["mean"])
                lo.append(r["mean"] - r["lo"])
                hi.append(r["hi"] - r["mean"])
            ax.bar(xs, ys, width=width, yerr=[lo, hi], capsize=3, label=p, color=colours.get(p))
        ax.set_xticks(range(len(settings)))
        ax.set_xticklabels(settings, fontsize=8)
        ax.set_title(title, fontsize=9)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
