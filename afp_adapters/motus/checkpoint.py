"""Real Motus (thu-ml/Motus): importing a clone, building/loading/saving it, and its text encoders.

Motus is not a package. With a clone at ``policy.motus_root`` (or on ``PYTHONPATH``) the adapter imports
``models.motus`` (``Motus``, ``MotusConfig``) the way Motus's own ``train/train.py`` does; ``models.motus``
itself puts the clone's ``bak/`` on ``sys.path`` for the Wan modules (``wan.modules.model``,
``wan.modules.t5``).

- Config: ``policy.motus_config`` is a JSON or YAML file (or a mapping) of ``MotusConfig`` fields; any
  other ``policy.<field>`` that is a ``MotusConfig`` field overrides it. The dataset's state and action
  dimensions fill ``action_state_dim`` / ``action_dim`` when the config leaves them out.
- Weights: Motus's own layout, ``mp_rank_00_model_states.pt`` holding ``{"module": state_dict}``, read by
  ``Motus.load_checkpoint``. :func:`save_real` writes that file, ``motus_config.json`` (the config it was
  built with, which :func:`load_real` reads back) and ``afp_motus.json`` (cameras, normalisation).
- Text: Motus trains on pre-encoded T5 embeddings of the instruction (``wan.modules.t5.T5EncoderModel``,
  ``models_t5_umt5-xxl-enc-bf16.pth`` and ``google/umt5-xxl`` under ``wan_checkpoint_path``, padded to 512
  tokens) and on Qwen3-VL processor inputs of the instruction and the first frame (``AutoProcessor`` at
  ``vlm_checkpoint_path``, chat template with the image then the text, generation prompt added).
  :class:`MotusText` computes both from the dataset's task strings with those encoders; T5 embeddings are
  cached per distinct task string.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

WEIGHTS_FILE = "mp_rank_00_model_states.pt"
CONFIG_FILE = "motus_config.json"
AFP_FILE = "afp_motus.json"
TINY_MARKER = "afp_motus_tiny.json"
T5_CHECKPOINT = "models_t5_umt5-xxl-enc-bf16.pth"
T5_TOKENIZER = "google/umt5-xxl"
# Policy options the adapter reads itself (everything else must be a MotusConfig field).
ADAPTER_OPTIONS = ("tiny", "motus_root", "motus_config", "cameras", "head_rows", "query_rows", "normalization",
                   "t5_checkpoint", "t5_tokenizer", "text_len", "text_dtype")


class MotusNotFoundError(ImportError):
    """No Motus clone importable; the message says what to pass."""


def import_motus(root: str | None) -> Any:
    """Motus's ``models.motus`` from the clone at ``root`` (put first on ``sys.path``) or the path."""
    if root is not None:
        path = Path(root).expanduser().resolve()
        if not (path / "models" / "motus.py").is_file():
            raise MotusNotFoundError(f"policy.motus_root={root} is not a Motus clone (no models/motus.py there): "
                                     "clone https://github.com/thu-ml/Motus and pass its folder")
        if str(path) not in sys.path:
            sys.path.insert(0, str(path))
        loaded = sys.modules.get("models.motus")
        if loaded is not None and not str(getattr(loaded, "__file__", "")).startswith(str(path)):
            raise MotusNotFoundError(f"another Motus is already imported from {loaded.__file__}; one process "
                                     f"can use one Motus clone (asked for {path})")
    try:
        return importlib.import_module("models.motus")
    except ModuleNotFoundError as e:
        if e.name not in ("models", "models.motus"):
            raise  # a requirement of Motus itself is missing: show it as it is
        raise MotusNotFoundError(
            "Motus is not importable: clone https://github.com/thu-ml/Motus, install its requirements and pass "
            "--set policy.motus_root=/path/to/Motus (or put it on PYTHONPATH)") from e


