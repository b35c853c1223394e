"""Score policies' attention against relevance masks on several data settings (e.g. ID and OOD).

For every (policy, setting) pair the same seeded frames are read; a-bar comes from the policy's adapter in
eval mode without gradients; the mask is pooled onto the token grid with the policy's own image fit; then
Soft-IoU and EMD per frame, and their mean with a 95% interval. Frames whose mask is empty on every camera
are left out of both metrics and counted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import default_collate

from afp.atomic import atomic_write_text, storage_errors
from afp.constants import IMAGE_PREFIX, camera_short_name, mask_feature_key
from afp.data import MaskedLeRobotDataset, load_metadata
from afp.diagnose import DiagnoseError
from afp.diagnose.overlay import attention_to_image, blend, save_grid
from afp.diagnose.stats import mean_ci
from afp.grounding import pool_mask_to_grid
from afp.metrics import emd, soft_iou
from afp.plugins import get_adapter


@dataclass
class SettingResult:
    soft_iou: list[float] = field(default_factory=list)
    emd: list[float] = field(default_factory=list)
    frames: list[tuple[int, int]] = field(default_factory=list)
    examples: list[dict[str, Any]] = field(default_factory=list)
    n_empty: int = 0

    def summary(self) -> dict[str, Any]:
        return {"soft_iou": mean_ci(self.soft_iou), "emd": mean_ci(self.emd), "frames": len(self.frames),
                "frames_with_empty_mask": self.n_empty}


def _frame_indices(n: int, k: int, seed: int) -> list[int]:
    g = torch.Generator().manual_seed(seed)
    return sorted(torch.randperm(n, generator=g)[: min(k, n)].tolist())


def score_policy(adapter: Any, policy: torch.nn.Module, dataset: str, *, masks: str | None, frames: int, seed: int,
                 batch_size: int = 8, n_examples: int = 3, device: str = "cpu") -> SettingResult:
    """Attention-vs-mask scores of one policy on one dataset (the same frames for every policy)."""
    meta = load_metadata(dataset)
    cams = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(dataset, cameras=cams, delta_timestamps=adapter.delta_timestamps(policy, meta), masks=masks)
    idx = _frame_indices(len(ds), frames, seed)
    res = SettingResult()
    policy.eval()
    for start in range(0, len(idx), batch_size):
        chunk = idx[start : start + batch_size]
        raw = default_collate([ds[i] for i in chunk])
        masks_b = {c: raw[mask_feature_key(c)] for c in cams}
        with torch.no_grad():
            out = adapter.forward(policy, adapter.preprocess(policy, dict(raw)), capture=True)
        att = out.attention.detach().float().cpu()
        w = pool_mask_to_grid(masks_b, out.grid)
        empty = w.sum(dim=1) < 1e-6
        iou = soft_iou(att, w)
        dist = emd(att, w, out.grid)
        for j, i in enumerate(chunk):
            res.frames.append((int(raw["episode_index"][j]), int(raw["frame_index"][j])))
            if bool(empty[j]):
                res.n_empty += 1
                continue
            res.soft_iou.append(float(iou[j]))
            res.emd.append(float(dist[j]))
            if len(res.examples) < n_examples:
                res.examples.append(_example(raw, j, cams, att[j], out.grid))
    return res


def _example(raw: dict[str, Any], j: int, cams: list[str], att: torch.Tensor, grid: Any) -> dict[str, Any]:
    panels = {}
    for view, sl in zip(grid.views, grid.slices()):
        img = raw[view.camera][j].permute(1, 2, 0).float().clamp(0, 1).numpy()
        mask = raw[mask_feature_key(view.camera)][j, 0].float().numpy()
        heat = attention_to_image(att[sl], view, img.shape[0], img.shape[1])
        panels[camera_short_name(view.camera)] = {"image": img, "mask": mask, "attention": heat}
    return {"episode": int(raw["episode_index"][j]), "frame": int(raw["frame_index"][j]), "panels": panels}


def _check_policy_cameras(label: str, path: str, setting: str, dataset: str, meta: Any) -> None:
    """Refuse a dataset that lacks a camera the saved policy was trained with (LeRobot-format policies).

    LeRobot rebuilds a policy's inputs from the dataset it is given, so without this check a policy would be
    scored on other cameras than its own, silently.
    """
    cfg_file = Path(path).expanduser() / "config.json"
    try:
        saved = json.loads(cfg_file.read_text())
    except (OSError, ValueError):
        return  # not a LeRobot-format save: the adapter checks its own inputs
    feats = saved.get("input_features") if isinstance(saved, dict) else None
    if not isinstance(feats, dict):
        return
    wanted = [k for k in feats if k.startswith(IMAGE_PREFIX)]
    have = list(getattr(meta, "camera_keys", []))
    absent = [k for k in wanted if k not in have]
    if absent:
        raise DiagnoseError(f"dataset {setting}={dataset} has no camera {', '.join(absent)} that policy {label} was "
                            f"trained with (it has {have or 'no cameras'}); diagnose on data recorded with the "
                            "policy's cameras")


def diagnose(adapter_name: str, policies: dict[str, str], data: dict[str, str], out: Path, *, masks: str | None = "auto",
             frames: int = 64, seed: int = 0, batch_size: int = 8, n_examples: int = 3,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every policy on every setting; write ``report.json`` and ``overlays.png`` into ``out``."""
    missing = [f"{label}={path}" for label, path in policies.items() if not Path(path).expanduser().exists()]
    if missing:
        raise DiagnoseError(f"no saved policy at {', '.join(missing)}: --policy takes LABEL=DIR of a saved policy")
    metas = {setting: load_metadata(dataset) for setting, dataset in data.items()}  # every dataset readable first
    for label, path in policies.items():
        for setting, dataset in data.items():
            _check_policy_cameras(label, path, setting, dataset, metas[setting])
    adapter = get_adapter(adapter_name)
    results: dict[str, dict[str, SettingResult]] = {}
    for label, path in policies.items():
        results[label] = {}
        for setting, dataset in data.items():
            policy = adapter.load_policy(path, metas[setting])
            log(f"diagnose: policy {label} on {setting} ({dataset})")
            results[label][setting] = score_policy(adapter, policy, dataset, masks=masks, frames=frames, seed=seed,
                                                   batch_size=batch_size, n_examples=n_examples)
    report = {
        "adapter": adapter_name, "seed": seed, "frames_per_setting": frames, "policies": policies, "data": data,
        "metrics": {"soft_iou": "sum(XY)/sum(X+Y-XY), attention rescaled by its max, on the token grid",
                    "emd": "exact 1-Wasserstein on the token grid (token-cell units), per camera, averaged",
                    "interval": "95% Student-t interval of the mean over frames"},
        "results": {p: {s: r.summary() for s, r in per.items()} for p, per in results.items()},
    }
    with storage_errors(out, "write the diagnosis into"):
        out.mkdir(parents=True, exist_ok=True)  # only now: a bad input above leaves no output folder behind
    _overlays(results, out / "overlays.png")
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    return report


