"""Masker checkpoints: safetensors weights with the config beside them, plus the trainer's state.

A checkpoint is a folder::

    model.safetensors      the model's state dict
    masker.json            {"format": "afp-masker", "version": 1, "model": {...MaskerConfig...}, ...}
    trainer.safetensors    optimiser tensors and the torch RNG state (only for resuming)
    trainer.json           optimiser param groups, epoch / batch / step counters, python RNG state

Loading checks the format tag, that every tensor is present with the shape the config implies, and
reports a corrupt file or a config/weights mismatch by name instead of a bare ``load_state_dict`` error.

Durability: a checkpoint is filled under a temporary name (``.tmp_step_*``), ``masker.json`` records a
sha256 per file, every file and the folder are fsynced, and only then is it renamed into place (parent
folder synced). A run folder's latest checkpoint is the newest *intact* one: a damaged newest falls back
to the previous kept one with a warning naming both. Temporaries of killed saves are removed when
training starts (:func:`remove_stale`).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from afp.atomic import fsync_dir, fsync_tree, remove_stale_temps, replacing_dir, sha256_file, storage_errors
from afp.errors import UserError
from afp.masker.config import MaskerConfig

FORMAT = "afp-masker"
VERSION = 1
MODEL_FILE = "model.safetensors"
META_FILE = "masker.json"
TRAINER_FILE = "trainer.safetensors"
TRAINER_META = "trainer.json"
#: Name prefix of the folder a save fills before it is renamed into place (what a killed save leaves).
TMP_PREFIX = ".tmp_"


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
        raise MaskerCheckpointError(f"{path} is not a masker checkpoint (expected a folder with {MODEL_FILE} and "
                                    f"{META_FILE}); pass a checkpoint or run folder written by `afp masker train`")
    if not (p / META_FILE).is_file():
        raise MaskerCheckpointError(f"{p} has {MODEL_FILE} but no {META_FILE} beside it: the model config is needed to load it")
    return p


def _candidates(run_dir: Path) -> list[Path]:
    """``checkpoints/step_*`` (or ``step_*``) folders of a run with a model file, newest step first."""
    cands = []
    for base in (run_dir / "checkpoints", run_dir):
        if base.is_dir():
            for p in base.glob("step_*"):
                if (p / MODEL_FILE).is_file() and p.name[5:].isdigit():
                    cands.append((int(p.name[5:]), p))
    return [p for _, p in sorted(cands, reverse=True)]


def latest_checkpoint(run_dir: str | os.PathLike[str], *, warn: Callable[[str], None] | None = None) -> Path | None:
    """The newest intact ``checkpoints/step_*`` (or ``step_*``) folder of a run, by step number.

    A newest folder that fails :func:`verify_checkpoint` is passed over with a warning naming it and the
    one used instead; ``None`` when the run has no checkpoint, :class:`MaskerCheckpointError` when none
    is intact.
    """
    cands = _candidates(Path(run_dir))
    if not cands:
        return None
    problems: list[str] = []
    for cand in cands:
        try:
            verify_checkpoint(cand)
        except MaskerCheckpointError as e:
            problems.append(str(e))
            continue
        if problems:
            (warn or (lambda m: warnings.warn(m, stacklevel=3)))(
                f"latest masker checkpoint {cands[0].name} is unusable ({problems[0]}); "
                f"falling back to {cand.name}, the newest intact checkpoint")
        return cand
    raise MaskerCheckpointError(f"no intact masker checkpoint in {run_dir} ({'; '.join(problems[:3])}); "
                                "train again into a new --out")


def remove_stale(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary folders of saves that were killed (``checkpoints/.tmp_*``); returns them."""
    return remove_stale_temps(Path(run_dir) / "checkpoints", (TMP_PREFIX,))


def verify_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``masker.json`` of a checkpoint folder after checking its format and each file's sha256 (if recorded)."""
    p = Path(path)
    meta = _read_meta_file(p)
    for name, digest in (meta.get("files") or {}).items():
        f = p / name
        if not f.is_file():
            raise MaskerCheckpointError(f"masker checkpoint {p} is corrupt: {name} is missing")
        if sha256_file(f) != digest:
            raise MaskerCheckpointError(f"masker checkpoint {p} is corrupt: {name} does not match its sha256 in "
                                        f"{META_FILE}; use an older checkpoint or train again")
    return meta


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
    """Write a checkpoint folder durably and atomically (filled and fsynced under a temporary name, then renamed).

    A full disk or an unwritable folder raises :class:`~afp.atomic.StorageError` and leaves ``path`` (and
    any older checkpoint) as it was, with no temporary folder behind.
    """
    final = Path(path)
    tmp = final.parent / f"{TMP_PREFIX}{final.name}_{os.getpid()}"
    with storage_errors(final.parent, "write a masker checkpoint in"):
        final.parent.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        tmp.mkdir()
        with replacing_dir(tmp, final):
            state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
            save_file(state, str(tmp / MODEL_FILE), metadata={"format": FORMAT, "version": str(VERSION)})
            files = [MODEL_FILE]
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
                files += [TRAINER_FILE, TRAINER_META]
            meta = {"format": FORMAT, "version": VERSION, "model": config.model_dump(), **(extra or {}),
                    "files": {name: sha256_file(tmp / name) for name in files}}
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
            fsync_tree(tmp)
        fsync_dir(final.parent)
    return final


def _read_meta_file(p: Path) -> dict[str, Any]:
    try:
        meta = json.loads((p / META_FILE).read_text())
    except FileNotFoundError:
        raise MaskerCheckpointError(f"{p} has no {META_FILE}: not a complete masker checkpoint") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise MaskerCheckpointError(f"{p / META_FILE} is corrupt (not valid JSON: {e}); use an older checkpoint "
                                    "or train again") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise MaskerCheckpointError(f"{p / META_FILE} is not an afp masker checkpoint (format={fmt!r}); "
                                    "pass a folder written by `afp masker train`")
    if int(meta.get("version", 0)) > VERSION:
        raise MaskerCheckpointError(f"{p} was written by a newer afp (checkpoint version {meta['version']} > {VERSION}); "
                                    "upgrade afp")
    return meta


def read_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    return _read_meta_file(checkpoint_dir(path))


def load_state(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    p = checkpoint_dir(path) / MODEL_FILE
    try:
        return load_file(str(p))
    except (SafetensorError, OSError, ValueError) as e:
        raise MaskerCheckpointError(f"{p} is corrupt or unreadable ({e}); use an older checkpoint or train again") from e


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
        raise MaskerCheckpointError(f"{where} does not match the model built from its config: " + "; ".join(parts)
                                    + "; the weights come from another masker configuration: use the checkpoint's own "
                                    f"{META_FILE}, or train again")
    model.load_state_dict(state, strict=True)


def load_masker(path: str | os.PathLike[str], *, device: str | torch.device = "cpu"):
    """``(AFPMasker, meta)`` from a checkpoint folder (files checked against their sha256); the model is in eval mode."""
    from pydantic import ValidationError

    from afp.masker.model import AFPMasker

    p = checkpoint_dir(path)
    meta = verify_checkpoint(p)
    try:
        cfg = MaskerConfig.model_validate({**meta["model"], "backbone_pretrained": False})
    except (ValidationError, KeyError, TypeError) as e:
        first = str(e).splitlines()[:2]
        raise MaskerCheckpointError(f"{p / META_FILE} has an invalid model config ({' '.join(first)}); "
                                    "pass a checkpoint written by `afp masker train`") from e
    model = AFPMasker(cfg)
    load_weights_into(model, load_state(p), str(p / MODEL_FILE))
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
