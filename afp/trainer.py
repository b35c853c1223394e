"""The generic AFP fine-tuning loop: any adapter, the AFP loss, one-sided PCGrad, exact resume.

The loop is deliberately plain — the same four library calls a custom trainer makes
(``adapter.forward``, ``pool_mask_to_grid``, ``afp_loss``, ``afp_backward``) plus the bookkeeping a long
run needs: seeded deterministic batches, safetensors checkpoints, JSONL + PNG logs, a progress bar,
and a final save in the policy's native format.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from pydantic import ValidationError
from torch.utils.data import DataLoader

from afp.atomic import atomic_write_text, fsync_dir, fsync_tree, remove_stale_temps, replacing_dir, storage_errors
from afp.checkpoint import (
    CheckpointError,
    fingerprint,
    has_checkpoints,
    latest_checkpoint,
    load_checkpoint,
    remove_stale,
    rng_state,
    save_checkpoint,
)
from afp.config import RESUMABLE_CHANGES, FinetuneConfig
from afp.curves import plot_curves, read_jsonl
from afp.data import SAMPLE_SEEDS_KEY, MaskedLeRobotDataset, ShardedStepBatches, load_metadata
from afp.errors import UserError
from afp.grounding import afp_loss, pool_mask_to_grid
from afp.kit.draws import sample_seeds
from afp.mask_store import mask_feature_key
from afp.pcgrad import (
    Gram,
    PCGradSchedule,
    afp_backward,
    combine,
    gramian,
    is_conflict,
    pcgrad_coefficients,
    take_grads,
)
from afp.plugins import get_adapter
from afp.protocol import adapter_info, check_attention
from afp.run_log import RunLoggers, check_loggers

#: How checkpoints' runs draw randomness: re-seeded per (seed, step, rank) (:func:`step_seed`), and a
#: flow-matching policy's noise and time per (seed, step, global-batch position) (:mod:`afp.kit.draws`).
#: "per-step" checkpoints (before per-sample draws) also resume under another world size.
RNG_SCHEME = "per-sample"
_WORLD_FREE_RNG = ("per-step", "per-sample")


class TrainingError(UserError, RuntimeError):
    """Training cannot go on (NaN loss, bad batch); the last checkpoint is kept."""


class NonFiniteStep(TrainingError):
    """This step's losses or gradients are not finite; every rank raises it at the same step (from reduced values).

    ``stop``: whether the step's collective stop flag was set (a skipped step must not lose it).
    """

    def __init__(self, message: str, stop: bool = False) -> None:
        super().__init__(message)
        self.stop = stop


@dataclass
class FinetuneResult:
    output_dir: Path
    steps_done: int
    policy_dir: Path | None
    first: dict[str, float] = field(default_factory=dict)
    last: dict[str, float] = field(default_factory=dict)
    projections: int = 0
    #: Steps skipped for non-finite losses or gradients (``skip_nonfinite``).
    skipped: int = 0
    interrupted: bool = False
    #: The signal (``signal.SIGTERM``, ``signal.SIGINT``) that stopped the run, if one did.
    stop_signal: int | None = None


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def step_seed(seed: int, step: int, rank: int) -> int:
    """The seed of (run seed, step, rank): every training step re-seeds all generators with it.

    So a step's randomness (dropout, sampled noise, augmentation in the main process) is a pure function of
    where it stands in the run, not of the generators' history: a resume needs no saved RNG stream, and a
    resume on another number of processes continues as an uninterrupted run of that number would from
    this step (exactly the one-process run wherever the policy's training draws nothing at random).
    """
    return int(np.random.SeedSequence([seed & (2**64 - 1), step, rank]).generate_state(1, np.uint64)[0])


@dataclass
class DistContext:
    """Where this process stands in a multi-process run (``world == 1``: a plain single-process run)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False  # this run initialised the process group, so it also destroys it

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def sum_(self, t: torch.Tensor) -> torch.Tensor:
        """All-reduce (sum) in place; a no-op in one process."""
        if self.active:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t


def init_distributed(device: str) -> DistContext:
    """Join the process group that ``torchrun`` / ``accelerate launch`` describe in the environment.

    ``WORLD_SIZE`` unset or 1: one process, nothing initialised. A group someone already initialised (a
    user's own launcher) is used as it is. Backend: NCCL for CUDA, gloo otherwise.
    """
    if dist.is_available() and dist.is_initialized():
        world = dist.get_world_size()
        return DistContext(dist.get_rank(), world, int(os.environ.get("LOCAL_RANK", dist.get_rank())))
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return DistContext()
    missing = [k for k in ("RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise TrainingError(f"WORLD_SIZE={world} but {', '.join(missing)} not set: start multi-process runs with "
                            "torchrun (or accelerate launch), which set them")
    backend = "nccl" if device.startswith("cuda") else "gloo"
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend)
    return DistContext(dist.get_rank(), dist.get_world_size(), local_rank, owns_group=True)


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
    """Refuse a resume whose configuration changed; fields added since the checkpoint compare at their defaults."""
    now = current.model_dump(mode="json")
    try:  # a checkpoint from before a new field (e.g. afp.pcgrad_every) holds what that field's default means
        saved = FinetuneConfig.model_validate(saved).model_dump(mode="json")
    except ValidationError:
        pass  # compared as saved: the differences are listed below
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

    Under ``torchrun`` (``WORLD_SIZE > 1``) every process runs this function: each draws its share of the
    step's global batch, the gradients are summed over processes before the PCGrad projection (so every
    rank applies the same update), a stop signal is agreed on each step, and rank 0 alone writes the logs,
    checkpoints (with every rank's RNG state) and the policy. See docs/distributed.md.
    """
    ctx = init_distributed(cfg.device)
    if cfg.fsdp:
        from afp.fsdp import check_launch

        check_launch(ctx.world)
    try:
        return _finetune(cfg, ctx, resume=resume, progress=progress, log=log, stop_after=stop_after)
    finally:
        if ctx.owns_group:
            dist.destroy_process_group()


def _finetune(cfg: FinetuneConfig, ctx: DistContext, *, resume: bool, progress: bool, log: Callable[[str], None],
              stop_after: int | None) -> FinetuneResult:
    if not ctx.main:
        log, progress = (lambda m: None), False
    check_loggers(cfg.log)  # every rank: all refuse together, before anything is written
    out = Path(cfg.output_dir)
    if ctx.main:
        with storage_errors(out, "create the output folder"):
            out.mkdir(parents=True, exist_ok=True)
        for stale in remove_stale(out) + remove_stale_temps(out, (_POLICY_WRITING,)):
            log(f"removed {stale}, left by a save that was interrupted")
    seed_everything(cfg.seed)
    run_device = cfg.device
    if ctx.active and cfg.device.startswith("cuda"):
        run_device = f"cuda:{ctx.local_rank}"  # one GPU per process
    device = torch.device(run_device)

    adapter = get_adapter(cfg.adapter)
    meta = load_metadata(cfg.dataset)
    # Policy options reach both paths: a pretrained load needs them too (e.g. where a policy's code lives).
    options = dict(cfg.policy)
    if adapter_info(adapter).checkpoint_format == "lerobot":
        # LeRobot configs carry the device, and their processors move batches there: it must be the run's.
        options.setdefault("device", run_device)
    policy = (adapter.load_policy(cfg.pretrained, meta, **options) if cfg.pretrained
              else adapter.build_policy(meta, options))
    policy.to(device)
    policy.train()
    named = adapter.trainable_parameters(policy)
    if not named:
        raise TrainingError(f"adapter {cfg.adapter!r} reports no trainable parameters")
    params = [p for _, p in named]
    if ctx.active:
        with torch.no_grad():
            for p in params:  # the same seed builds the same weights; rank 0's are made the reference anyway
                dist.broadcast(p.data, src=0)
    if cfg.fsdp:  # shards in place: from here on `named` holds the sharded (DTensor) parameters
        from afp import fsdp

        named = fsdp.shard_policy(adapter, policy, named, device, ctx.world)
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
    # afp.pcgrad_every > 1: the approximate K-step option (afp.pcgrad.PCGradSchedule); None = exact PCGrad.
    kstep = PCGradSchedule(cfg.afp.pcgrad_every) if cfg.afp.active and cfg.afp.pcgrad_every > 1 else None
    log_path = out / "log.jsonl"
    trace_path = out / "ranks" / f"rank{ctx.rank}.jsonl"
    if resume:
        ckpt = latest_checkpoint(out, warn=lambda m: log(f"warning: {m}"))
        if ckpt is None:
            raise CheckpointError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        if cfg.fsdp:
            state = fsdp.load_checkpoint(ckpt, policy=policy, named=named, optimizer=optimizer, scheduler=scheduler,
                                         fp=fp, rank=ctx.rank, world=ctx.world, verified=True)
        else:
            state = load_checkpoint(ckpt, named_params=named, optimizer=optimizer, scheduler=scheduler, fp=fp,
                                    verified=True, rank=ctx.rank, world_size=ctx.world)
        _check_resume_config(state.config, cfg)
        if state.world_size != ctx.world and state.extra.get("rng") not in _WORLD_FREE_RNG:
            raise CheckpointError(
                f"checkpoint {ckpt} was written by {state.world_size} process(es) before randomness was drawn per "
                f"step, so it resumes only under {state.world_size} (torchrun --nproc-per-node {state.world_size})")
        start = state.step
        projections_total = int(state.extra.get("projections", 0))
        if kstep is not None and "pcgrad_schedule" in state.extra:
            kstep.load_state_dict(state.extra["pcgrad_schedule"])
        skipped_total = int(state.extra.get("skipped", 0))
        first_stats = dict(state.extra.get("first") or {})  # step 1's stats, not this invocation's first step
        moved = (f" (written by {state.world_size} process(es), now {ctx.world}: same global batch)"
                 if state.world_size != ctx.world else "")
        log(f"resumed from {ckpt} at step {start}{moved}")
        if ctx.main:
            rows = [r for r in read_jsonl(log_path) if r.get("step", 0) <= start]
            atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in rows))
        if cfg.rank_trace and trace_path.exists():
            rows = [r for r in read_jsonl(trace_path) if r.get("step", 0) <= start]
            atomic_write_text(trace_path, "".join(json.dumps(r) + "\n" for r in rows))
    else:
        if has_checkpoints(out):
            raise CheckpointError(f"{out} already holds checkpoints: pass --resume to continue, or choose a new output_dir")
        projections_total = skipped_total = 0
        first_stats = {}
        if ctx.main:
            atomic_write_text(log_path, "")
        if cfg.rank_trace:
            trace_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(trace_path, "")
    if ctx.main:
        atomic_write_text(out / "config.yaml", cfg.to_yaml())
    procs = f", {ctx.world} processes" if ctx.active else ""
    log(f"adapter {cfg.adapter}: {sum(p.numel() for p in params):,} trainable parameters "
        f"({len(named)} tensors), cameras {cameras}, {len(dataset)} frames{procs}, masks from "
        f"{getattr(dataset.source, 'root', dataset.source)}")

    loader = DataLoader(
        ShardedStepBatches(dataset, batch_size=cfg.batch_size, seed=cfg.seed, first_step=start, last_step=cfg.steps,
                           accum=cfg.grad_accum, rank=ctx.rank, world=ctx.world),
        batch_size=None, shuffle=False, num_workers=cfg.num_workers,
        persistent_workers=False,
        # Its own generator: creating the iterator draws a base seed, which must not consume the global RNG
        # (dropout, VAE sampling) or a resumed run would diverge from an uninterrupted one.
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    result = FinetuneResult(out, start, None, first=first_stats, projections=projections_total, skipped=skipped_total)
    loggers = (RunLoggers(cfg.log, out, start=start, run_config=cfg.model_dump(mode="json"), name=out.name)
               if ctx.main else None)
    if loggers is not None and loggers.active:
        where = {"tensorboard": f"TensorBoard ({out / 'tensorboard'})", "wandb": f"W&B (project {cfg.log.project})"}
        log(f"logging to {' and '.join(where[k] for k in loggers.active)}")
    window = _Window()
    stop = _StopSignals()

    def checkpoint(step: int) -> None:
        # Collective under torchrun: every rank hands its RNG state to rank 0, which alone writes.
        extra = {"projections": result.projections, "skipped": result.skipped, "rng": RNG_SCHEME, "first": result.first,
                 **({"pcgrad_schedule": kstep.state_dict()} if kstep is not None else {})}
        if cfg.fsdp:  # every rank writes its shards too
            fsdp.save_checkpoint(out, step=step, policy=policy, named=named, optimizer=optimizer, scheduler=scheduler,
                                 config=cfg.model_dump(mode="json"), fp=fp, extra=extra,
                                 keep=cfg.keep_checkpoints, rank=ctx.rank, world=ctx.world)
            return
        states = [rng_state()]
        if ctx.active:
            gathered: list[Any] = [None] * ctx.world
            dist.all_gather_object(gathered, states[0])
            states = gathered
        if ctx.main:
            save_checkpoint(out, step=step, named_params=named, optimizer=optimizer, scheduler=scheduler,
                            config=cfg.model_dump(mode="json"), fp=fp, extra=extra,
                            keep=cfg.keep_checkpoints, rng_states=states if ctx.active else None)
        if ctx.active:
            dist.barrier()  # no rank runs ahead of a checkpoint it may be asked to resume from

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
    in_row = 0  # consecutive skipped (non-finite) steps
    last_saved = start if resume else -1
    early = False
    agreed_stop = False  # under torchrun: some rank was signalled (agreed in the step's all-reduce)
    try:
        with stop, bar:
            task = bar.add_task("train", total=cfg.steps, completed=start, adapter=cfg.adapter, stats="")
            t_last = time.perf_counter()
            batches = iter(loader)
            while not agreed_stop and (ctx.active or stop.signum is None):
                seed_everything(step_seed(cfg.seed, step, ctx.rank))
                try:
                    item = next(batches)
                except StopIteration:
                    break
                except Exception:
                    if stop.signum is None:
                        raise
                    break  # a terminal's Ctrl-C also reaches loader workers; the state after `step` is intact
                t0 = time.perf_counter()
                args = (adapter, policy, item["micro"], item["indices"], cameras, cfg, named, params, optimizer,
                        scheduler, step, device, ctx, stop)
                try:
                    stats, agreed_stop = fsdp.train_step(*args) if cfg.fsdp else _train_step(*args, kstep=kstep)
                    in_row = 0
                except NonFiniteStep as e:
                    optimizer.zero_grad(set_to_none=True)
                    if not cfg.skip_nonfinite:
                        raise TrainingError(f"{e}; stopping (last checkpoint kept); --set skip_nonfinite=true skips "
                                            "such steps instead") from None
                    in_row += 1
                    result.skipped += 1
                    log(f"step {step + 1} skipped: {e} ({in_row} in a row, {result.skipped} in all)")
                    if in_row >= cfg.max_nonfinite_in_row:
                        raise TrainingError(f"{in_row} steps in a row were not finite (limit max_nonfinite_in_row="
                                            f"{cfg.max_nonfinite_in_row}); stopping (last checkpoint kept)") from None
                    with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()": on purpose
                        warnings.simplefilter("ignore", UserWarning)
                        scheduler.step()  # the schedule follows the step count, skipped steps included
                    stats, agreed_stop = {"skipped": 1.0, "action_loss": math.nan}, e.stop
                stats.setdefault("skipped", 0.0)
                stats["step_time"] = time.perf_counter() - t0
                result.projections += int(stats.get("projected", 0) or 0)
                window.add(**stats)
                step += 1
                if cfg.rank_trace:
                    with trace_path.open("a") as f:
                        f.write(json.dumps({"step": step, "rank": ctx.rank, "world": ctx.world, "pid": os.getpid(),
                                            "indices": item["indices"], "projected": stats.get("projected"),
                                            "cosine": stats.get("cosine"), "action_loss": stats["action_loss"]}) + "\n")
                if step == start + 1 and not result.first:  # (a checkpoint from before "first" was kept: this step)
                    result.first = {k: v for k, v in stats.items() if isinstance(v, float)}
                if step % cfg.log_every == 0 or step == cfg.steps:
                    row = _log_row(step, window, result.projections, scheduler, time.perf_counter() - t_last)
                    row["skipped_total"] = result.skipped
                    t_last = time.perf_counter()
                    if ctx.main:
                        with log_path.open("a") as f:
                            f.write(json.dumps(row) + "\n")
                        loggers.scalars(row)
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
            stopped = agreed_stop or stop.signum is not None
            result.interrupted = early or (stopped and step < cfg.steps)
            if result.interrupted and last_saved != step:
                checkpoint(step)  # a second signal during this save stops at once; the previous one is kept
    finally:
        if loggers is not None:
            loggers.close()
        if ctx.main:
            plot_curves(read_jsonl(log_path), out / "curves.png",
                        title=f"{cfg.adapter} lam={cfg.afp.lam} mode={cfg.afp.mode}")
    result.steps_done = step
    if result.interrupted:
        sig = result.stop_signal
        why = f" by {signal.Signals(sig).name}" if sig is not None else (" by a signal to another process"
                                                                         if agreed_stop else "")
        log(f"stopped{why} at step {step}; checkpoint saved. Resume with: afp finetune --resume --output-dir {out} ...")
        return result
    if cfg.fsdp:  # collective: the full weights gathered into a plain build on rank 0
        policy = fsdp.full_policy(policy, lambda: (adapter.load_policy(cfg.pretrained, meta, **options) if cfg.pretrained
                                                   else adapter.build_policy(meta, options)), ctx.rank)
    if not ctx.main:
        return result
    policy.eval()
    policy_dir = out / "policy"
    # Written beside, synced, then renamed in one step: a kill mid-save leaves the old folder (or none) and a
    # `.policy.writing` that the next start removes, never a half-written policy or a writer's temporary.
    # (A `.policy.writing` left by an earlier kill was removed at start, with the other stale temporaries.)
    with storage_errors(policy_dir), replacing_dir(out / _POLICY_WRITING, policy_dir) as tmp:
        adapter.save_policy(policy, str(tmp))
        fsync_tree(tmp)
    fsync_dir(out)
    result.policy_dir = policy_dir
    atomic_write_text(out / "summary.json", json.dumps({
        "steps": step, "first": result.first, "last": result.last, "projections": result.projections,
        "skipped_steps": result.skipped,
        "projection_rate": result.projections / max(1, step) if cfg.afp.mode == "pcgrad" else None,
        "policy_dir": str(policy_dir), "processes": ctx.world,
    }, indent=2))
    log(f"done: {step} steps; policy saved in {policy_dir} (native format); curves in {out / 'curves.png'}")
    return result


_POLICY_WRITING = ".policy.writing"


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


def _unique(params: list) -> list[torch.nn.Parameter]:
    """Parameters that require grad, each once (as :func:`afp.pcgrad.afp_backward` takes them)."""
    out, seen = [], set()
    for p in params:
        if p.requires_grad and id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def _sum_over_ranks(ctx: DistContext, ps: list[torch.Tensor], grads: list[torch.Tensor | None]) -> list[torch.Tensor | None]:
    """Sum per-parameter gradients over ranks in one flat all-reduce.

    ``None`` counts as zero; a parameter no rank reached stays ``None`` (as in one process, so the
    optimiser skips it rather than applying weight decay to a zero gradient).
    """
    if not ctx.active:
        return grads
    flat = torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(ps, grads)]
                     + [torch.tensor([0.0 if g is None else 1.0 for g in grads], dtype=ps[0].dtype, device=ps[0].device)])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    used = flat[-len(ps):].tolist()
    out: list[torch.Tensor | None] = []
    i = 0
    for p, u in zip(ps, used):
        out.append(flat[i : i + p.numel()].view_as(p) if u > 0 else None)
        i += p.numel()
    return out


def _accumulate(acc: list | None, grads: list) -> list:
    """``acc + grads`` per parameter, out of place (autograd's tensors are never modified)."""
    if acc is None:
        return list(grads)
    return [g if a is None else a if g is None else a + g for a, g in zip(acc, grads)]


def _micro_forward(adapter: Any, policy: torch.nn.Module, raw: dict[str, Any], n_local: int, cameras: list[str],
                   cfg: FinetuneConfig, device: torch.device, local: list[float], info: dict[str, float],
                   n_micro: int) -> tuple[Any, Any, float]:
    """Forward one micro-batch and add it to the step's ``local`` sums (layout: see :func:`_train_step`) and to
    ``info``'s means over the ``n_micro`` micro-batches; returns the output, grounding loss (``None`` unless
    measured) and action-loss weight. Shared by the DDP/one-process step and the FSDP step (afp.fsdp)."""
    raw = dict(raw)
    seeds = raw.pop(SAMPLE_SEEDS_KEY, None)  # per global-batch position: see afp.kit.draws
    masks = {c: raw[mask_feature_key(c)] for c in cameras if mask_feature_key(c) in raw}
    batch = adapter.preprocess(policy, raw)
    with sample_seeds(seeds), torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.amp == "bf16"):
        out = adapter.forward(policy, batch, capture=cfg.afp.measured)
    act = float(out.action_loss.detach())
    if not math.isfinite(act):
        local[6] += 1
    weight = float(out.info.get("loss_weight", n_local))
    local[0] += act * weight
    local[7] += weight
    gl = _grounding_loss(cfg, out, masks) if cfg.afp.measured else None  # monitored only when not active
    if gl is not None:
        local[1] += gl.item() * gl.n_used
        local[2] += gl.n_used
        local[3] += gl.n_empty_mask
        local[4] += gl.n_zero_attention
    for k, v in out.info.items():
        if isinstance(v, (int, float)):
            info[f"info.{k}"] = info.get(f"info.{k}", 0.0) + float(v) / n_micro
    return out, gl, weight


def _agree(ctx: DistContext, local: list[float], stop: "_StopSignals", device: torch.device) -> list[float]:
    """Sum the step's ``local`` counts over ranks (this rank's stop request in slot 5): one all-reduce per step."""
    local[5] = float(stop.signum is not None)
    return ctx.sum_(torch.tensor(local, dtype=torch.float64, device=device)).tolist()


def _agreed_stats(agreed: list[float], measured: bool) -> dict[str, float]:
    """The step's logged losses from the agreed sums: action loss per weight, L_AFP per kept sample."""
    kept_total, w_total = agreed[2], agreed[7]
    stats: dict[str, float] = {"action_loss": agreed[0] / w_total}
    if measured:
        stats.update(afp_loss=agreed[1] / kept_total if kept_total > 0 else 0.0, empty_masks=agreed[3],
                     zero_attention=agreed[4])
    return stats


def _train_step(adapter: Any, policy: torch.nn.Module, micro: list[dict[str, Any]], indices: list[list[int]],
                cameras: list[str],
                cfg: FinetuneConfig, named: list, params: list, optimizer: torch.optim.Optimizer, scheduler: Any,
                step: int, device: torch.device, ctx: DistContext, stop: "_StopSignals",
                kstep: PCGradSchedule | None = None) -> tuple[dict[str, float], bool]:
    """One optimiser step over this rank's micro-batches; returns the stats and whether to stop (agreed).

    The update is the one a single process makes on the step's whole batch (``batch_size * grad_accum``
    samples over all ranks): the action loss is the mean over all of them and L_AFP the mean over all kept
    samples, so each rank's losses are weighted by its share (local weight / all weight, local kept / all
    kept) before the gradients are summed over ranks. The action loss's weight is the count the policy's
    loss divides by: ``out.info["loss_weight"]`` when the adapter reports it, else the samples (exact for
    losses that are a plain mean over samples). One-sided PCGrad then runs once, on the summed
    gradients, so every rank takes the same decision.
    """
    active, measured = cfg.afp.active, cfg.afp.measured
    accum = len(micro) > 1
    ps = _unique(params)
    # [sum of action loss x weight, sum of L_AFP x kept, kept, empty masks, zero attention, stop, non-finite,
    #  action-loss weight]. The weight is what the policy's loss averages over: info["loss_weight"] when the
    #  adapter reports it (e.g. ACT divides by its non-padded action entries), else the samples.
    local = [0.0] * 8
    weights: list[float] = []
    info: dict[str, float] = {}
    acc_act: list | None = None
    acc_afp: list | None = None
    kept: list[tuple[Any, Any, int]] = []  # K=1: (out, grounding loss, local samples) for after the agreement
    for raw, idx in zip(micro, indices):
        n_local = len(idx)
        out, gl, weight = _micro_forward(adapter, policy, raw, n_local, cameras, cfg, device, local, info, len(micro))
        weights.append(weight)
        if not accum:
            kept.append((out, gl, n_local))
        elif active:  # sums over samples now (the graph is freed); normalised once all counts are known
            ga = take_grads(out.action_loss * weight, ps, retain_graph=gl.loss.requires_grad)
            gf = take_grads(gl.loss * gl.n_used, ps, retain_graph=False)
            acc_act, acc_afp = _accumulate(acc_act, ga), _accumulate(acc_afp, gf)
        else:
            kept.append((out, gl, n_local))
    agreed = _agree(ctx, local, stop, device)
    agreed_stop = agreed[5] > 0
    if agreed[6] > 0:
        where = " across processes" if ctx.active else ""
        raise NonFiniteStep(f"step {step + 1}: the action loss is not finite on {int(agreed[6])} micro-batch(es){where}",
                            agreed_stop)
    if active and not math.isfinite(agreed[1]):
        raise NonFiniteStep(f"step {step + 1}: L_AFP is not finite", agreed_stop)
    kept_total, w_total = agreed[2], agreed[7]
    stats = _agreed_stats(agreed, measured)
    if accum and not active:
        for (out, _, _), weight in zip(kept, weights):
            (out.action_loss * (weight / w_total)).backward()
    elif not accum:
        out, gl, n_local = kept[0]
        s_act = weights[0] * ctx.world / w_total  # exactly 1.0 in one process
        if active:
            s_afp = gl.n_used * ctx.world / kept_total if kept_total > 0 else 0.0
            try:  # under torch.distributed afp_backward averages both gradients over ranks before projecting
                pc = (kstep.backward(out.action_loss * s_act, gl.loss * s_afp, named, lam=cfg.afp.lam) if kstep is not None
                      else afp_backward(out.action_loss * s_act, gl.loss * s_afp, named, lam=cfg.afp.lam,
                                        mode=cfg.afp.mode))  # type: ignore[arg-type]
            except FloatingPointError as e:
                raise NonFiniteStep(f"step {step + 1}: {e}", agreed_stop) from e
            if cfg.afp.mode == "pcgrad":
                stats.update(cosine=pc.cosine, projected=float(pc.projected), g_act_norm=pc.g_act_norm,
                             g_afp_norm=pc.g_afp_norm)
        else:
            (out.action_loss * (s_act / ctx.world)).backward()
    elif active:
        stats.update(_combine_accumulated(ctx, ps, acc_act, acc_afp, w_total, kept_total, cfg, step, agreed_stop))
    if ctx.active and not active:
        reduced = _sum_over_ranks(ctx, ps, [p.grad for p in ps])
        for p, g in zip(ps, reduced):
            p.grad = g
    for k, v in info.items():
        stats.setdefault(k, v)
    # The update's gradients are the same on every rank (reduced), so every rank takes the same decision here.
    grads = [p.grad for p in ps if p.grad is not None]
    if cfg.optim.grad_clip is not None:
        gn = float(torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip))
        stats["grad_norm"] = gn
    else:
        gn = float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0
    if not math.isfinite(gn):
        raise NonFiniteStep(f"step {step + 1}: the gradient norm is {gn}", agreed_stop)
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return stats, agreed_stop


