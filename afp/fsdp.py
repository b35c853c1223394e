"""FSDP2 (``torch.distributed.fsdp.fully_shard``) for ``afp finetune --set fsdp=true`` under torchrun.

Parameters, gradients and optimiser state are sharded over the processes, so a policy whose full
training state does not fit on one GPU still trains. The update is the one the replicated (DDP-style)
path and a single process make on the step's global batch; only the way the two gradients are taken
changes:

- Under FSDP2 autograd differentiates the *unsharded* parameters FSDP gathers for the forward pass, not
  the sharded ``DTensor`` parameters the optimiser holds, so ``torch.autograd.grad`` over the latter sees
  them as unused. Each gradient is therefore taken with a ``backward()``, after which FSDP has
  reduce-scattered it into ``p.grad`` (this rank's shard of the sum over ranks): first L_act (graph
  retained), stashed, then L_AFP.
- FSDP registers its backward hooks on modules' *outputs*; the attention L_AFP is computed from is an
  inner tensor, so L_AFP's backward alone would not run them (no re-gather of the parameters it needs,
  no reduce-scatter). The second pass is ``backward([L_AFP, L_act], [1, 0])``: the action loss with a zero
  cotangent carries the hooks through every module and adds exact zeros to the gradient.
- One-sided PCGrad needs only the Gramian of the two gradients; the shard-local dot products
  (:func:`afp.pcgrad.gramian` on the local shards) sum to the global ones in one all-reduce of three
  float64 numbers. The coefficients then combine the two sharded gradients in place
  (:func:`afp.pcgrad.combine`), and every rank takes the same decision.
- Loss normalisation is the trainer's global-batch rule; FSDP's own averaging over ranks is switched off
  (gradient divide factor 1, sum reduction), so each rank scales its losses by its share (local weight /
  all weight, local kept / all kept) and the reduce-scatter sum is the global-batch gradient.

Checkpoints keep the trainer's folder layout and durability rules (temporary folder, fsync, sha256 of
every file in ``state.json``, ``latest`` moved last): the sharded weights and optimiser state are one
``torch.distributed.checkpoint`` (DCP) folder ``dcp/`` inside the step folder, written by all ranks;
rank 0 adds ``rng.safetensors`` (every rank's RNG) and ``state.json``. The final policy is gathered to
rank 0 and saved in the policy's native format. See docs/distributed.md ("FSDP2").
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist
from torch import nn

from afp.atomic import atomic_write_text, fsync_dir, fsync_tree, replacing_dir, sha256_file, storage_errors
from afp.checkpoint import (
    FILES,
    FORMAT,
    VERSION,
    CheckpointError,
    TrainState,
    check_fingerprint,
    prune_checkpoints,
    restore_rank_rng,
    resumed_state,
    rng_state,
    verify_checkpoint,
)
from afp.errors import UserError
from afp.pcgrad import Gram, gramian

STRATEGY = "fsdp"
DCP_DIR = "dcp"
RNG_FILE = FILES[2]


class FSDPError(UserError, RuntimeError):
    """FSDP was asked for where it cannot run (one process, a policy it cannot shard)."""


def check_launch(world: int) -> None:
    """FSDP shards over processes: one process has nothing to shard over, so refuse it plainly."""
    if world <= 1:
        raise FSDPError("fsdp=true shards the policy over processes but this run has one: start it with "
                        "torchrun --nproc-per-node N (N >= 2), or drop --set fsdp=true")


# -- sharding ---------------------------------------------------------------------------------------------

def shard_units(adapter: Any, policy: nn.Module) -> list[nn.Module]:
    """The modules that get their own FSDP unit (gathered one at a time), besides the policy itself.

    An adapter may name them (``adapter.fsdp_modules(policy)``); otherwise every element of the outermost
    ``nn.ModuleList``\\ s (transformer layers, in every policy we wrap), so at most one layer's full
    parameters are gathered at a time.
    """
    named = getattr(adapter, "fsdp_modules", None)
    if callable(named):
        return list(named(policy))
    units: list[nn.Module] = []
    inside: set[int] = set()
    for m in policy.modules():
        if id(m) in inside:
            continue
        if isinstance(m, nn.ModuleList):
            for child in m:
                units.append(child)
                inside.update(id(x) for x in child.modules())
    return units


def shard_policy(adapter: Any, policy: nn.Module, named: list[tuple[str, nn.Parameter]],
                 device: torch.device, world: int) -> list[tuple[str, nn.Parameter]]:
    """``fully_shard`` the policy in place (units, then the root); returns ``named`` for the sharded parameters.

    Every rank must hold the same full weights when this runs (the trainer broadcasts rank 0's first):
    each keeps its own slice. FSDP's gradient reduction is made a plain sum (the trainer's loss scaling
    does the averaging). The policy's ``forward`` is registered as an FSDP forward method, since adapters
    call ``policy.forward(batch)`` directly, which skips module hooks.
    """
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import FSDPModule, fully_shard, register_fsdp_forward_method

    check_launch(world)
    key_of = {id(p): n for n, p in policy.named_parameters()}
    missing = [label for label, p in named if id(p) not in key_of]
    if missing:
        raise FSDPError(f"fsdp=true: trainable parameters {missing[:3]} are not parameters of the policy module, "
                        "so FSDP cannot shard them; train this adapter without fsdp")
    keys = [key_of[id(p)] for _, p in named]
    mesh = init_device_mesh(device.type, (world,))
    for unit in shard_units(adapter, policy):
        fully_shard(unit, mesh=mesh)
    fully_shard(policy, mesh=mesh)
    for m in policy.modules():
        if isinstance(m, FSDPModule):
            m.set_gradient_divide_factor(1.0)
            m.set_force_sum_reduction_for_comms(True)  # a SUM reduce-scatter: gloo has no AVG/premul-sum
    register_fsdp_forward_method(policy, "forward")
    now = dict(policy.named_parameters())
    return [(label, now[k]) for (label, _), k in zip(named, keys)]


def _local(t: torch.Tensor | None) -> torch.Tensor | None:
    """This rank's shard of a ``DTensor`` (a plain tensor as it is)."""
    from torch.distributed.tensor import DTensor

    return t.to_local() if isinstance(t, DTensor) else t