def read_config_file(value: Any) -> dict[str, Any]:
    """``policy.motus_config`` as a dict: a mapping, or a JSON/YAML file of MotusConfig fields."""
    if value is None:
        return {}
    if isinstance(value, Mapping):
        return dict(value)
    path = Path(str(value)).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"policy.motus_config={value}: no such file (a JSON or YAML of MotusConfig fields)")
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, Mapping):
        raise ValueError(f"{path} must hold a mapping of MotusConfig fields")
    return dict(data)


def config_fields(module: Any, options: Mapping[str, Any], dims: tuple[int, int], base: Mapping[str, Any] | None = None
                  ) -> dict[str, Any]:
    """MotusConfig fields from a saved/base config, ``policy.motus_config`` and ``policy.<field>`` options."""
    known = {f.name for f in dataclasses.fields(module.MotusConfig) if f.init}
    fields = {**dict(base or {}), **read_config_file(options.get("motus_config"))}
    extra = {k: v for k, v in options.items() if k not in ADAPTER_OPTIONS}
    unknown = sorted(set(extra) - known) + sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"unknown Motus policy options {unknown}: use MotusConfig fields or {list(ADAPTER_OPTIONS)}")
    fields.update(extra)
    state_dim, action_dim = dims
    fields.setdefault("action_state_dim", state_dim)
    fields.setdefault("action_dim", action_dim)
    if (int(fields["action_state_dim"]), int(fields["action_dim"])) != (state_dim, action_dim):
        raise ValueError(f"the Motus config has state/action dims {fields['action_state_dim']}/{fields['action_dim']} "
                         f"but the dataset has {state_dim}/{action_dim}")
    return fields


def build_real(options: Mapping[str, Any], dims: tuple[int, int], base: Mapping[str, Any] | None = None
               ) -> tuple[nn.Module, dict[str, Any], Any]:
    """``Motus(MotusConfig(**fields))`` from the clone; returns the policy, its config fields and the module."""
    module = import_motus(options.get("motus_root"))
    fields = config_fields(module, options, dims, base)
    return module.Motus(module.MotusConfig(**fields)), fields, module


def load_real(path: str | Path, options: Mapping[str, Any], dims: tuple[int, int]) -> tuple[nn.Module, dict[str, Any]]:
    """A Motus checkpoint folder (``mp_rank_00_model_states.pt``); its ``motus_config.json`` when present."""
    p = Path(path)
    if not (p / WEIGHTS_FILE).is_file():
        raise FileNotFoundError(f"{p} holds no {WEIGHTS_FILE} (Motus's checkpoint layout)")
    saved = json.loads((p / CONFIG_FILE).read_text()) if (p / CONFIG_FILE).is_file() else None
    if saved is None and options.get("motus_config") is None:
        raise FileNotFoundError(f"{p} has no {CONFIG_FILE}: pass --set policy.motus_config=FILE (JSON/YAML of "
                                "MotusConfig fields, as in Motus's configs/)")
    policy, fields, _ = build_real(options, dims, base=saved)
    policy.load_checkpoint(str(p))
    return policy, fields


