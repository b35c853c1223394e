"""Training loop of the mask predictor (``afp masker train``).

Recipe (reference masker, all in :class:`~afp.masker.config.TrainConfig`): AdamW, backbone at a
tenth of the learning rate, sampling offsets and reference points at ``lr_offsets_mult``, gradient
clipping, step drops at given epochs; loss = focal + dice + temporal consistency. Each epoch ends with
validation (Soft-IoU and MAE per scenario) and a checkpoint. A run folder holds ``config.yaml``,
``log.jsonl``, ``curves.png``, ``checkpoints/step_*/`` and ``text_cache.safetensors``.

Resuming (``resume=True``) restores weights, optimiser, RNG and the position inside the epoch, so a
run that stops after ``k`` steps and is resumed to ``n`` ends with the same weights as an
uninterrupted run to ``n``.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import torch
import yaml

from afp.atomic import atomic_write_text, atomic_write_with, storage_errors
from afp.errors import UserError
from afp.masker.checkpoint import (
    MaskerCheckpointError,
    latest_checkpoint,
    load_state,
    load_trainer_state,
    load_weights_into,
    read_meta,
    remove_stale,
    save_checkpoint,
)
from afp.masker.config import ConfigError, MaskerConfig, TrainConfig
from afp.masker.data import TrainClips, ValWindows, collate, split_episodes
from afp.masker.losses import masker_loss
from afp.masker.model import AFPMasker, count_parameters
from afp.masker.sources import Episode, read_source
from afp.masker.text import CachedTextEncoder, build_text_encoder
from afp.metrics import soft_iou

LOG_FILE = "log.jsonl"
CURVES_FILE = "curves.png"
CONFIG_FILE = "config.yaml"


class MaskerTrainingError(UserError, RuntimeError):
    """Training cannot go on (a non-finite loss); the last checkpoint is kept."""


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path
    steps: int
    epochs_done: int
    val: dict[str, Any] | None
    weights_source: str
    history: list[dict[str, Any]] = field(default_factory=list)


def build_model(cfg: MaskerConfig, text_dim: int) -> tuple[AFPMasker, MaskerConfig]:
    """The model for ``cfg`` with ``text_dim`` filled in (an explicit, different ``text_dim`` is an error)."""
    if cfg.text_dim is not None and cfg.text_dim != text_dim:
        raise ConfigError(f"model.text_dim={cfg.text_dim} but text encoder {cfg.text_encoder!r} gives {text_dim}-d embeddings")
    cfg = cfg.model_copy(update={"text_dim": text_dim})
    return AFPMasker(cfg), cfg


def param_groups(model: AFPMasker, cfg: TrainConfig) -> list[dict[str, Any]]:
    groups: dict[str, list[torch.nn.Parameter]] = {"backbone": [], "offsets": [], "rest": []}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if name.startswith("backbone."):
            groups["backbone"].append(p)
        elif "sampling_offsets" in name or "reference_points" in name:
            groups["offsets"].append(p)
        else:
            groups["rest"].append(p)
    lrs = {"backbone": cfg.lr_backbone, "offsets": cfg.lr * cfg.lr_offsets_mult, "rest": cfg.lr}
    return [{"params": ps, "lr": lrs[k], "base_lr": lrs[k], "name": k} for k, ps in groups.items() if ps]


def lr_factor(cfg: TrainConfig, epoch: int) -> float:
    return cfg.lr_drop_factor ** sum(1 for e in cfg.lr_drop_epochs if epoch >= e)


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    return torch.randperm(n, generator=g).tolist()


@torch.no_grad()
def evaluate(model: AFPMasker, windows: ValWindows, text: CachedTextEncoder, default_prompt: str,
             device: str | torch.device = "cpu", progress: Callable[[], None] | None = None) -> dict[str, Any]:
    """Soft-IoU (``sum(XY) / sum(X + Y - XY)``) and MAE per frame, averaged per scenario and overall."""
    was_training = model.training
    model.eval()
    per: dict[str, dict[str, list[float]]] = {}
    for i in range(len(windows)):
        clip, keep_from = windows.get(i)
        batch = collate([clip], default_prompt)
        emb = text.encode(batch["prompts"]).to(device)
        pred = model.predict(batch["frames"].to(device), emb, batch["has_text"].to(device))[0, keep_from:].cpu()
        gt = batch["masks"][0, keep_from:]
        ious = soft_iou(pred.flatten(1), gt.flatten(1), rescale="none")
        maes = (pred - gt).abs().flatten(1).mean(1)
        d = per.setdefault(clip.scenario, {"soft_iou": [], "mae": []})
        d["soft_iou"] += [float(v) for v in ious]
        d["mae"] += [float(v) for v in maes]
        if progress:
            progress()
    model.train(was_training)
    scen = {s: {"soft_iou": sum(v["soft_iou"]) / len(v["soft_iou"]), "mae": sum(v["mae"]) / len(v["mae"]),
                "frames": len(v["mae"])} for s, v in per.items()}
    frames = sum(v["frames"] for v in scen.values())
    out: dict[str, Any] = {"per_scenario": scen, "frames": frames}
    if frames:
        out["soft_iou"] = sum(v["soft_iou"] * v["frames"] for v in scen.values()) / frames
        out["mae"] = sum(v["mae"] * v["frames"] for v in scen.values()) / frames
    return out


@torch.no_grad()
def recalibrate_batchnorm(model: torch.nn.Module, batches: Iterable[dict], device: str | torch.device = "cpu") -> int:
    """Recompute every BatchNorm's running statistics as a plain average over ``batches`` ("precise BN").

    Running averages with momentum lag behind weights that move quickly (small data, high learning
    rate); evaluation then sees stale statistics and scores far below the training fit. Recomputing
    them with the final weights removes that gap. Parameters and the torch RNG are left untouched.
    Returns the number of batches used.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns:
        return 0
    rng = torch.get_rng_state()
    was_training = model.training
    momenta = [bn.momentum for bn in bns]
    saved = [(bn.running_mean.clone(), bn.running_var.clone(), bn.num_batches_tracked.clone()) for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average
    model.train()
    n = 0
    for batch in batches:
        model(batch["frames"].to(device), batch["emb"].to(device), batch["has_text"].to(device))
        n += 1
    for bn, mom, (mean, var, count) in zip(bns, momenta, saved):
        bn.momentum = mom
        if n == 0:
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(var)
            bn.num_batches_tracked.copy_(count)
    model.train(was_training)
    torch.set_rng_state(rng)
    return n


def plot_curves(log_path: Path, out_png: Path) -> None:
    """Training loss per step and validation Soft-IoU / MAE per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for line in log_path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a row torn by a kill mid-append
            continue
    tr = [r for r in rows if r.get("kind") == "train"]
    va = [r for r in rows if r.get("kind") == "val" and "soft_iou" in r]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    if tr:
        axes[0].plot([r["step"] for r in tr], [r["loss"] for r in tr], label="total")
        for k in ("focal", "dice", "temporal"):
            axes[0].plot([r["step"] for r in tr], [r[k] for r in tr], label=k, alpha=0.7)
        axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss")
    if tr:
        axes[0].legend(fontsize=8)
    if va:
        axes[1].plot([r["step"] for r in va], [r["soft_iou"] for r in va], "o-", label="Soft-IoU")
        axes[1].plot([r["step"] for r in va], [r["mae"] for r in va], "s-", label="MAE")
    axes[1].set_xlabel("step")
    axes[1].set_title("validation")
    if va:
        axes[1].legend(fontsize=8)
    fig.tight_layout()
    atomic_write_with(out_png, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    plt.close(fig)


def _load_data(cfg: TrainConfig) -> tuple[list[Episode], list[Episode]]:
    d = cfg.data
    kw = {}
    kind = d.source
    if kind in ("auto", "lerobot"):
        from afp.masker.sources import is_lerobot_dataset

        if kind == "lerobot" or (d.root and is_lerobot_dataset(d.root)):
            kw = {"repo_id": d.repo_id, "mask_store": d.mask_store, "cameras": d.cameras}
    episodes = read_source(d.root, kind, **kw)
    if d.val_root:
        return episodes, read_source(d.val_root, kind, **kw)
    return split_episodes(episodes, d.val_fraction, cfg.seed)


def _append_log(path: Path, row: dict[str, Any]) -> None:
    with storage_errors(path, "append to"), path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def _truncate_log(path: Path, step: int) -> None:
    """Drop log rows written after the checkpoint a run resumes from."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if line.strip() and json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except (json.JSONDecodeError, AttributeError):  # a row torn by a kill mid-append
            continue
    atomic_write_text(path, "".join(line + "\n" for line in keep))


def train(cfg: TrainConfig, *, resume: bool = False, console=None) -> TrainResult:
    """Train the masker as configured; returns where the final checkpoint is and the last validation."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = console or Console()
    run = Path(cfg.out_dir)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)

    train_eps, val_eps = _load_data(cfg)  # before the run folder is made: bad data leaves nothing behind
    if resume and not any((run / "checkpoints").glob("step_*")):
        raise MaskerCheckpointError(f"--resume: {run} has no checkpoints to resume from; drop --resume to start a new run")
    with storage_errors(run, "create the run folder"):
        run.mkdir(parents=True, exist_ok=True)
    for stale in remove_stale(run):
        console.print(f"removed {stale.name}, left by a checkpoint save that was killed")
    text = CachedTextEncoder(build_text_encoder(cfg.model.text_encoder), run / "text_cache.safetensors")
    model, mcfg = build_model(cfg.model, text.dim)
    model.to(cfg.device).train()
    optim = torch.optim.AdamW(param_groups(model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    clips = TrainClips(train_eps, cfg.data, mcfg.num_frames, cfg.seed)
    windows = ValWindows(val_eps, cfg.data.short_side, mcfg.num_frames) if val_eps else None
    log_path = run / LOG_FILE

    epoch, batch_pos, step = 0, 0, 0
    if resume:
        ckpt = latest_checkpoint(run, warn=lambda m: console.print(f"warning: {m}"))
        if ckpt is None:
            raise MaskerCheckpointError(f"--resume: {run} has no checkpoints to resume from")
        meta = read_meta(ckpt)
        saved = MaskerConfig.model_validate(meta["model"]).model_dump(exclude={"backbone_pretrained"})
        if saved != mcfg.model_dump(exclude={"backbone_pretrained"}):
            diff = {k: (saved[k], v) for k, v in mcfg.model_dump(exclude={"backbone_pretrained"}).items() if saved.get(k) != v}
            raise MaskerCheckpointError(f"--resume: model config differs from checkpoint {ckpt} (checkpoint, now): {diff}")
        load_weights_into(model, load_state(ckpt), str(ckpt))
        st = load_trainer_state(ckpt, optim)
        epoch, batch_pos, step = int(st["epoch"]), int(st["batch"]), int(st["step"])
        random.setstate(tuple(tuple(x) if isinstance(x, list) else x for x in st["python_rng"]))
        _truncate_log(log_path, step)
        console.print(f"resuming from {ckpt} (epoch {epoch}, step {step})")
    elif log_path.exists():
        log_path.unlink()
    atomic_write_text(run / CONFIG_FILE, yaml.safe_dump(cfg.model_dump(), sort_keys=False))

    n_params = count_parameters(model)
    console.print(f"masker: {n_params / 1e6:.2f}M parameters, backbone {model.weights_source}, text encoder "
                  f"{text.name} ({text.dim}-d); {len(train_eps)} train / {len(val_eps)} val episodes, "
                  f"{len(clips)} clips per epoch, batch {cfg.batch_size}")
    if not resume:
        _append_log(log_path, {"kind": "start", "step": 0, "params": n_params, "backbone": model.weights_source,
                               "text_encoder": text.name, "train_episodes": len(train_eps), "val_episodes": len(val_eps)})

    n_batches = (len(clips) + cfg.batch_size - 1) // cfg.batch_size
    last_val: dict[str, Any] | None = None
    ckpt_path: Path | None = None
    history: list[dict[str, Any]] = []
    stop = cfg.max_steps is not None and step >= cfg.max_steps

    def calibration_batches() -> Iterator[dict]:
        """Training clips drawn with their own seed key, so data order and resume are unaffected."""
        order = epoch_order(len(clips), cfg.seed + 7919, step)
        for b in range(min(cfg.bn_recalibration_batches, n_batches)):
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            batch = collate([clips.get(i, -1 - step) for i in idx], mcfg.default_prompt)
            batch["emb"] = text.encode(batch["prompts"])
            yield batch

    calibrated_at = -1

    def calibrate() -> None:
        nonlocal calibrated_at
        if cfg.bn_recalibration_batches > 0 and calibrated_at != step:
            recalibrate_batchnorm(model, calibration_batches(), cfg.device)
            calibrated_at = step

    def checkpoint() -> Path:
        calibrate()
        extra = {"train": cfg.model_dump(), "step": step, "epoch": epoch, "weights_source": model.weights_source,
                 "text_encoder": text.name, "val": last_val}
        state = {"epoch": epoch, "batch": batch_pos, "step": step, "python_rng": random.getstate()}
        text.save()
        path = save_checkpoint(run / "checkpoints" / f"step_{step:07d}", model, mcfg, extra=extra, optimizer=optim,
                               trainer_state=state)
        old = sorted(p for p in (run / "checkpoints").glob("step_*") if p.is_dir() and p != path)
        for stale in old[: max(0, len(old) + 1 - cfg.keep_checkpoints)]:
            shutil.rmtree(stale, ignore_errors=True)
        return path

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), console=console, disable=not cfg.progress, transient=False) as prog:
        task = prog.add_task("train", total=n_batches, info="")
        while epoch < cfg.epochs and not stop:
            factor = lr_factor(cfg, epoch)
            for g in optim.param_groups:
                g["lr"] = g["base_lr"] * factor
            order = epoch_order(len(clips), cfg.seed, epoch)
            prog.update(task, description=f"epoch {epoch + 1}/{cfg.epochs}", completed=batch_pos, total=n_batches)
            t0 = time.perf_counter()
            while batch_pos < n_batches:
                idx = order[batch_pos * cfg.batch_size : (batch_pos + 1) * cfg.batch_size]
                batch = collate([clips.get(i, epoch) for i in idx], mcfg.default_prompt)
                emb = text.encode(batch["prompts"]).to(cfg.device)
                logits = model(batch["frames"].to(cfg.device), emb, batch["has_text"].to(cfg.device))
                loss, parts = masker_loss(logits, batch["masks"].to(cfg.device), focal_weight=cfg.focal_weight,
                                          dice_weight=cfg.dice_weight, temporal_weight=cfg.temporal_weight,
                                          alpha=cfg.focal_alpha, gamma=cfg.focal_gamma)
                if not math.isfinite(parts["loss"]):
                    raise MaskerTrainingError(
                        f"step {step + 1}: the masker loss is {parts['loss']} (NaN/inf masks or frames in the data, or "
                        f"a learning rate too high); stopping, the last checkpoint is kept: fix the data or lower --set lr")
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optim.step()
                step += 1
                batch_pos += 1
                prog.update(task, advance=1, info=f"loss {parts['loss']:.4f}")
                if step % cfg.log_every == 0 or batch_pos == n_batches:
                    row = {"kind": "train", "step": step, "epoch": epoch, **parts,
                           "lr": optim.param_groups[-1]["lr"], "sec_per_step": (time.perf_counter() - t0) / max(1, batch_pos)}
                    _append_log(log_path, row)
                    history.append(row)
                if cfg.max_steps is not None and step >= cfg.max_steps:
                    stop = True
                    break
            epoch_done = batch_pos >= n_batches
            if epoch_done:
                epoch += 1
                batch_pos = 0
            if windows is not None and (stop or (epoch_done and epoch % cfg.val_every == 0)):
                calibrate()
                vtask = prog.add_task("validate", total=len(windows), info="")
                last_val = evaluate(model, windows, text, mcfg.default_prompt, cfg.device,
                                    progress=lambda: prog.advance(vtask))
                prog.remove_task(vtask)
                row = {"kind": "val", "step": step, "epoch": epoch, **{k: v for k, v in last_val.items()}}
                _append_log(log_path, row)
                history.append(row)
                if "soft_iou" in last_val:
                    prog.console.print(f"epoch {epoch}: val Soft-IoU {last_val['soft_iou']:.3f}, MAE {last_val['mae']:.4f}")
            if stop or epoch >= cfg.epochs or (epoch_done and epoch % cfg.save_every == 0):
                ckpt_path = checkpoint()
    if ckpt_path is None:
        ckpt_path = checkpoint()
    plot_curves(log_path, run / CURVES_FILE)
    console.print(f"checkpoint: {ckpt_path}")
    return TrainResult(run, ckpt_path, step, epoch, last_val, model.weights_source, history)