def _is_last_backward(policy: nn.Module, last: bool) -> None:
    from torch.distributed.fsdp import FSDPModule

    if isinstance(policy, FSDPModule):
        policy.set_is_last_backward(last)


def _stash(ps: list[torch.Tensor]) -> list[torch.Tensor | None]:
    """Take the sharded gradients out of ``p.grad`` (the next backward starts from None)."""
    out = [p.grad for p in ps]
    for p in ps:
        p.grad = None
    return out


def _afp_term(out: Any, gl: Any, scale: float) -> torch.Tensor:
    """L_AFP x scale, or an exact zero that still reaches the attention's graph when no sample was kept here.

    All ranks must reduce-scatter the same parameters: a rank whose L_AFP is a constant (every mask empty)
    still back-propagates through the same attention path, with zeros.
    """
    if gl.loss.requires_grad:
        return gl.loss * scale
    return out.attention.sum() * 0.0


def _two_backward(policy: nn.Module, ps: list[torch.Tensor], act: torch.Tensor, afp: torch.Tensor,
                  last: bool) -> tuple[list, list]:
    """The two sharded gradients (``backward`` twice through one graph; see the module docstring)."""
    _is_last_backward(policy, False)
    act.backward(retain_graph=True)
    g_act = _stash(ps)
    _is_last_backward(policy, last)
    torch.autograd.backward([afp, act], grad_tensors=[torch.ones_like(afp), torch.zeros_like(act)])
    return g_act, _stash(ps)


def _add(acc: list | None, grads: list) -> list:
    if acc is None:
        return list(grads)
    out = []
    for a, g in zip(acc, grads):
        if a is None or g is None:
            out.append(g if a is None else a)
        else:
            a.add_(g)  # ours: FSDP's reduce-scatter output, nobody else holds it
            out.append(a)
    return out


def _clip(ps: list[torch.Tensor], max_norm: float) -> float:
    """Global gradient-norm clipping on sharded gradients (squared shard norms summed in one all-reduce)."""
    sq = torch.zeros((), dtype=torch.float64, device=ps[0].device if ps else "cpu")
    for p in ps:
        g = _local(p.grad)
        if g is not None:
            sq += g.detach().to(torch.float64).pow(2).sum()
    dist.all_reduce(sq, op=dist.ReduceOp.SUM)
    total = math.sqrt(float(sq))
    coef = min(1.0, max_norm / (total + 1e-6))  # torch.nn.utils.clip_grad_norm_'s rule
    if coef < 1.0:
        for p in ps:
            if p.grad is not None:
                p.grad.mul_(coef)
    return total


