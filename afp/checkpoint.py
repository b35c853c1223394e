"""Training checkpoints as safetensors: trainable weights, optimiser, scheduler, RNG and step.

A checkpoint is a folder written under a temporary name and renamed into place, and ``latest`` is
updated last, so an interrupted save never leaves a half checkpoint that resume would pick. Loading
checks integrity (safetensors header and sizes) and that the checkpoint belongs to this run (adapter,
trainable parameter names and shapes); anything else is refused with :class:`CheckpointError`.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

FORMAT = "afp-checkpoint"
VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match this run."""


def fingerprint(adapter: str, named_params: list[tuple[str, torch.nn.Parameter]]) -> str:
    """What must match for a checkpoint to be resumable: adapter and trainable names/shapes."""
    h = hashlib.sha256(adapter.encode())
    for name, p in named_params:
        h.update(f"{name}:{tuple(p.shape)}:{p.dtype};".encode())
    return h.hexdigest()[:16]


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
) -> Path:
    """Write ``run_dir/checkpoints/step_XXXXXXXX`` atomically and point ``latest`` at it."""
    ckpt_root = run_dir / "checkpoints"
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / f"step_{step:08d}"
    tmp = ckpt_root / f".tmp_step_{step:08d}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_file({n: p.detach().cpu().contiguous() for n, p in named_params}, str(tmp / "trainable.safetensors"))
    opt_t, opt_meta = _optimizer_tensors(optimizer)
    save_file(opt_t, str(tmp / "optimizer.safetensors"))
    rng_t, rng_meta = _rng_state()
    save_file(rng_t, str(tmp / "rng.safetensors"))
    state = {
        "format": FORMAT,
        "version": VERSION,
        "step": step,
        "fingerprint": fp,
        "config": config,
        "optimizer": opt_meta,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": rng_meta,
        "extra": extra or {},
    }
    (tmp / "state.json").write_text(json.dumps(state, default=str))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    latest_tmp = ckpt_root / ".latest.tmp"
    latest_tmp.write_text(final.name)
    os.replace(latest_tmp, ckpt_root / "latest")
    old = sorted(p for p in ckpt_root.iterdir() if p.is_dir() and p.name.startswith("step_"))
    for p in old[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    pointer = run_dir / "checkpoints" / "latest"
    if not pointer.exists():
        return None
    path = run_dir / "checkpoints" / pointer.read_text().strip()
    if not path.is_dir():
        raise CheckpointError(f"{pointer} points at {path.name}, which does not exist")
    return path


def _load_st(path: Path) -> dict[str, torch.Tensor]:
    if not path.exists():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint file {path} is corrupt: {e}") from e


def load_checkpoint(
    path: Path,
    *,
    named_params: list[tuple[str, torch.nn.Parameter]],
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    fp: str,
) -> TrainState:
    """Restore weights, optimiser, scheduler and RNG in place; return the step and saved config."""
    state_file = path / "state.json"
    if not state_file.exists():
        raise CheckpointError(f"{path} is not an afp checkpoint (no state.json)")
    try:
        state = json.loads(state_file.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{state_file} is corrupt: {e}") from e
    if state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an afp checkpoint (format={state.get('format')!r})")
    if state["fingerprint"] != fp:
        raise CheckpointError(
            f"checkpoint {path} does not match this run: it was made for a different adapter or set of trainable "
            f"parameters (fingerprint {state['fingerprint']} != {fp})"
        )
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
    _set_rng_state(rng_t, state["rng"])
    return TrainState(step=int(state["step"]), config=state["config"], fingerprint=fp, extra=state.get("extra", {}))