def save_real(policy: nn.Module, path: str | Path, fields: Mapping[str, Any], afp_state: Mapping[str, Any]) -> None:
    """Motus's layout plus the config it needs to rebuild (so the folder reloads with :func:`load_real`)."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"module": {k: v.detach().cpu() for k, v in policy.state_dict().items()}}, out / WEIGHTS_FILE)
    (out / CONFIG_FILE).write_text(json.dumps(dict(fields), indent=2, default=str))
    (out / AFP_FILE).write_text(json.dumps(dict(afp_state), indent=2))


class MotusText:
    """Motus's two text inputs from task strings: T5 embeddings (video expert) and VLM inputs (und expert)."""

    def __init__(self, fields: Mapping[str, Any], options: Mapping[str, Any]) -> None:
        wan = Path(str(fields.get("wan_checkpoint_path") or ""))
        self.t5_checkpoint = str(options.get("t5_checkpoint") or wan / T5_CHECKPOINT)
        self.t5_tokenizer = str(options.get("t5_tokenizer") or wan / T5_TOKENIZER)
        self.vlm_path = str(fields.get("vlm_checkpoint_path") or "")
        self.text_len = int(options.get("text_len", 512))
        self.dtype_name = options.get("text_dtype")
        self._t5: Any = None
        self._t5_device: torch.device | None = None
        self._processor: Any = None
        self._cache: dict[str, torch.Tensor] = {}

    def _encoder(self, device: torch.device) -> Any:
        """Motus's T5 encoder, built on first use on the policy's device (the trainer moves the policy first)."""
        if self._t5 is None:
            for what, p in (("T5 checkpoint", self.t5_checkpoint), ("T5 tokenizer", self.t5_tokenizer)):
                if not Path(p).exists():
                    raise FileNotFoundError(f"Motus's {what} is not at {p}: set wan_checkpoint_path in the Motus "
                                            f"config or pass --set policy.{'t5_checkpoint' if 'checkpoint' in what else 't5_tokenizer'}=PATH")
            t5 = importlib.import_module("wan.modules.t5")
            dtype = getattr(torch, str(self.dtype_name or ("bfloat16" if device.type == "cuda" else "float32")))
            self._t5 = t5.T5EncoderModel(text_len=self.text_len, dtype=dtype, device=str(device),
                                         checkpoint_path=self.t5_checkpoint, tokenizer_path=self.t5_tokenizer)
            self._t5_device = device
        return self._t5

    @torch.no_grad()
    def language_embeddings(self, tasks: list[str], device: torch.device) -> torch.Tensor:
        """``[B, text_len, dim]``: each task's T5 embedding, zero-padded (Motus's collate)."""
        todo = [t for t in dict.fromkeys(tasks) if t not in self._cache]
        if todo:
            encoder = self._encoder(device)
            for t, emb in zip(todo, encoder(todo, str(self._t5_device))):
                self._cache[t] = emb.detach().float().cpu()
        out = []
        for t in tasks:
            e = self._cache[t][: self.text_len]
            out.append(torch.cat([e, e.new_zeros(self.text_len - e.shape[0], e.shape[1])]))
        return torch.stack(out).to(device)

    def processor(self) -> Any:
        if self._processor is None:
            if not self.vlm_path or not Path(self.vlm_path).exists():
                raise FileNotFoundError(f"Motus's VLM is not at {self.vlm_path!r}: set vlm_checkpoint_path in the "
                                        "Motus config (a Qwen3-VL folder with its processor)")
            from transformers import AutoProcessor

            self._processor = AutoProcessor.from_pretrained(self.vlm_path)
        return self._processor

    @torch.no_grad()
    def vlm_inputs(self, tasks: list[str], first_frames: torch.Tensor) -> dict[str, torch.Tensor]:
        """Qwen3-VL inputs of (first frame, instruction) per sample, right-padded with zeros like Motus's collate.

        On the frames' device (the policy's, after the trainer moved it)."""
        from PIL import Image

        proc = self.processor()
        device = first_frames.device
        items = []
        for task, frame in zip(tasks, first_frames):
            arr = (frame.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
            image = Image.fromarray(arr)
            messages = [{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": task}]}]
            text = proc.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
            items.append(proc(text=[text], images=[image], padding=True, return_tensors="pt"))
        longest = max(int(x["input_ids"].shape[1]) for x in items)

        def pad(t: torch.Tensor) -> torch.Tensor:
            return torch.cat([t, t.new_zeros(t.shape[0], longest - t.shape[1])], dim=1)

        out = {
            "input_ids": torch.cat([pad(x["input_ids"]) for x in items]).to(device),
            "attention_mask": torch.cat([pad(x["attention_mask"]) for x in items]).to(device),
            "pixel_values": torch.cat([x["pixel_values"] for x in items]).to(device),
            "image_grid_thw": torch.cat([x["image_grid_thw"] for x in items]).to(device),
        }
        if all("mm_token_type_ids" in x for x in items):  # transformers 5 processors: the M-RoPE token types
            out["mm_token_type_ids"] = torch.cat([pad(x["mm_token_type_ids"]) for x in items]).to(device)
        return out