def train_step(adapter: Any, policy: nn.Module, micro: list[dict[str, Any]], indices: list[list[int]],
               cameras: list[str], cfg: Any, named: list, params: list, optimizer: torch.optim.Optimizer,
               scheduler: Any, step: int, device: torch.device, ctx: Any, stop: Any) -> tuple[dict[str, float], bool]:
    """:func:`afp.trainer._train_step` for a sharded policy: the same update, stats and stop agreement.

    One micro-batch: forward, the step's all-reduce of counts, then the backward passes scaled by this
    rank's share (as the replicated path). Several (``grad_accum``): each micro-batch's graph is freed at
    once, so its backward passes carry unnormalised sums (action loss x weight, L_AFP x kept) and the
    normalisation enters the PCGrad coefficients once all counts are known.
    """
    from afp.trainer import TrainingError, _agree, _agreed_stats, _micro_forward, _unique

    active, measured = cfg.afp.active, cfg.afp.measured
    mode = cfg.afp.mode
    ps = _unique(params)
    k = len(micro)
    local = [0.0] * 8  # the trainer's layout: see afp.trainer._train_step
    info: dict[str, float] = {}
    acc_act: list | None = None
    acc_afp: list | None = None
    pending: tuple[Any, Any, float] | None = None
    for m, (raw, idx) in enumerate(zip(micro, indices)):
        out, gl, weight = _micro_forward(adapter, policy, raw, len(idx), cameras, cfg, device, local, info, k)
        last = m == k - 1
        if k == 1:
            pending = (out, gl, weight)
        elif active:
            ga, gf = _two_backward(policy, ps, out.action_loss * weight, _afp_term(out, gl, float(gl.n_used)), last)
            acc_act, acc_afp = _add(acc_act, ga), _add(acc_afp, gf)
        else:
            _is_last_backward(policy, last)
            (out.action_loss * weight).backward()  # FSDP accumulates into the sharded p.grad
    agreed = _agree(ctx, local, stop, device)
    if agreed[6] > 0:
        raise TrainingError(f"step {step}: the action loss is not finite on {int(agreed[6])} micro-batch(es) "
                            "across processes; stopping (last checkpoint kept)")
    kept_total, w_total = agreed[2], agreed[7]
    stats = _agreed_stats(agreed, measured)
    ka, kf = 1.0 / w_total, (1.0 / kept_total if kept_total > 0 else 0.0)
    if pending is not None:
        out, gl, weight = pending
        if not active:
            _is_last_backward(policy, True)
            (out.action_loss * (weight * ka)).backward()
        elif mode == "weighted":  # one backward of the weighted sum: the cheap option stays cheap
            _is_last_backward(policy, True)
            (out.action_loss * (weight * ka) + _afp_term(out, gl, cfg.afp.lam * gl.n_used * kf)).backward()
        else:
            acc_act, acc_afp = _two_backward(policy, ps, out.action_loss * (weight * ka),
                                             _afp_term(out, gl, gl.n_used * kf), True)
            ka = kf = 1.0  # already normalised
    elif not active:
        for p in ps:
            if p.grad is not None:
                p.grad.mul_(ka)
    if acc_act is not None:
        stats.update(_combine(device, ps, acc_act, acc_afp or [None] * len(ps), ka, kf, cfg, step))
    for key, v in info.items():
        stats.setdefault(key, v)
    if cfg.optim.grad_clip is not None:
        stats["grad_norm"] = _clip(ps, cfg.optim.grad_clip)
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return stats, agreed[5] > 0


def _combine(device: torch.device, ps: list[torch.Tensor], g_act: list, g_afp: list, ka: float, kf: float,
             cfg: Any, step: int) -> dict[str, float]:
    """PCGrad on sharded gradients: shard-local Gramian, one all-reduce of 3 numbers, combine in place."""
    from afp.trainer import TrainingError, _combine_summed

    raw_t = gramian([_local(g) for g in g_act], [_local(g) for g in g_afp]).to(device)
    dist.all_reduce(raw_t, op=dist.ReduceOp.SUM)
    raw = raw_t.tolist()
    gram = Gram(raw[0] * ka * ka, raw[1] * ka * kf, raw[2] * kf * kf)
    if not all(math.isfinite(v) for v in gram):
        raise TrainingError(f"step {step}: the gradients are not finite (|g_act|^2={gram.act_act}, "
                            f"|g_afp|^2={gram.afp_afp}); stopping (last checkpoint kept)")
    return _combine_summed(ps, g_act, g_afp, gram, ka, kf, cfg)


# -- checkpoints ------------------------------------------------------------------------------------------