def _combine_accumulated(ctx: DistContext, ps: list[torch.Tensor], acc_act: list | None, acc_afp: list | None,
                         n_total: float, kept_total: float, cfg: FinetuneConfig, step: int,
                         agreed_stop: bool = False) -> dict[str, float]:
    """Gradient accumulation: PCGrad on the whole step's gradients, from their sums over micro-batches and ranks.

    ``acc_act`` sums the gradients of (action loss x its weight), ``acc_afp`` of (L_AFP x kept samples); the
    step's gradients are ``acc_act / n_total`` (``n_total``: the summed weights) and ``acc_afp / kept_total``, which go into the Gramian and the
    combination as scale factors (no extra pass over the gradients).
    """
    g_act = _sum_over_ranks(ctx, ps, acc_act or [None] * len(ps))
    g_afp = _sum_over_ranks(ctx, ps, acc_afp or [None] * len(ps)) if kept_total > 0 else [None] * len(ps)
    raw = gramian(g_act, g_afp).tolist()
    ka = 1.0 / n_total
    kf = 1.0 / kept_total if kept_total > 0 else 0.0
    gram = Gram(raw[0] * ka * ka, raw[1] * ka * kf, raw[2] * kf * kf)
    if not all(math.isfinite(v) for v in gram):
        raise NonFiniteStep(f"step {step + 1}: the gradients are not finite (|g_act|^2={gram.act_act}, "
                            f"|g_afp|^2={gram.afp_afp})", agreed_stop)
    return _combine_summed(ps, g_act, g_afp, gram, ka, kf, cfg)


