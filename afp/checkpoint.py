"""Training checkpoints as safetensors: trainable weights, optimiser, scheduler, RNG and step.

A checkpoint is a folder written under a temporary name (``.tmp_step_*``), fsynced file by file, renamed
into place, and only then does ``latest`` move (itself written atomically, folder synced), so neither a
kill nor a power loss leaves ``latest`` pointing at a half-written or empty checkpoint. ``state.json``
holds a sha256 per file; loading verifies them. If ``latest`` is missing, corrupt or points nowhere, the
newest intact kept checkpoint is used instead, with a warning naming both. Loading also checks that the
checkpoint belongs to this run (adapter, trainable parameter names and shapes); anything else is refused
with :class:`CheckpointError`.

Exact resume: the weights after a resume are bit-identical to an uninterrupted run on the CPU. On a GPU
they are only as reproducible as the kernels are (set ``torch.use_deterministic_algorithms(True)`` and
``CUBLAS_WORKSPACE_CONFIG=:4096:8`` for bit-identical runs there).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from afp.atomic import (
    atomic_write_text,
    fsync_dir,
    fsync_tree,
    remove_stale_temps,
    replacing_dir,
    sha256_file,
    storage_errors,
)
from afp.errors import UserError

FORMAT = "afp-checkpoint"
VERSION = 2  # 2: sha256 per file in state.json ("files"); version 1 checkpoints load without that check
FILES = ("trainable.safetensors", "optimizer.safetensors", "rng.safetensors")
#: Name prefixes of what a killed save leaves in ``checkpoints/``.
STALE_PREFIXES = (".tmp_step_", ".latest.")


class CheckpointError(UserError, RuntimeError):
    """A checkpoint is missing, corrupt, or does not match this run."""


def fingerprint(adapter: str, named_params: list[tuple[str, torch.nn.Parameter]]) -> str:
    """What must match for a checkpoint to be resumable: adapter and trainable names/shapes."""
    h = hashlib.sha256(adapter.encode())
    for name, p in named_params:
        h.update(f"{name}:{tuple(p.shape)}:{p.dtype};".encode())
    return h.hexdigest()[:16]


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """This process's RNG state (torch, CUDA, numpy, python): tensors and JSON-able metadata."""
    return _rng_state()


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    np_state = np.random.get_state()
    py_state = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    return tensors, meta


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    n = meta["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = meta["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    plain: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"state.{idx}.{k}"] = v.detach().cpu().contiguous()
            else:
                plain.setdefault(str(idx), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "plain_state": plain}