def _sharded_state(policy: nn.Module, named: list, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return {"model": {label: p for label, p in named}, "optim": get_optimizer_state_dict(policy, optimizer)}


def save_checkpoint(run_dir: Path, *, step: int, policy: nn.Module, named: list, optimizer: torch.optim.Optimizer,
                    scheduler: Any, config: dict[str, Any], fp: str, extra: dict[str, Any] | None, keep: int,
                    rank: int, world: int) -> Path:
    """Collective: ``run_dir/checkpoints/step_XXXXXXXX`` with the sharded state in ``dcp/``.

    The same discipline as :func:`afp.checkpoint.save_checkpoint`: everything goes into a temporary
    folder first (all ranks write their DCP shards there), rank 0 fsyncs it, records every file's sha256 in
    ``state.json``, renames it into place and only then moves ``latest``; older checkpoints beyond ``keep``
    are pruned.
    """
    import torch.distributed.checkpoint as dcp
    from safetensors.torch import save_file

    ckpt_root = Path(run_dir) / "checkpoints"
    final = ckpt_root / f"step_{step:08d}"
    states: list[Any] = [None] * world
    dist.all_gather_object(states, rng_state())
    where = [None]
    if rank == 0:
        tmp = ckpt_root / f".tmp_step_{step:08d}_{os.getpid()}"
        with storage_errors(ckpt_root, "write a checkpoint in"):
            ckpt_root.mkdir(parents=True, exist_ok=True)
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
        where = [str(tmp)]
    dist.broadcast_object_list(where, src=0)
    tmp = Path(where[0])
    with storage_errors(tmp, "write a checkpoint in"):
        dcp.save(_sharded_state(policy, named, optimizer), storage_writer=dcp.FileSystemWriter(tmp / DCP_DIR))
    if rank == 0:
        with storage_errors(ckpt_root, "write a checkpoint in"), replacing_dir(tmp, final):
            rng_t, rng_meta = dict(states[0][0]), states[0][1]
            for r, (tensors, _) in enumerate(states[1:], start=1):
                rng_t.update({f"rank{r}.{k}": v for k, v in tensors.items()})
            save_file(rng_t, str(tmp / RNG_FILE))
            files = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file())
            state = {
                "format": FORMAT, "version": VERSION, "strategy": STRATEGY, "step": step, "fingerprint": fp,
                "config": config, "scheduler": scheduler.state_dict() if scheduler is not None else None,
                "rng": rng_meta, "world_size": world, "rng_ranks": [meta for _, meta in states[1:]],
                "extra": extra or {}, "files": {name: sha256_file(tmp / name) for name in files},
            }
            (tmp / "state.json").write_text(json.dumps(state, default=str))
            fsync_tree(tmp)
        fsync_dir(ckpt_root)
        atomic_write_text(ckpt_root / "latest", final.name)
        prune_checkpoints(ckpt_root, step, keep)
    dist.barrier()  # no rank runs ahead of a checkpoint it may be asked to resume from
    return final


def load_checkpoint(path: Path, *, policy: nn.Module, named: list, optimizer: torch.optim.Optimizer, scheduler: Any,
                    fp: str, rank: int, world: int, verified: bool = False) -> TrainState:
    """Collective: restore the sharded weights and optimiser (DCP), the scheduler and this rank's RNG."""
    import torch.distributed.checkpoint as dcp
    from safetensors.torch import load_file
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    state = json.loads((path / "state.json").read_text()) if verified else verify_checkpoint(path)
    if state.get("strategy") != STRATEGY:
        raise CheckpointError(f"checkpoint {path} holds replicated (non-FSDP) state: resume it without "
                              "--set fsdp=true")
    saved_world = int(state.get("world_size", 1))
    if saved_world != world:
        raise CheckpointError(
            f"checkpoint {path} was written by {saved_world} process(es) but this run has {world}: it holds one "
            f"RNG state per process, so resume with {saved_world} process(es) "
            f"(torchrun --nproc-per-node {saved_world}, same --batch-size)")
    check_fingerprint(path, state, fp)
    sd = _sharded_state(policy, named, optimizer)
    try:
        with torch.no_grad():
            dcp.load(sd, checkpoint_id=path / DCP_DIR)
        set_optimizer_state_dict(policy, optimizer, sd["optim"])
    except (RuntimeError, ValueError, KeyError, OSError) as e:
        raise CheckpointError(f"checkpoint {path}: the sharded state does not load: {e}") from e
    if scheduler is not None and state.get("scheduler") is not None:
        scheduler.load_state_dict(state["scheduler"])
    rng_t = load_file(str(path / RNG_FILE))
    restore_rank_rng(rng_t, state, rank)
    return resumed_state(state, fp, saved_world)


# -- the final policy -------------------------------------------------------------------------------------

def full_policy(policy: nn.Module, build: Callable[[], nn.Module], rank: int) -> nn.Module | None:
    """Collective: the trained policy as a plain module on rank 0 (None elsewhere), for ``save_policy``.

    The full state (parameters and buffers) is gathered to rank 0's CPU memory and loaded into a fresh,
    unsharded build of the same policy (``build``), which the adapter's native save understands.
    """
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    full = get_model_state_dict(policy, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    if rank != 0:
        return None
    plain = build()
    try:
        plain.load_state_dict(full, strict=True)
    except RuntimeError as e:
        raise FSDPError(f"the gathered policy state does not fit a fresh build of the policy: {e}") from e
    return plain
