"""Score policies' attention against relevance masks on several data settings (e.g. ID and OOD).

For every (policy, setting) pair the same seeded frames are read; a-bar comes from the policy's adapter in
eval mode without gradients; the mask is pooled onto the token grid with the policy's own image fit; then
Soft-IoU and EMD per frame, and their mean with a 95% interval. Frames whose mask is empty on every camera
are left out of both metrics and counted.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import default_collate

from afp.atomic import atomic_write_text, storage_errors
from afp.constants import IMAGE_PREFIX, MASK_STORE_DIRNAME, camera_short_name, mask_feature_key
from afp.data import MaskedLeRobotDataset, load_metadata
from afp.diagnose import DiagnoseError
from afp.diagnose.overlay import attention_to_image, blend, save_grid
from afp.diagnose.stats import episode_bootstrap, episode_means, paired_bootstrap
from afp.grounding import pool_mask_to_grid
from afp.mask_store import MaskStore
from afp.metrics import emd, soft_iou
from afp.plugins import get_adapter

#: Per-frame measures a setting reports; each summarised over episodes (see :func:`SettingResult.summary`).
MEASURES = ("soft_iou", "emd", "object_soft_iou", "object_emd", "action_error", "cue_share", "cue_area",
            "distractor_share", "distractor_area", "robot_share", "object_share")


@dataclass
class SettingResult:
    """Per-frame values (NaN where a measure does not apply to the frame) and each frame's episode key."""

    values: dict[str, list[float]] = field(default_factory=lambda: {m: [] for m in MEASURES})
    episode_keys: list[Any] = field(default_factory=list)
    frames: list[tuple[int, int]] = field(default_factory=list)
    examples: list[dict[str, Any]] = field(default_factory=list)
    n_empty: int = 0
    parts: list[str] = field(default_factory=list)

    @property
    def soft_iou(self) -> list[float]:
        return [v for v in self.values["soft_iou"] if math.isfinite(v)]

    @property
    def emd(self) -> list[float]:
        return [v for v in self.values["emd"] if math.isfinite(v)]

    def summary(self, seed: int = 0) -> dict[str, Any]:
        """Every measure: mean over episodes with a 95% bootstrap interval resampling episodes, and the
        per-episode means (keyed by episode seed) that paired comparisons need."""
        out: dict[str, Any] = {"frames": len(self.frames), "frames_with_empty_mask": self.n_empty,
                               "episodes": len(set(self.episode_keys)), "parts": list(self.parts)}
        for m, vals in self.values.items():
            if not any(math.isfinite(v) for v in vals):
                continue
            out[m] = episode_bootstrap(vals, self.episode_keys, seed=seed)
            out[m]["per_episode"] = {str(k): v for k, v in episode_means(vals, self.episode_keys).items()}
        return out


def _frame_indices(n: int, k: int, seed: int) -> list[int]:
    g = torch.Generator().manual_seed(seed)
    return sorted(torch.randperm(n, generator=g)[: min(k, n)].tolist())


def _part_stores(dataset: str) -> dict[str, MaskStore]:
    """The dataset's part masks (objects, robot, cue, distractors) when ``afp sim collect`` wrote them."""
    from afp.sim.tasks import PARTS_DIRNAME

    root = Path(dataset).expanduser() / PARTS_DIRNAME
    if not root.is_dir():
        return {}
    return {p.name: MaskStore(p) for p in sorted(root.iterdir()) if (p / "index.json").exists()}


def _episode_seeds(dataset: str) -> dict[int, Any]:
    """Episode index -> scene seed (so ID and OOD episodes of the same layout pair up); index if unknown."""
    try:
        seeds = MaskStore(Path(dataset).expanduser() / MASK_STORE_DIRNAME).meta.get("episode_seeds")
    except Exception:  # noqa: BLE001 - no store or no seeds: fall back to episode indices
        seeds = None
    return {i: int(s) for i, s in enumerate(seeds)} if seeds else {}


def _batches(items: list[dict[str, Any]], batch_size: int) -> list[list[dict[str, Any]]]:
    """Consecutive items, a new batch whenever the episode changes (so a batch's action error is one episode's)."""
    out: list[list[dict[str, Any]]] = []
    for it in items:
        if out and len(out[-1]) < batch_size and int(out[-1][-1]["episode_index"]) == int(it["episode_index"]):
            out[-1].append(it)
        else:
            out.append([it])
    return out


