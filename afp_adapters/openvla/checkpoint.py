"""Reading and writing the ``openvla/openvla-7b`` folder layout (config, safetensors shards, tokenizer files).

- :func:`load_native`: a folder in the published layout, or one afp saved (merged weights, or LoRA files over
  a base named in ``adapter_config.json``), into :class:`~afp_adapters.openvla.modeling.OpenVLAForActionPrediction`.
  Every tensor is consumed: a missing, unexpected or mis-shaped tensor is a :class:`CheckpointLayoutError`
  naming it.
- :func:`save_native`: weights under the checkpoint's own names (single file, or shards with
  ``model.safetensors.index.json`` past ``max_shard_bytes``), ``config.json`` with the same fields (``norm_stats``
  updated), and the source folder's other files (tokenizer, image processor, the remote code) copied, so
  the OpenVLA project's own environment can deploy the folder.
- :func:`load_remote_code_model`: the checkpoint's own classes (``trust_remote_code``) for checkpoints afp
  does not know; needs the checkpoint's pinned environment (openvla-7b: timm 0.9.10-0.9.16, transformers 4.40).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from afp.kit import UserError, require_package
from afp_adapters.openvla.modeling import (
    CheckpointLayoutError,
    OpenVLAForActionPrediction,
    to_checkpoint_name,
    to_module_name,
)

__all__ = [
    "DEFAULT_MAX_SHARD_BYTES",
    "is_openvla_layout",
    "load_native",
    "load_remote_code_model",
    "load_tokenizer",
    "read_fields",
    "resolve_checkpoint",
    "resolve_dtype",
    "save_native",
    "weight_names",
]

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
DEFAULT_MAX_SHARD_BYTES = 5 * 1024**3
_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")
_NOT_COPIED = {"config.json", INDEX_FILE, "adapter_config.json", "afp_openvla.json"}


def resolve_checkpoint(path: str | Path) -> Path:
    """A local folder as it is; otherwise a hub id fetched with ``huggingface_hub`` (its cache is reused)."""
    p = Path(path).expanduser()
    if p.is_dir():
        return p
    if p.exists() or str(path).startswith((".", "/", "~")) or str(path).count("/") != 1:
        raise UserError(f"--pretrained {path!r}: no such checkpoint folder (give a folder or a hub id org/name)")
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(str(path)))
    except Exception as e:
        raise UserError(f"--pretrained {path!r}: cannot fetch it from the hub ({type(e).__name__}: {e}); "
                        "download it first (huggingface-cli download) and pass the folder") from e


def load_tokenizer(folder: Path) -> Any:
    """The checkpoint's tokenizer files, never its remote code (``config.json``'s ``auto_map`` is ignored)."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(str(folder), trust_remote_code=False)


def read_fields(folder: Path) -> dict[str, Any]:
    cfg = folder / "config.json"
    if not cfg.is_file():
        raise CheckpointLayoutError(f"{folder} has no config.json: not a checkpoint folder")
    return json.loads(cfg.read_text())


def is_openvla_layout(folder: Path) -> bool:
    """True when ``config.json`` has OpenVLA's vision/LLM fields (the layout :func:`load_native` reads)."""
    try:
        f = read_fields(folder)
    except CheckpointLayoutError:
        return False
    return "timm_model_ids" in f and "text_config" in f


def _weight_files(folder: Path) -> list[Path]:
    index = folder / INDEX_FILE
    if index.is_file():
        names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        missing = [n for n in names if not (folder / n).is_file()]
        if missing:
            raise CheckpointLayoutError(f"{index} names shard files that are not there: {missing}")
        return [folder / n for n in names]
    if (folder / SINGLE_FILE).is_file():
        return [folder / SINGLE_FILE]
    if any(folder.glob("*.bin")):
        raise CheckpointLayoutError(f"{folder} holds PyTorch .bin weights; afp reads safetensors only "
                                    "(convert with safetensors' convert script)")
    return []


def weight_names(folder: Path) -> dict[str, tuple[int, ...]]:
    """Every tensor name in the folder's safetensors files with its shape (nothing is read into memory)."""
    from safetensors import safe_open

    out: dict[str, tuple[int, ...]] = {}
    for f in _weight_files(folder):
        with safe_open(str(f), framework="pt") as sf:
            for k in sf.keys():
                out[k] = tuple(sf.get_slice(k).get_shape())
    return out


