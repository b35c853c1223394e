"""Masker checkpoints: safetensors weights with the config beside them, plus the trainer's state.

A checkpoint is a folder::

    model.safetensors      the model's state dict
    masker.json            {"format": "afp-masker", "version": 1, "model": {...MaskerConfig...}, ...}
    trainer.safetensors    optimiser tensors and the torch RNG state (only for resuming)
    trainer.json           optimiser param groups, epoch / batch / step counters, python RNG state

Loading checks the format tag, that every tensor is present with the shape the config implies, and
reports a corrupt file or a config/weights mismatch by name instead of a bare ``load_state_dict`` error.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from afp.atomic import replacing_dir
from afp.errors import UserError
from afp.masker.config import MaskerConfig

FORMAT = "afp-masker"
VERSION = 1
MODEL_FILE = "model.safetensors"
META_FILE = "masker.json"
TRAINER_FILE = "trainer.safetensors"
TRAINER_META = "trainer.json"


class MaskerCheckpointError(UserError, RuntimeError):
    """A checkpoint is missing, corrupt, or does not match the model it is loaded into."""


def checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    """Accept a checkpoint folder or its ``model.safetensors``; a run folder resolves to its latest checkpoint."""
    p = Path(path)
    if p.is_file() and p.name == MODEL_FILE:
        p = p.parent
    if p.is_dir() and not (p / MODEL_FILE).exists():
        latest = latest_checkpoint(p)
        if latest is not None:
            p = latest
    if not (p / MODEL_FILE).is_file():
        raise MaskerCheckpointError(f"{path} is not a masker checkpoint (expected a folder with {MODEL_FILE} and {META_FILE})")
    if not (p / META_FILE).is_file():
        raise MaskerCheckpointError(f"{p} has {MODEL_FILE} but no {META_FILE} beside it: the model config is needed to load it")
    return p


def latest_checkpoint(run_dir: str | os.PathLike[str]) -> Path | None:
    """The newest ``checkpoints/step_*`` (or ``step_*``) folder of a run, by step number."""
    root = Path(run_dir)
    cands = []
    for base in (root / "checkpoints", root):
        if base.is_dir():
            for p in base.glob("step_*"):
                if (p / MODEL_FILE).is_file() and p.name[5:].isdigit():
                    cands.append((int(p.name[5:]), p))
    return max(cands)[1] if cands else None


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.item() if x.numel() == 1 else x.tolist()
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    return x


def save_checkpoint(path: str | os.PathLike[str], model: torch.nn.Module, config: MaskerConfig, *,
                    extra: dict[str, Any] | None = None, optimizer: torch.optim.Optimizer | None = None,
                    trainer_state: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint folder atomically (a temp folder renamed into place)."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}."))
    with replacing_dir(tmp, final):
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / MODEL_FILE), metadata={"format": FORMAT, "version": str(VERSION)})
        meta = {"format": FORMAT, "version": VERSION, "model": config.model_dump(), **(extra or {})}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
        if optimizer is not None:
            tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
            scalars: dict[str, dict[str, Any]] = {}
            for idx, st in optimizer.state_dict()["state"].items():
                for name, v in st.items():
                    if isinstance(v, torch.Tensor):
                        tensors[f"optim.{idx}.{name}"] = v.detach().cpu().contiguous()
                    else:
                        scalars.setdefault(str(idx), {})[name] = v
            save_file(tensors, str(tmp / TRAINER_FILE))
            tmeta = {"param_groups": _jsonable(optimizer.state_dict()["param_groups"]), "scalars": scalars,
                     **_jsonable(trainer_state or {})}
            (tmp / TRAINER_META).write_text(json.dumps(tmeta))
    return final


def read_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = checkpoint_dir(path)
    try:
        meta = json.loads((p / META_FILE).read_text())
    except json.JSONDecodeError as e:
        raise MaskerCheckpointError(f"{p / META_FILE} is not valid JSON: {e}") from e
    if meta.get("format") != FORMAT:
        raise MaskerCheckpointError(f"{p / META_FILE} is not an afp masker checkpoint (format={meta.get('format')!r})")
    if int(meta.get("version", 0)) > VERSION:
        raise MaskerCheckpointError(f"{p} was written by a newer afp (checkpoint version {meta['version']} > {VERSION})")
    return meta


def load_state(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    p = checkpoint_dir(path) / MODEL_FILE
    try:
        return load_file(str(p))
    except (SafetensorError, OSError, ValueError) as e:
        raise MaskerCheckpointError(f"{p} is corrupt or unreadable: {e}") from e


def load_weights_into(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """``load_state_dict(strict=True)`` with a readable report of missing, unexpected and mis-shaped tensors."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(state)) if own[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {'; '.join(shapes[:3])})")
        if missing:
            parts.append(f"{len(missing)} tensors missing (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensors (e.g. {', '.join(unexpected[:3])})")
        raise MaskerCheckpointError(f"{where} does not match the model built from its config: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)


def load_masker(path: str | os.PathLike[str], *, device: str | torch.device = "cpu"):
    """``(AFPMasker, meta)`` from a checkpoint folder; the model is in eval mode."""
    from pydantic import ValidationError

    from afp.masker.model import AFPMasker

    meta = read_meta(path)
    try:
        cfg = MaskerConfig.model_validate({**meta["model"], "backbone_pretrained": False})
    except (ValidationError, KeyError) as e:
        raise MaskerCheckpointError(f"{checkpoint_dir(path) / META_FILE} has an invalid model config: {e}") from e
    model = AFPMasker(cfg)
    load_weights_into(model, load_state(path), str(checkpoint_dir(path) / MODEL_FILE))
    meta["model"]["backbone_pretrained"] = meta["model"].get("backbone_pretrained", False)
    return model.to(device).eval(), meta


def load_trainer_state(path: str | os.PathLike[str], optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore the optimiser and torch RNG; returns the trainer counters saved with them."""
    p = checkpoint_dir(path)
    if not (p / TRAINER_FILE).is_file() or not (p / TRAINER_META).is_file():
        raise MaskerCheckpointError(f"{p} has no trainer state ({TRAINER_FILE}); it cannot be resumed, only loaded")
    try:
        tensors = load_file(str(p / TRAINER_FILE))
        tmeta = json.loads((p / TRAINER_META).read_text())
    except (SafetensorError, OSError, ValueError) as e:
        raise MaskerCheckpointError(f"{p} trainer state is corrupt: {e}") from e
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    for idx, sc in tmeta.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(sc)
    groups = tmeta["param_groups"]
    if len(groups) != len(optimizer.param_groups) or any(
        len(g["params"]) != len(o["params"]) for g, o in zip(groups, optimizer.param_groups)
    ):
        raise MaskerCheckpointError(f"{p}: optimiser parameter groups do not match this model")
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, RuntimeError) as e:
        raise MaskerCheckpointError(f"{p}: optimiser state does not fit this model: {e}") from e
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"])
    return {k: v for k, v in tmeta.items() if k not in ("param_groups", "scalars")}