def _overlays(results: dict[str, dict[str, SettingResult]], png: Path) -> None:
    rows, labels, cols = [], [], []
    first_policy = next(iter(results.values()))
    n_ex = min((len(r.examples) for r in first_policy.values()), default=0)
    for k in range(n_ex):
        for label, per in results.items():
            row: list[np.ndarray] = []
            col_names: list[str] = []
            for setting, r in per.items():
                if k >= len(r.examples):
                    continue
                for cam, p in r.examples[k]["panels"].items():
                    row.append(blend(p["image"], p["mask"], alpha=0.5))
                    row.append(blend(p["image"], p["attention"]))
                    col_names += [f"{setting} {cam}: mask", f"{setting} {cam}: attention"]
            rows.append(row)
            labels.append(f"{label} #{k}")
            cols = cols or col_names
    if rows:
        save_grid(rows, labels, cols, png, title="relevance mask vs policy attention (brighter = more)")


def format_table(report: dict[str, Any]) -> list[list[str]]:
    """Rows for a table: policy, setting, Soft-IoU (CI), EMD (CI), frames."""
    out = []
    for p, per in report["results"].items():
        for s, r in per.items():
            si, e = r["soft_iou"], r["emd"]
            out.append([p, s, f"{si['mean']:.3f} [{si['lo']:.3f}, {si['hi']:.3f}]",
                        f"{e['mean']:.3f} [{e['lo']:.3f}, {e['hi']:.3f}]", str(si["n"])])
    return out