def _share(att: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """Attention mass on a part: sum_t a_t c_t / sum_t a_t, with c_t the part's pixel share of token t."""
    total = att.sum(dim=1)
    return torch.where(total > 0, (att * part).sum(dim=1) / total.clamp_min(1e-12), torch.full_like(total, float("nan")))


def score_policy(adapter: Any, policy: torch.nn.Module, dataset: str, *, masks: str | None, frames: int, seed: int,
                 batch_size: int = 8, n_examples: int = 3, device: str = "cpu") -> SettingResult:
    """Attention-vs-mask scores, attention shares per part and open-loop action error of one policy on
    one dataset (the same frames for every policy).

    Open-loop action error: the policy's own action loss in eval mode on the expert's recorded action
    chunk (for ACT its L1 on normalised actions, ``l1_loss``; the KL term is not an action error).
    """
    meta = load_metadata(dataset)
    cams = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(dataset, cameras=cams, delta_timestamps=adapter.delta_timestamps(policy, meta), masks=masks)
    parts = _part_stores(dataset)
    ep_seed = _episode_seeds(dataset)
    idx = _frame_indices(len(ds), frames, seed)
    res = SettingResult(parts=sorted(parts))
    policy.eval()
    for chunk in _batches([ds[i] for i in idx], batch_size):
        raw = default_collate(chunk)
        masks_b = {c: raw[mask_feature_key(c)] for c in cams}
        with torch.no_grad():
            out = adapter.forward(policy, adapter.preprocess(policy, dict(raw)), capture=True)
        att = out.attention.detach().float().cpu()
        act_err = float(out.info.get("l1_loss", float(out.action_loss.detach())))
        w = pool_mask_to_grid(masks_b, out.grid)
        empty = w.sum(dim=1) < 1e-6
        iou = soft_iou(att, w)
        dist = emd(att, w, out.grid)
        eps_i = [int(e) for e in raw["episode_index"]]
        fr_i = [int(f) for f in raw["frame_index"]]
        pooled = {}
        for name, store in parts.items():
            pm = {c: torch.stack([store.get(e, f, c) for e, f in zip(eps_i, fr_i)]) for c in cams}
            pooled[name] = pool_mask_to_grid(pm, out.grid)
        obj = pooled.get("objects")
        obj_ok = obj.sum(dim=1) >= 1e-6 if obj is not None else None
        obj_iou = soft_iou(att, obj) if obj is not None else None
        obj_emd = emd(att, obj, out.grid) if obj is not None else None
        shares = {name: _share(att, pm) for name, pm in pooled.items()}
        nan = float("nan")
        for j in range(len(chunk)):
            res.frames.append((eps_i[j], fr_i[j]))
            res.episode_keys.append(ep_seed.get(eps_i[j], eps_i[j]))
            v = res.values
            v["action_error"].append(act_err)
            if bool(empty[j]):
                res.n_empty += 1
            v["soft_iou"].append(nan if bool(empty[j]) else float(iou[j]))
            v["emd"].append(nan if bool(empty[j]) else float(dist[j]))
            ok = obj_ok is not None and bool(obj_ok[j])
            v["object_soft_iou"].append(float(obj_iou[j]) if ok else nan)
            v["object_emd"].append(float(obj_emd[j]) if ok else nan)
            for name, key in (("cue", "cue"), ("distractors", "distractor"), ("robot", "robot"), ("objects", "object")):
                if name in shares:
                    v[f"{key}_share"].append(float(shares[name][j]))
                    if f"{key}_area" in v:
                        v[f"{key}_area"].append(float(pooled[name][j].mean()))
                else:
                    v[f"{key}_share"].append(nan)
                    if f"{key}_area" in v:
                        v[f"{key}_area"].append(nan)
            if not bool(empty[j]) and len(res.examples) < n_examples:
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
    summaries = {p: {s: r.summary(seed) for s, r in per.items()} for p, per in results.items()}
    report = {
        "adapter": adapter_name, "seed": seed, "frames_per_setting": frames, "policies": policies, "data": data,
        "metrics": METRIC_NOTES,
        "results": summaries,
        "gaps": shift_gaps(summaries, seed=seed),
    }
    with storage_errors(out, "write the diagnosis into"):
        out.mkdir(parents=True, exist_ok=True)  # only now: a bad input above leaves no output folder behind
    _overlays(results, out / "overlays.png")
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    return report


METRIC_NOTES = {
    "soft_iou": "sum(XY)/sum(X+Y-XY), attention rescaled by its max, on the token grid (mask: objects + robot)",
    "emd": "exact 1-Wasserstein on the token grid (token-cell units), per camera, averaged",
    "object_soft_iou": "Soft-IoU against the task objects' mask alone (no robot)",
    "object_emd": "EMD against the task objects' mask alone (no robot)",
    "action_error": "open-loop action error: the policy's L1 on normalised actions (ACT l1_loss) vs the expert's action chunk",
    "cue_share": "attention mass on the shortcut cue: sum_t a_t c_t / sum_t a_t, c_t = cue pixel share of token t",
    "cue_area": "the cue's mean pixel share per token: what uniform attention would put on it",
    "distractor_share": "attention mass on the OOD distractors (as cue_share)",
    "distractor_area": "the distractors' mean pixel share per token",
    "robot_share": "attention mass on the arm and gripper", "object_share": "attention mass on the task objects",
    "interval": "95% percentile bootstrap resampling episodes (2000 draws, seeded); per-frame values are averaged per episode first",
    "gaps": "setting minus id per policy, paired on episode seeds (same layout), paired bootstrap over episodes",
}

GAP_MEASURES = ("action_error", "soft_iou", "object_soft_iou", "cue_share")


def shift_gaps(summaries: dict[str, dict[str, dict[str, Any]]], *, base: str = "id", seed: int = 0) -> dict[str, Any]:
    """Per policy and non-base setting: ``setting - base`` of each gap measure, paired on episode seeds."""
    out: dict[str, Any] = {}
    for p, per in summaries.items():
        if base not in per:
            continue
        for s, r in per.items():
            if s == base:
                continue
            for m in GAP_MEASURES:
                if m in r and m in per[base]:
                    out.setdefault(p, {}).setdefault(s, {})[m] = paired_bootstrap(
                        per[base][m]["per_episode"], r[m]["per_episode"], seed=seed)
    return out


def policy_contrast(summaries: dict[str, dict[str, dict[str, Any]]], a: str, b: str, measure: str, setting: str,
                    *, base: str | None = None, seed: int = 0) -> dict[str, Any] | None:
    """``b - a`` on one measure and setting, paired on episodes; with ``base``, the difference of the two
    policies' ``setting - base`` gaps (does ``b`` lose less under the shift than ``a``?)."""
    try:
        ra, rb = summaries[a][setting][measure]["per_episode"], summaries[b][setting][measure]["per_episode"]
        if base is not None:
            ba, bb = summaries[a][base][measure]["per_episode"], summaries[b][base][measure]["per_episode"]
    except KeyError:
        return None
    if base is None:
        return paired_bootstrap(ra, rb, seed=seed)
    keys = set(ra) & set(rb) & set(ba) & set(bb)
    return paired_bootstrap({k: ra[k] - ba[k] for k in keys}, {k: rb[k] - bb[k] for k in keys}, seed=seed)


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


TABLE_COLUMNS = {
    "grounding": ("policy", "setting", "Soft-IoU", "EMD", "object Soft-IoU", "frames"),
    "behaviour": ("policy", "setting", "action error", "cue share", "distractor share", "episodes"),
}


def _ci(r: dict[str, Any] | None, digits: int = 3) -> str:
    if not r or not math.isfinite(r.get("mean", float("nan"))):
        return "-"
    return f"{r['mean']:.{digits}f} [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]"


def format_table(report: dict[str, Any], which: str = "grounding") -> list[list[str]]:
    """Rows for one table (columns ``TABLE_COLUMNS[which]``): mean [95% interval over episodes]."""
    out = []
    for p, per in report["results"].items():
        for s, r in per.items():
            if which == "grounding":
                out.append([p, s, _ci(r.get("soft_iou")), _ci(r.get("emd")), _ci(r.get("object_soft_iou")), str(r["frames"])])
            else:
                out.append([p, s, _ci(r.get("action_error"), 4), _ci(r.get("cue_share")), _ci(r.get("distractor_share")),
                            str(r["episodes"])])
    return out