def _iter_tensors(folder: Path) -> Iterator[tuple[str, torch.Tensor]]:
    from safetensors import safe_open

    for f in _weight_files(folder):
        with safe_open(str(f), framework="pt") as sf:
            for k in sf.keys():
                yield k, sf.get_tensor(k)


def resolve_dtype(dtype: torch.dtype | str | None, device: str | torch.device = "cpu") -> torch.dtype:
    """``None``/``"auto"``: bfloat16 when a GPU is there (or ``device`` is one), float32 on a CPU-only machine."""
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype in (None, "auto"):
        on_gpu = torch.device(device).type == "cuda" or torch.cuda.is_available()
        return torch.bfloat16 if on_gpu else torch.float32
    name = str(dtype).replace("torch.", "")
    aliases = {"bf16": "bfloat16", "fp16": "float16", "half": "float16", "fp32": "float32", "float": "float32"}
    value = getattr(torch, aliases.get(name, name), None)
    if not isinstance(value, torch.dtype) or not value.is_floating_point:
        raise UserError(f"policy.dtype={dtype!r} is not a floating dtype; use bfloat16, float16, float32 or auto")
    return value


def _names_list(names: set[str], n: int = 5) -> str:
    s = sorted(names)
    return ", ".join(s[:n]) + (f" (and {len(s) - n} more)" if len(s) > n else "")


def consume_weights(model: OpenVLAForActionPrediction, folder: Path, *, dtype: torch.dtype,
                    device: str | torch.device = "cpu") -> None:
    """Assign every checkpoint tensor to ``model`` (built on the meta device); refuse any mismatch by name."""
    expected = {to_checkpoint_name(k): tuple(v.shape) for k, v in model.state_dict().items()}
    found = weight_names(folder)
    if not found:
        raise CheckpointLayoutError(f"{folder} has no {SINGLE_FILE} or {INDEX_FILE}: no weights to load")
    missing, unexpected = set(expected) - set(found), set(found) - set(expected)
    if missing:
        raise CheckpointLayoutError(f"{folder}: the checkpoint lacks {len(missing)} tensor(s) the model needs: "
                                    f"{_names_list(missing)}")
    if unexpected:
        raise CheckpointLayoutError(f"{folder}: the checkpoint has {len(unexpected)} tensor(s) the model does not "
                                    f"know: {_names_list(unexpected)}")
    bad = {k: (found[k], expected[k]) for k in expected if found[k] != expected[k]}
    if bad:
        k, (got, want) = next(iter(sorted(bad.items())))
        raise CheckpointLayoutError(f"{folder}: tensor {k} has shape {list(got)}, the config says {list(want)}"
                                    + (f" ({len(bad) - 1} more mismatch)" if len(bad) > 1 else ""))
    state = {}
    for k, t in _iter_tensors(folder):
        state[to_module_name(k)] = t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)
    model.load_state_dict(state, strict=True, assign=True)
    _rebuild_buffers(model, device)


def _rebuild_buffers(model: OpenVLAForActionPrediction, device: str | torch.device) -> None:
    """Non-persistent buffers (Llama's rotary ``inv_freq``) are not in the checkpoint: rebuild them."""
    inner = model.language_model.model
    rot = getattr(inner, "rotary_emb", None)
    if rot is not None and any(b.is_meta for b in rot.buffers()):
        inner.rotary_emb = type(rot)(config=model.config.text_config, device=torch.device(device))
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:
        raise CheckpointLayoutError(f"after loading, these tensors have no values: {_names_list(set(left))}")


def load_native(folder: Path, *, dtype: torch.dtype | str | None = None,
                device: str | torch.device = "cpu") -> OpenVLAForActionPrediction:
    """A folder in the openvla-7b layout (or saved by afp) as afp's native model, in ``dtype``."""
    folder = resolve_checkpoint(folder)
    fields = read_fields(folder)
    dt = resolve_dtype(dtype, device)
    if _weight_files(folder):
        model = OpenVLAForActionPrediction.from_config_fields(fields, meta=True)
        consume_weights(model, folder, dtype=dt, device=device)
        return model.eval()
    lora = folder / "adapter_config.json"
    if not lora.is_file():
        raise CheckpointLayoutError(f"{folder} has neither weights ({SINGLE_FILE}/{INDEX_FILE}) nor LoRA files "
                                    "(adapter_config.json)")
    base = base_folder(folder)
    model = load_native(base, dtype=dt, device=device)
    peft = require_package("peft", "openvla")
    merged = peft.PeftModel.from_pretrained(model, str(folder)).merge_and_unload()
    set_norm_stats(merged, fields.get("norm_stats"))
    return merged.eval()


