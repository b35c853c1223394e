"""The generic AFP fine-tuning loop: any adapter, the AFP loss, one-sided PCGrad, exact resume.

The loop is deliberately plain — the same four library calls a custom trainer makes
(``adapter.forward``, ``pool_mask_to_grid``, ``afp_loss``, ``afp_backward``) plus the bookkeeping a long
run needs: seeded deterministic batches, safetensors checkpoints, JSONL + PNG logs, a progress bar,
and a final save in the policy's native format.
"""

from __future__ import annotations

import json
import math
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.utils.data import DataLoader

from afp.atomic import atomic_write_text, storage_errors
from afp.checkpoint import (
    CheckpointError,
    fingerprint,
    has_checkpoints,
    latest_checkpoint,
    load_checkpoint,
    remove_stale,
    save_checkpoint,
)
from afp.config import RESUMABLE_CHANGES, FinetuneConfig
from afp.curves import plot_curves, read_jsonl
from afp.data import MaskedLeRobotDataset, StepBatches, load_metadata
from afp.errors import UserError
from afp.grounding import afp_loss, pool_mask_to_grid
from afp.mask_store import mask_feature_key
from afp.pcgrad import afp_backward
from afp.plugins import get_adapter
from afp.protocol import adapter_info, check_attention


class TrainingError(UserError, RuntimeError):
    """Training cannot go on (NaN loss, bad batch); the last checkpoint is kept."""