def _combine_summed(ps: list[torch.Tensor], g_act: list, g_afp: list, gram: Gram, ka: float, kf: float,
                    cfg: FinetuneConfig) -> dict[str, float]:
    """Write the step's update ``c_act * ka * g_act + c_afp * kf * g_afp`` into ``p.grad`` (the sums consumed),
    with the coefficients PCGrad or the weighted sum takes from the scaled Gram; PCGrad's stats (else ``{}``).
    Shared by the accumulated DDP/one-process step and the FSDP step (afp.fsdp)."""
    c_act, c_afp = pcgrad_coefficients(gram, cfg.afp.lam, cfg.afp.mode)  # type: ignore[arg-type]
    combine(ps, g_act, g_afp, c_act * ka, c_afp * kf, consume=True)
    if cfg.afp.mode != "pcgrad":
        return {}
    denom = math.sqrt(gram.act_act * gram.afp_afp)
    return {"cosine": gram.act_afp / denom if denom > 0 else 0.0, "projected": float(is_conflict(gram)),
            "g_act_norm": math.sqrt(gram.act_act), "g_afp_norm": math.sqrt(gram.afp_afp)}


def _grounding_loss(cfg: FinetuneConfig, out: Any, masks: dict[str, torch.Tensor]) -> Any:
    if out.attention is None:
        raise TrainingError(f"adapter {cfg.adapter!r} returned no attention although capture was requested")
    check_attention(out.attention, out.grid)
    w = pool_mask_to_grid(masks, out.grid).to(out.attention.device)
    att = out.layer_attention if cfg.afp.per_layer and out.layer_attention is not None else out.attention
    if not cfg.afp.active:
        att = att.detach()
    if cfg.afp.exclude_tokens:  # sink-aware target: those tokens leave both distributions before normalising
        if max(cfg.afp.exclude_tokens) >= w.shape[-1] or min(cfg.afp.exclude_tokens) < 0:
            raise TrainingError(f"afp.exclude_tokens {cfg.afp.exclude_tokens} must be in 0..{w.shape[-1] - 1} (the policy's image tokens)")
        keep = torch.ones(w.shape[-1], dtype=w.dtype, device=w.device)
        keep[torch.as_tensor(cfg.afp.exclude_tokens, device=w.device)] = 0
        att, w = att * keep.to(att.dtype), w * keep
    return afp_loss(att, w, reduction=cfg.afp.reduction, per_layer=cfg.afp.per_layer, eps=cfg.afp.eps,
                    detach_normaliser=cfg.afp.detach_normaliser)