def base_folder(folder: Path) -> Path:
    """The base checkpoint of a LoRA folder: ``adapter_config.json``'s ``base_model_name_or_path``."""
    cfg = json.loads((folder / "adapter_config.json").read_text())
    base = cfg.get("base_model_name_or_path")
    if not base:
        raise CheckpointLayoutError(f"{folder / 'adapter_config.json'} does not name its base checkpoint")
    p = Path(base)
    if not p.is_absolute() and (folder / p).is_dir():
        p = folder / p
    return resolve_checkpoint(p if p.is_dir() else base)


def set_norm_stats(model: OpenVLAForActionPrediction, norm_stats: Mapping[str, Any] | None) -> None:
    """Replace the model's ``norm_stats`` (config and the config.json it writes)."""
    if norm_stats is None:
        return
    model.config.norm_stats = dict(norm_stats)
    model.checkpoint_fields["norm_stats"] = json.loads(json.dumps(dict(norm_stats)))


def checkpoint_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict under the checkpoint's names, each tensor contiguous and unshared."""
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for k, v in model.state_dict().items():
        t = v.detach().contiguous()
        if t.data_ptr() in seen:
            t = t.clone()
        seen.add(t.data_ptr())
        out[to_checkpoint_name(k)] = t.cpu()
    return out


def save_native(model: OpenVLAForActionPrediction, out: Path, *, source: Path | None = None,
                norm_stats: Mapping[str, Any] | None = None, max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES) -> None:
    """Write the folder: weights in the checkpoint's names, the same config fields, ``source``'s other files."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    if source is not None:
        copy_side_files(source, out)
    set_norm_stats(model, norm_stats)
    state = checkpoint_state(model)
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for k, t in state.items():
        n = t.numel() * t.element_size()
        if shards[-1] and size + n > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][k] = t
        size += n
    for stale in [*out.glob("model-*-of-*.safetensors"), out / SINGLE_FILE, out / INDEX_FILE]:
        stale.unlink(missing_ok=True)
    if len(shards) == 1:
        save_file(shards[0], str(out / SINGLE_FILE), metadata={"format": "pt"})
    else:
        weight_map = {}
        for i, sh in enumerate(shards, start=1):
            name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
            save_file(sh, str(out / name), metadata={"format": "pt"})
            weight_map.update({k: name for k in sh})
        total = sum(t.numel() * t.element_size() for t in state.values())
        (out / INDEX_FILE).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                                 indent=2))
    write_fields(model, out)


def write_fields(model: OpenVLAForActionPrediction, out: Path) -> None:
    """``config.json``: the fields the model was read from (norm_stats current), or its config's when built here."""
    fields = dict(model.checkpoint_fields) if model.checkpoint_fields else model.config.to_dict()
    if model.config.norm_stats is not None:
        fields["norm_stats"] = json.loads(json.dumps(model.config.norm_stats))
    (out / "config.json").write_text(json.dumps(fields, indent=2))


def copy_side_files(source: Path, out: Path) -> None:
    """Copy tokenizer, image-processor and code files (not weights, config, or LoRA files)."""
    for f in source.iterdir():
        if f.is_file() and f.name not in _NOT_COPIED and not f.name.endswith(_WEIGHT_SUFFIXES):
            shutil.copyfile(f, out / f.name)


def load_remote_code_model(path: str, *, dtype: torch.dtype | None = None, **kwargs: Any) -> nn.Module:
    """The checkpoint's own classes via ``trust_remote_code`` (``auto_map['AutoModelForVision2Seq']``).

    For checkpoints afp does not know. The code runs in *this* environment, so it needs the checkpoint's own
    pinned versions (openvla-7b's refuses timm other than 0.9.10-0.9.16 and was written for transformers 4.40).
    """
    require_package("transformers", "openvla")
    from transformers import AutoConfig
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    config = AutoConfig.from_pretrained(path, trust_remote_code=True)
    ref = (getattr(config, "auto_map", None) or {}).get("AutoModelForVision2Seq")
    if ref is None:
        raise UserError(f"{path!r}: config.json has no auto_map['AutoModelForVision2Seq'], so there is no remote "
                        "code to run; drop policy.remote_code to use afp's native OpenVLA loader")
    cls = get_class_from_dynamic_module(ref, path)
    kwargs.setdefault("attn_implementation", "sdpa")
    if dtype is not None:
        kwargs["dtype"] = dtype
    return cls.from_pretrained(path, config=config, **kwargs)