@dataclass
class FinetuneResult:
    output_dir: Path
    steps_done: int
    policy_dir: Path | None
    first: dict[str, float] = field(default_factory=dict)
    last: dict[str, float] = field(default_factory=dict)
    projections: int = 0
    interrupted: bool = False
    #: The signal (``signal.SIGTERM``, ``signal.SIGINT``) that stopped the run, if one did.
    stop_signal: int | None = None


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_optimizer(params: list[torch.nn.Parameter], cfg: FinetuneConfig) -> torch.optim.Optimizer:
    o = cfg.optim
    if o.name == "adamw":
        return torch.optim.AdamW(params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    if o.name == "adam":
        return torch.optim.Adam(params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    return torch.optim.SGD(params, lr=o.lr, momentum=o.momentum, weight_decay=o.weight_decay)


def make_scheduler(opt: torch.optim.Optimizer, cfg: FinetuneConfig) -> torch.optim.lr_scheduler.LambdaLR:
    s, total = cfg.schedule, cfg.steps

    def factor(step: int) -> float:
        if s.warmup_steps and step < s.warmup_steps:
            return (step + 1) / s.warmup_steps
        if s.name == "constant":
            return 1.0
        progress = min(1.0, (step - s.warmup_steps) / max(1, total - s.warmup_steps))
        if s.name == "cosine":
            return s.min_lr_ratio + (1 - s.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
        return s.min_lr_ratio + (1 - s.min_lr_ratio) * (1 - progress)

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def _check_resume_config(saved: dict[str, Any], current: FinetuneConfig) -> None:
    now = current.model_dump(mode="json")
    diffs = [k for k in now if k not in RESUMABLE_CHANGES and saved.get(k) != now[k]]
    if diffs:
        detail = "; ".join(f"{k}: checkpoint {saved.get(k)!r} vs now {now[k]!r}" for k in diffs)
        raise CheckpointError(f"cannot resume: the run configuration changed ({detail})")


class _Window:
    """Running means between log lines."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, **values: float) -> None:
        for k, v in values.items():
            if v is None or (isinstance(v, float) and math.isnan(v)):
                continue
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
            self.counts[k] = self.counts.get(k, 0) + 1

    def mean(self, k: str) -> float | None:
        return self.sums[k] / self.counts[k] if self.counts.get(k) else None

    def total(self, k: str) -> float:
        return self.sums.get(k, 0.0)


def finetune(
    cfg: FinetuneConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    stop_after: int | None = None,
) -> FinetuneResult:
    """Run (or resume) one fine-tuning run as configured. ``stop_after`` ends early (tests of resume).

    SIGTERM (what schedulers send on preemption) and SIGINT finish the current step, save a checkpoint and
    return with ``interrupted=True``; a second signal stops at once (the last checkpoint is kept). Resuming
    reproduces the uninterrupted run bit for bit on the CPU; on a GPU only with deterministic kernels (see
    :mod:`afp.checkpoint`).
    """
    out = Path(cfg.output_dir)
    with storage_errors(out, "create the output folder"):
        out.mkdir(parents=True, exist_ok=True)
    for stale in remove_stale(out):
        log(f"removed {stale}, left by a checkpoint save that was interrupted")
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)

    adapter = get_adapter(cfg.adapter)
    meta = load_metadata(cfg.dataset)
    # Policy options reach both paths: a pretrained load needs them too (e.g. where a policy's code lives).
    options = dict(cfg.policy)
    if adapter_info(adapter).checkpoint_format == "lerobot":
        # LeRobot configs carry the device, and their processors move batches there: it must be the run's.
        options.setdefault("device", cfg.device)
    policy = (adapter.load_policy(cfg.pretrained, meta, **options) if cfg.pretrained
              else adapter.build_policy(meta, options))
    policy.to(device)
    policy.train()
    named = adapter.trainable_parameters(policy)
    if not named:
        raise TrainingError(f"adapter {cfg.adapter!r} reports no trainable parameters")
    params = [p for _, p in named]
    fp = fingerprint(cfg.adapter, named)
    optimizer = make_optimizer(params, cfg)
    scheduler = make_scheduler(optimizer, cfg)

    cameras = adapter.camera_keys(policy)
    dataset = MaskedLeRobotDataset(
        cfg.dataset,
        cameras=cameras,
        delta_timestamps=adapter.delta_timestamps(policy, meta),
        masks=cfg.masks,
        require_masks=cfg.afp.measured,
        episodes=cfg.episodes,
    )

    start = 0
    log_path = out / "log.jsonl"
    if resume:
        ckpt = latest_checkpoint(out, warn=lambda m: log(f"warning: {m}"))
        if ckpt is None:
            raise CheckpointError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        state = load_checkpoint(ckpt, named_params=named, optimizer=optimizer, scheduler=scheduler, fp=fp,
                                verified=True)
        _check_resume_config(state.config, cfg)
        start = state.step
        projections_total = int(state.extra.get("projections", 0))
        log(f"resumed from {ckpt} at step {start}")
        rows = [r for r in read_jsonl(log_path) if r.get("step", 0) <= start]
        atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in rows))
    else:
        if has_checkpoints(out):
            raise CheckpointError(f"{out} already holds checkpoints: pass --resume to continue, or choose a new output_dir")
        projections_total = 0
        atomic_write_text(log_path, "")
    atomic_write_text(out / "config.yaml", cfg.to_yaml())
    log(f"adapter {cfg.adapter}: {sum(p.numel() for p in params):,} trainable parameters "
        f"({len(named)} tensors), cameras {cameras}, {len(dataset)} frames, masks from "
        f"{getattr(dataset.source, 'root', dataset.source)}")

    loader = DataLoader(
        StepBatches(dataset, batch_size=cfg.batch_size, seed=cfg.seed, first_step=start, last_step=cfg.steps),
        batch_size=None, shuffle=False, num_workers=cfg.num_workers,
        persistent_workers=False,
        # Its own generator: creating the iterator draws a base seed, which must not consume the global RNG
        # (dropout, VAE sampling) or a resumed run would diverge from an uninterrupted one.
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    result = FinetuneResult(out, start, None, projections=projections_total)
    window = _Window()
    stop = _StopSignals()

    def checkpoint(step: int) -> None:
        save_checkpoint(out, step=step, named_params=named, optimizer=optimizer, scheduler=scheduler,
                        config=cfg.model_dump(mode="json"), fp=fp, extra={"projections": result.projections},
                        keep=cfg.keep_checkpoints)

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(TextColumn("[bold]finetune {task.fields[adapter]}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[stats]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                   disable=not progress, transient=False)
    step = start
    last_saved = start if resume else -1
    early = False
    try:
        with stop, bar:
            task = bar.add_task("train", total=cfg.steps, completed=start, adapter=cfg.adapter, stats="")
            t_last = time.perf_counter()
            batches = iter(loader)
            while stop.signum is None:
                try:
                    raw = next(batches)
                except StopIteration:
                    break
                except Exception:
                    if stop.signum is None:
                        raise
                    break  # a terminal's Ctrl-C also reaches loader workers; the state after `step` is intact
                t0 = time.perf_counter()
                stats = _train_step(adapter, policy, raw, cameras, cfg, named, params, optimizer, scheduler, step, device)
                stats["step_time"] = time.perf_counter() - t0
                result.projections += int(stats.get("projected", 0) or 0)
                window.add(**stats)
                step += 1
                if step == start + 1:
                    result.first = {k: v for k, v in stats.items() if isinstance(v, float)}
                if step % cfg.log_every == 0 or step == cfg.steps:
                    row = _log_row(step, window, result.projections, scheduler, time.perf_counter() - t_last)
                    t_last = time.perf_counter()
                    with log_path.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    result.last = {k: v for k, v in row.items() if isinstance(v, float)}
                    window = _Window()
                    bar.update(task, stats=_bar_text(row))
                bar.update(task, completed=step)
                if step % cfg.save_every == 0 or step == cfg.steps:
                    checkpoint(step)
                    last_saved = step
                if stop_after is not None and step >= stop_after:
                    early = True
                    break
            result.stop_signal = stop.signum
            result.interrupted = early or (stop.signum is not None and step < cfg.steps)
            if result.interrupted and last_saved != step:
                checkpoint(step)  # a second signal during this save stops at once; the previous one is kept
    finally:
        plot_curves(read_jsonl(log_path), out / "curves.png", title=f"{cfg.adapter} lam={cfg.afp.lam} mode={cfg.afp.mode}")
    result.steps_done = step
    if result.interrupted:
        why = f" by {signal.Signals(result.stop_signal).name}" if result.stop_signal is not None else ""
        log(f"stopped{why} at step {step}; checkpoint saved. Resume with: afp finetune --resume --output-dir {out} ...")
        return result
    policy.eval()
    policy_dir = out / "policy"
    adapter.save_policy(policy, str(policy_dir))
    result.policy_dir = policy_dir
    atomic_write_text(out / "summary.json", json.dumps({
        "steps": step, "first": result.first, "last": result.last, "projections": result.projections,
        "projection_rate": result.projections / max(1, step) if cfg.afp.mode == "pcgrad" else None,
        "policy_dir": str(policy_dir),
    }, indent=2))
    log(f"done: {step} steps; policy saved in {policy_dir} (native format); curves in {out / 'curves.png'}")
    return result


class _StopSignals:
    """While active, SIGTERM and SIGINT ask the loop to stop after the current step (``signum`` is set).

    A second signal restores the previous handlers and re-raises itself, so it acts at once (SIGINT:
    ``KeyboardInterrupt``, SIGTERM: the default termination). Only the main thread can install handlers;
    elsewhere this does nothing.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
            return
        self._restore()
        signal.raise_signal(signum)

    def _restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._old = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        self._restore()


def _train_step(adapter: Any, policy: torch.nn.Module, raw: dict[str, Any], cameras: list[str], cfg: FinetuneConfig,
                named: list, params: list, optimizer: torch.optim.Optimizer, scheduler: Any, step: int,
                device: torch.device) -> dict[str, float]:
    masks = {c: raw[mask_feature_key(c)] for c in cameras if mask_feature_key(c) in raw}
    batch = adapter.preprocess(policy, raw)
    active = cfg.afp.active
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.amp == "bf16"):
        out = adapter.forward(policy, batch, capture=cfg.afp.measured)
    stats: dict[str, float] = {"action_loss": float(out.action_loss.detach())}
    if not math.isfinite(stats["action_loss"]):
        raise TrainingError(f"step {step}: action loss is {stats['action_loss']}; stopping (last checkpoint kept)")
    gl = _grounding_loss(cfg, out, masks) if cfg.afp.measured else None  # monitored only when not active
    if gl is not None:
        stats.update(afp_loss=gl.item(), empty_masks=float(gl.n_empty_mask), zero_attention=float(gl.n_zero_attention))
    if active:
        try:
            pc = afp_backward(out.action_loss, gl, named, lam=cfg.afp.lam, mode=cfg.afp.mode)  # type: ignore[arg-type]
        except FloatingPointError as e:
            raise TrainingError(f"step {step}: {e}; stopping (last checkpoint kept)") from e
        if cfg.afp.mode == "pcgrad":
            stats.update(cosine=pc.cosine, projected=float(pc.projected), g_act_norm=pc.g_act_norm, g_afp_norm=pc.g_afp_norm)
    else:
        out.action_loss.backward()
    for k, v in out.info.items():
        if isinstance(v, (int, float)) and k not in stats:
            stats[f"info.{k}"] = float(v)
    if cfg.optim.grad_clip is not None:
        gn = torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
        stats["grad_norm"] = float(gn)
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return stats


def _grounding_loss(cfg: FinetuneConfig, out: Any, masks: dict[str, torch.Tensor]) -> Any:
    if out.attention is None:
        raise TrainingError(f"adapter {cfg.adapter!r} returned no attention although capture was requested")
    check_attention(out.attention, out.grid)
    w = pool_mask_to_grid(masks, out.grid).to(out.attention.device)
    att = out.layer_attention if cfg.afp.per_layer and out.layer_attention is not None else out.attention
    if not cfg.afp.active:
        att = att.detach()
    return afp_loss(att, w, reduction=cfg.afp.reduction, per_layer=cfg.afp.per_layer, eps=cfg.afp.eps,
                    detach_normaliser=cfg.afp.detach_normaliser)


def _log_row(step: int, w: _Window, projections: int, scheduler: Any, elapsed: float) -> dict[str, Any]:
    row: dict[str, Any] = {"step": step}
    for k in ("action_loss", "afp_loss", "cosine", "g_act_norm", "g_afp_norm", "grad_norm", "step_time"):
        v = w.mean(k)
        if v is not None:
            row[k] = v
    n = w.counts.get("action_loss", 0)
    if "projected" in w.counts:
        row["projections_window"] = int(w.total("projected"))
        row["projection_rate"] = w.total("projected") / max(1, w.counts["projected"])
        row["projections_total"] = projections
        row["projection_rate_total"] = projections / max(1, step)
    if "empty_masks" in w.counts:
        row["empty_mask_samples"] = int(w.total("empty_masks"))
        row["zero_attention_samples"] = int(w.total("zero_attention"))
    row["lr"] = float(scheduler.get_last_lr()[0])
    row["steps_in_window"] = n
    row["wall_s"] = elapsed
    return row


def _bar_text(row: dict[str, Any]) -> str:
    parts = [f"act {row['action_loss']:.4f}"]
    if "afp_loss" in row:
        parts.append(f"afp {row['afp_loss']:.4f}")
    if "cosine" in row:
        parts.append(f"cos {row['cosine']:+.2f} proj {row.get('projection_rate', 0):.0%}")
    return " | ".join(parts)