def _optimizer_state_dict(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = v
    for idx, vals in meta["plain_state"].items():
        state.setdefault(int(idx), {}).update(vals)
    return {"state": state, "param_groups": meta["param_groups"]}


@dataclass
class TrainState:
    step: int
    config: dict[str, Any]
    fingerprint: str
    extra: dict[str, Any]
    world_size: int = 1  # processes of the run that wrote it


def _step_dirs(ckpt_root: Path) -> list[Path]:
    """Kept checkpoint folders, oldest first."""
    if not ckpt_root.is_dir():
        return []
    return sorted(p for p in ckpt_root.iterdir() if p.is_dir() and p.name.startswith("step_"))


def _step_of(path: Path) -> int:
    try:
        return int(path.name.removeprefix("step_"))
    except ValueError:
        return -1


def prune_checkpoints(ckpt_root: Path, step: int, keep: int) -> None:
    """Remove the steps after ``step`` (a resumed run's abandoned future) and all but the newest ``keep`` up to it."""
    dirs = _step_dirs(ckpt_root)
    for p in [d for d in dirs if _step_of(d) > step] + [d for d in dirs if _step_of(d) <= step][:-keep]:
        shutil.rmtree(p, ignore_errors=True)


def remove_stale(run_dir: Path) -> list[Path]:
    """Delete temporary folders and files left by saves that were killed; returns what was removed."""
    return remove_stale_temps(Path(run_dir) / "checkpoints", STALE_PREFIXES)


def save_checkpoint(
    run_dir: Path,
    *,
    step: int,
    named_params: list[tuple[str, torch.nn.Parameter]],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    config: dict[str, Any],
    fp: str,
    extra: dict[str, Any] | None = None,
    keep: int = 2,
    rng_states: list[tuple[dict[str, torch.Tensor], dict[str, Any]]] | None = None,
) -> Path:
    """Write ``run_dir/checkpoints/step_XXXXXXXX`` durably and atomically, then point ``latest`` at it.

    Kept checkpoints beyond ``keep`` are pruned, as are folders of later steps than this one (left by an
    abandoned future, e.g. after resuming from a fallback checkpoint). ``rng_states`` holds every rank's
    :func:`rng_state` (index = rank) in a multi-process run; rank 0 alone writes them all. Without it the
    calling process's RNG state is saved (one process).
    """
    ckpt_root = Path(run_dir) / "checkpoints"
    final = ckpt_root / f"step_{step:08d}"
    tmp = ckpt_root / f".tmp_step_{step:08d}_{os.getpid()}"
    with storage_errors(ckpt_root, "write a checkpoint in"):
        ckpt_root.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        with replacing_dir(tmp, final):
            save_file({n: p.detach().cpu().contiguous() for n, p in named_params}, str(tmp / FILES[0]))
            opt_t, opt_meta = _optimizer_tensors(optimizer)
            save_file(opt_t, str(tmp / FILES[1]))
            states = rng_states or [_rng_state()]
            rng_t, rng_meta = dict(states[0][0]), states[0][1]
            for r, (tensors, _) in enumerate(states[1:], start=1):
                rng_t.update({f"rank{r}.{k}": v for k, v in tensors.items()})
            save_file(rng_t, str(tmp / FILES[2]))
            state = {
                "format": FORMAT,
                "version": VERSION,
                "step": step,
                "fingerprint": fp,
                "config": config,
                "optimizer": opt_meta,
                "scheduler": scheduler.state_dict() if scheduler is not None else None,
                "rng": rng_meta,
                "world_size": len(states),
                "rng_ranks": [meta for _, meta in states[1:]],
                "extra": extra or {},
                "files": {name: sha256_file(tmp / name) for name in FILES},
            }
            (tmp / "state.json").write_text(json.dumps(state, default=str))
            fsync_tree(tmp)
        fsync_dir(ckpt_root)
        atomic_write_text(ckpt_root / "latest", final.name)
    prune_checkpoints(ckpt_root, step, keep)
    return final


def verify_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint's ``state.json`` after checking its format and every file's sha256."""
    state_file = path / "state.json"
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not state_file.exists():
        raise CheckpointError(f"{path} is not an afp checkpoint (no state.json)")
    try:
        state = json.loads(state_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{state_file} is corrupt: {e}") from e
    fmt = state.get("format") if isinstance(state, dict) else None
    if fmt != FORMAT:
        raise CheckpointError(f"{path} is not an afp checkpoint (format={fmt!r})")
    for name, digest in (state.get("files") or {}).items():
        f = path / name
        if not f.exists():
            raise CheckpointError(f"checkpoint {path} is corrupt: {name} is missing")
        if sha256_file(f) != digest:
            raise CheckpointError(f"checkpoint {path} is corrupt: {name} does not match its sha256 in state.json")
    return state


def has_checkpoints(run_dir: Path) -> bool:
    """Whether a run folder holds any checkpoint (intact or not): then a fresh run must not reuse it."""
    ckpt_root = Path(run_dir) / "checkpoints"
    return (ckpt_root / "latest").exists() or bool(_step_dirs(ckpt_root))


def latest_checkpoint(run_dir: Path, *, warn: Callable[[str], None] | None = None) -> Path | None:
    """The checkpoint to resume from: ``latest`` if intact, else the newest intact kept one (with a warning).

    ``None`` when the run has no checkpoint at all; :class:`CheckpointError` when none is intact.
    """
    ckpt_root = Path(run_dir) / "checkpoints"
    pointer = ckpt_root / "latest"
    named = None
    if pointer.exists():
        try:
            named = pointer.read_text().strip() or None
        except (OSError, UnicodeDecodeError):
            named = None
    dirs = _step_dirs(ckpt_root)[::-1]
    if named is None and not pointer.exists() and not dirs:
        return None
    order = ([ckpt_root / named] if named else []) + [d for d in dirs if d.name != named]
    problems: list[str] = [] if named else [f"{pointer} is missing or unreadable"]
    for cand in order:
        try:
            verify_checkpoint(cand)
        except CheckpointError as e:
            problems.append(str(e))
            continue
        if cand.name != named:
            (warn or (lambda m: warnings.warn(m, stacklevel=3)))(
                f"latest checkpoint {named or '(none)'} is unusable ({problems[0]}); "
                f"falling back to {cand.name}, the newest intact checkpoint"
            )
        return cand
    raise CheckpointError(
        f"no intact checkpoint in {ckpt_root} ({'; '.join(problems)}); start a new run in another output folder"
    )


def _load_st(path: Path) -> dict[str, torch.Tensor]:
    if not path.exists():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint file {path} is corrupt: {e}") from e


def check_fingerprint(path: Path, state: dict[str, Any], fp: str) -> None:
    """Refuse a checkpoint made for another adapter or set of trainable parameters (replicated and FSDP alike)."""
    if state.get("fingerprint") != fp:
        raise CheckpointError(
            f"checkpoint {path} does not match this run: it was made for a different adapter or set of trainable "
            f"parameters (fingerprint {state.get('fingerprint')} != {fp})"
        )


def restore_rank_rng(rng_t: dict[str, torch.Tensor], state: dict[str, Any], rank: int) -> None:
    """Set this rank's RNG streams from the checkpoint's ``rng.safetensors`` (rank 0 unprefixed, others ``rankN.``)."""
    if rank == 0:
        _set_rng_state({k: v for k, v in rng_t.items() if not k.startswith("rank")}, state["rng"])
    else:
        prefix = f"rank{rank}."
        _set_rng_state({k[len(prefix):]: v for k, v in rng_t.items() if k.startswith(prefix)},
                       state["rng_ranks"][rank - 1])


def resumed_state(state: dict[str, Any], fp: str, saved_world: int) -> TrainState:
    """What a resume goes on from: the saved step, config and extras."""
    return TrainState(step=int(state["step"]), config=state["config"], fingerprint=fp, extra=state.get("extra", {}),
                      world_size=saved_world)


def load_checkpoint(
    path: Path,
    *,
    named_params: list[tuple[str, torch.nn.Parameter]],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    fp: str,
    verified: bool = False,
    rank: int = 0,
    world_size: int = 1,
) -> TrainState:
    """Restore weights, optimiser, scheduler and this rank's RNG in place; return the step and saved config.

    Every file is checked against its sha256 first (unless ``verified``: :func:`latest_checkpoint` just
    did), so a corrupt checkpoint changes nothing. A checkpoint holds one RNG state per rank; under
    another world size none is restored (``TrainState.world_size`` tells the caller, whose config check
    keeps the global batch the same).
    """
    state = json.loads((path / "state.json").read_text()) if verified else verify_checkpoint(path)
    if state.get("strategy", "replicated") != "replicated":  # afp.fsdp writes "fsdp" (sharded state in dcp/)
        raise CheckpointError(f"checkpoint {path} holds {state['strategy']}-sharded state: resume with --set fsdp=true")
    saved_world = int(state.get("world_size", 1))
    check_fingerprint(path, state, fp)
    weights = _load_st(path / "trainable.safetensors")
    params = dict(named_params)
    if set(weights) != set(params):
        raise CheckpointError(f"checkpoint {path} has different trainable parameters than the policy")
    for name, p in params.items():
        if weights[name].shape != p.shape:
            raise CheckpointError(f"checkpoint {path}: {name} has shape {tuple(weights[name].shape)} != {tuple(p.shape)}")
    opt_t = _load_st(path / "optimizer.safetensors")
    rng_t = _load_st(path / "rng.safetensors")
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(weights[name].to(p.device, p.dtype))
    try:
        optimizer.load_state_dict(_optimizer_state_dict(opt_t, state["optimizer"]))
    except (ValueError, KeyError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path}: optimiser state does not fit: {e}") from e
    if scheduler is not None and state.get("scheduler") is not None:
        scheduler.load_state_dict(state["scheduler"])
    if saved_world != world_size:
        pass  # the streams belong to another split; the trainer re-seeds each step (afp.trainer.step_seed)
    else:
        restore_rank_rng(rng_t, state, rank)
    return resumed_state(state, fp, saved_world)