def _log_row(step: int, w: _Window, projections: int, scheduler: Any, elapsed: float) -> dict[str, Any]:
    row: dict[str, Any] = {"step": step}
    for k in ("action_loss", "afp_loss", "cosine", "g_act_norm", "g_afp_norm", "grad_norm", "step_time"):
        v = w.mean(k)
        if v is not None:
            row[k] = v
    n = w.counts.get("step_time", 0)
    if "projected" in w.counts:
        row["projections_window"] = int(w.total("projected"))
        row["projection_rate"] = w.total("projected") / max(1, w.counts["projected"])
        row["projections_total"] = projections
        row["projection_rate_total"] = projections / max(1, step)
    if "empty_masks" in w.counts:
        row["empty_mask_samples"] = int(w.total("empty_masks"))
        row["zero_attention_samples"] = int(w.total("zero_attention"))
    if w.total("skipped"):
        row["skipped_window"] = int(w.total("skipped"))
    row["lr"] = float(scheduler.get_last_lr()[0])
    row["steps_in_window"] = n
    row["wall_s"] = elapsed
    return row


def _bar_text(row: dict[str, Any]) -> str:
    parts = [f"act {row['action_loss']:.4f}" if "action_loss" in row else "act -"]
    if "afp_loss" in row:
        parts.append(f"afp {row['afp_loss']:.4f}")
    if "cosine" in row:
        parts.append(f"cos {row['cosine']:+.2f} proj {row.get('projection_rate', 0):.0%}")
    return " | ".join(parts)
