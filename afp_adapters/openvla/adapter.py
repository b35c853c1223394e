"""The ``openvla`` adapter: OpenVLA (Prismatic: DINOv2 + SigLIP, projector, Llama-2) with LoRA.

OpenVLA is not a PyPI package and not in transformers; users load the HF checkpoint's own classes:

    from transformers import AutoModelForVision2Seq
    vla = AutoModelForVision2Seq.from_pretrained("openvla/openvla-7b", trust_remote_code=True)

(transformers 5.x removed ``AutoModelForVision2Seq``; :func:`load_openvla_model` then resolves the same
class from the checkpoint's ``auto_map``.) The adapter touches the model only through its attribute
structure — ``vision_backbone``, ``projector``, ``language_model``, ``config`` — so it runs unchanged on
the 7B checkpoint and on the tiny test model in :mod:`afp_adapters.openvla.tiny`.

What the adapter does, following OpenVLA's fine-tuning recipe:

- Prompt ``"In: What action should the robot take to {instruction}?\\nOut: "`` (instruction lower-cased),
  then the action tokens and ``</s>``; loss on the action tokens and ``</s>`` only. The ids are built
  directly (prompt ids + action ids + eos), never by round-tripping action tokens through text.
- Actions are normalised to [-1, 1] with the dataset's 1st/99th percentiles (min/max when the dataset
  has no quantiles), discretised into 256 uniform bins and mapped onto the *last* 256 ids of the
  tokenizer vocabulary (``id = vocab_size - bucket``), as OpenVLA's ``ActionTokenizer``.
- Image tokens: 256 per image (16 x 16) right after BOS. Several cameras (OpenVLA-OFT style) put 256
  tokens per camera one after the other, in ``camera_keys`` order.
- LoRA via PEFT, ``target_modules="all-linear"``, r=32, alpha=16, dropout 0, gaussian init; AdamW 5e-4
  is OpenVLA's learning rate (the trainer owns the optimiser).
- a-bar: attention of the query rows whose next-token prediction is an action token (the positions just
  before each action token: the causal prefix cannot see later patches, so prompt rows would be wrong),
  over the image keys, averaged over heads, those rows and the language-model layers carrying LoRA.
  q and k are taken from each Llama attention's ``q_proj``/``k_proj`` outputs with forward hooks, rotated
  with the layer's own rotary embedding, and fed to :func:`afp.kit.probe.probe_attention`; the hooks
  live only inside :meth:`OpenVLAAdapter.capture` and the model's SDPA path is untouched.
"""

from __future__ import annotations

import json
import math
import sys
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from afp.kit.probe import (
    LayerProbes,
    causal_row_mask,
    check_capture_has_grad,
    outside_checkpoint,
    probe_attention,
)
from afp.extras import require_package
from afp.protocol import AdapterOutput, ImageFit, TokenGrid, ViewGrid, check_attention

IGNORE_INDEX = -100
PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut: "
META_FILE = "afp_openvla.json"
IMAGE_PREFIX = "observation.images."
MASK_PREFIX = "observation.afp_mask."
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


# --------------------------------------------------------------------------------------------------
# Loading the host model
# --------------------------------------------------------------------------------------------------
def load_openvla_model(path: str, *, torch_dtype: torch.dtype | str | None = None, **kwargs: Any) -> nn.Module:
    """Load an OpenVLA checkpoint the way its users do (``AutoModelForVision2Seq``, ``trust_remote_code``).

    On transformers versions without ``AutoModelForVision2Seq`` the class named by the checkpoint's
    ``auto_map["AutoModelForVision2Seq"]`` is loaded from the checkpoint's own code instead.
    """
    transformers = require_package("transformers", "openvla")
    kwargs.setdefault("attn_implementation", "sdpa")
    if torch_dtype is not None:
        kwargs["dtype"] = torch_dtype
    auto = getattr(transformers, "AutoModelForVision2Seq", None)
    if auto is not None:
        return auto.from_pretrained(path, trust_remote_code=True, **kwargs)
    from transformers import AutoConfig
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    config = AutoConfig.from_pretrained(path, trust_remote_code=True)
    ref = (getattr(config, "auto_map", None) or {}).get("AutoModelForVision2Seq")
    if ref is None:
        raise ValueError(
            f"{path!r} is not an OpenVLA remote-code checkpoint: its config.json has no "
            "auto_map['AutoModelForVision2Seq']"
        )
    cls = get_class_from_dynamic_module(ref, path)
    return cls.from_pretrained(path, config=config, **kwargs)


def unwrap(policy: nn.Module) -> nn.Module:
    """The OpenVLA model inside a PEFT wrapper (or the model itself)."""
    get_base = getattr(policy, "get_base_model", None)
    model = get_base() if callable(get_base) else policy
    for attr in ("vision_backbone", "projector", "language_model", "config"):
        if not hasattr(model, attr):
            raise TypeError(
                f"{type(model).__name__} is not an OpenVLA model: it has no {attr!r} attribute "
                "(expected vision_backbone, projector, language_model, config)"
            )
    return model


def decoder_layers(model: nn.Module) -> list[nn.Module]:
    """The Llama decoder layers of ``model.language_model`` (``LlamaForCausalLM.model.layers``)."""
    lm = model.language_model
    inner = getattr(lm, "model", lm)
    layers = getattr(inner, "layers", None)
    if layers is None:
        raise TypeError(f"cannot find decoder layers in {type(lm).__name__} (expected language_model.model.layers)")
    return list(layers)


# --------------------------------------------------------------------------------------------------
# Action tokenizer (256 uniform bins on [-1, 1] -> the last 256 vocabulary ids)
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ActionTokenizer:
    """OpenVLA's action discretisation: ``id = vocab_size - bucket`` with ``bucket`` in ``[1, n_bins]``."""

    vocab_size: int
    n_bins: int = 256
    min_action: float = -1.0
    max_action: float = 1.0

    def __post_init__(self) -> None:
        if self.vocab_size <= self.n_bins:
            raise ValueError(f"vocabulary ({self.vocab_size}) must be larger than the number of bins ({self.n_bins})")

    @property
    def bins(self) -> torch.Tensor:
        return torch.linspace(self.min_action, self.max_action, self.n_bins, dtype=torch.float64)

    @property
    def bin_centers(self) -> torch.Tensor:
        b = self.bins
        return (b[:-1] + b[1:]) / 2

    @property
    def first_id(self) -> int:
        """Smallest id an action can take."""
        return self.vocab_size - self.n_bins

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        a = actions.detach().to(torch.float64).clamp(self.min_action, self.max_action)
        bucket = torch.bucketize(a, self.bins.to(a.device), right=True)  # == np.digitize, in [1, n_bins]
        return (self.vocab_size - bucket).to(torch.long)

    def decode(self, ids: torch.Tensor) -> torch.Tensor:
        idx = (self.vocab_size - ids.to(torch.long) - 1).clamp(0, self.n_bins - 2)
        return self.bin_centers.to(ids.device)[idx].to(torch.float32)


# --------------------------------------------------------------------------------------------------
# Per-policy state
# --------------------------------------------------------------------------------------------------
@dataclass
class OpenVLASettings:
    """What the adapter remembers about one wrapped policy (saved next to the LoRA weights)."""

    camera_keys: list[str]
    base_path: str | None = None
    chunk_size: int = 1
    action_dim: int = 7
    action_low: list[float] = field(default_factory=list)
    action_high: list[float] = field(default_factory=list)
    lora_r: int = 32
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    image_means: list[list[float]] = field(default_factory=list)
    image_stds: list[list[float]] = field(default_factory=list)


def _image_stats(model: nn.Module, path: str | None) -> tuple[list[list[float]], list[list[float]]]:
    """Per-backbone normalisation: the checkpoint's ``preprocessor_config.json`` when there is one."""
    if path is not None:
        proc = Path(path) / "preprocessor_config.json"
        if proc.is_file():
            data = json.loads(proc.read_text())
            if "means" in data and "stds" in data:
                return [list(m) for m in data["means"]], [list(s) for s in data["stds"]]
    fused = bool(getattr(model.config, "use_fused_vision_backbone", False))
    ids = [str(i).lower() for i in getattr(model.config, "timm_model_ids", [])]
    if fused:
        return [list(IMAGENET_MEAN), list(SIGLIP_MEAN)], [list(IMAGENET_STD), list(SIGLIP_STD)]
    if ids and "siglip" in ids[0]:
        return [list(SIGLIP_MEAN)], [list(SIGLIP_STD)]
    return [list(IMAGENET_MEAN)], [list(IMAGENET_STD)]


def _action_bounds(stats: Mapping[str, Any] | None, action_dim: int) -> tuple[list[float], list[float]]:
    """OpenVLA normalises actions with the 1st/99th percentiles; fall back to min/max, then to [-1, 1]."""
    st = (stats or {}).get("action") or {}

    def pick(*names: str) -> list[float] | None:
        for n in names:
            if n in st:
                return [float(x) for x in torch.as_tensor(st[n]).reshape(-1).tolist()]
        return None

    lo, hi = pick("q01", "min"), pick("q99", "max")
    if lo is None or hi is None:
        return [-1.0] * action_dim, [1.0] * action_dim
    if len(lo) != action_dim or len(hi) != action_dim:
        raise ValueError(f"action statistics have {len(lo)} dims but the dataset's action has {action_dim}")
    return lo, hi


def _feature_shape(feat: Any) -> tuple[int, ...]:
    shape = feat.get("shape") if isinstance(feat, Mapping) else getattr(feat, "shape", None)
    return tuple(int(s) for s in (shape or ()))


# --------------------------------------------------------------------------------------------------
# The adapter
# --------------------------------------------------------------------------------------------------
class OpenVLAAdapter:
    """PolicyAdapter for OpenVLA checkpoints (and OpenVLA-OFT-style multi-camera inputs), trained with LoRA.

    ``build_policy`` makes a randomly initialised *tiny* OpenVLA (for tests and demos) unless the
    overrides name a checkpoint (``{"path": ...}``); ``load_policy`` is how real fine-tuning starts.
    Overrides: ``path``, ``cameras`` (dataset keys, default: all the dataset's cameras), ``chunk_size``
    (actions per sample, default 1 as OpenVLA), ``lora_r``/``lora_alpha``/``lora_dropout``, ``dtype``,
    and for the tiny build any :class:`~afp_adapters.openvla.tiny.TinyOpenVLAConfig` field.
    """

    name = "openvla"
    state_attr = "_afp_openvla"

    # -- construction ---------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        overrides = dict(overrides or {})
        if overrides.get("path"):
            return self.load_policy(str(overrides.pop("path")), dataset_meta, **overrides)
        require_package("timm", "openvla")
        from afp_adapters.openvla.tiny import build_tiny_openvla

        settings_keys = {"cameras", "chunk_size", "lora_r", "lora_alpha", "lora_dropout", "dtype", "seed"}
        tiny_kwargs = {k: v for k, v in overrides.items() if k not in settings_keys}
        model, tokenizer = build_tiny_openvla(seed=int(overrides.get("seed", 0)), **tiny_kwargs)
        return self._wrap(model, tokenizer, dataset_meta, None, overrides, fresh_lora=True)

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """Load a base OpenVLA checkpoint (fresh LoRA) or a folder written by :meth:`save_policy`."""
        require_package("peft", "openvla")
        from transformers import AutoTokenizer

        p = Path(path)
        meta_file = p / META_FILE
        if meta_file.is_file():
            saved = json.loads(meta_file.read_text())
            settings = OpenVLASettings(**saved["settings"])
            base = settings.base_path
            if base is None:
                raise ValueError(f"{meta_file} does not say which base checkpoint the LoRA weights belong to")
            base_dir = (p / base) if not Path(base).is_absolute() and (p / base).exists() else Path(base)
            model = load_openvla_model(str(base_dir), torch_dtype=kwargs.get("dtype"))
            tokenizer = AutoTokenizer.from_pretrained(str(base_dir))
            from peft import PeftModel

            policy = PeftModel.from_pretrained(model, str(p), is_trainable=True)
            if dataset_meta is not None:
                self._check_dataset(settings, dataset_meta)
            settings.base_path = str(base_dir.resolve())
            self._attach(policy, tokenizer, settings)
            return policy
        model = load_openvla_model(path, torch_dtype=kwargs.get("dtype"))
        tokenizer = AutoTokenizer.from_pretrained(path)
        if dataset_meta is None:
            raise ValueError("loading a base OpenVLA checkpoint for fine-tuning needs the dataset's metadata")
        return self._wrap(model, tokenizer, dataset_meta, str(Path(path).resolve()) if p.exists() else path,
                          kwargs, fresh_lora=True)

    def _wrap(self, model: nn.Module, tokenizer: Any, dataset_meta: Any, base_path: str | None,
              overrides: Mapping[str, Any], *, fresh_lora: bool) -> nn.Module:
        require_package("peft", "openvla")
        from peft import LoraConfig, get_peft_model

        features = dict(getattr(dataset_meta, "features", {}) or {})
        cams = list(overrides.get("cameras") or [k for k in features if k.startswith(IMAGE_PREFIX)])
        if not cams:
            raise ValueError("the dataset has no camera features (observation.images.*); OpenVLA needs at least one")
        missing = [c for c in cams if c not in features]
        if missing:
            raise ValueError(f"cameras {missing} are not dataset features; available: "
                             f"{[k for k in features if k.startswith(IMAGE_PREFIX)]}")
        if "action" not in features:
            raise ValueError("the dataset has no 'action' feature")
        action_dim = int(math.prod(_feature_shape(features["action"])) or 0)
        if action_dim <= 0:
            raise ValueError(f"cannot read the action dimension from the dataset feature {features['action']!r}")
        lo, hi = _action_bounds(getattr(dataset_meta, "stats", None), action_dim)
        means, stds = _image_stats(model, base_path)
        settings = OpenVLASettings(
            camera_keys=cams, base_path=base_path, chunk_size=int(overrides.get("chunk_size", 1)),
            action_dim=action_dim, action_low=lo, action_high=hi,
            lora_r=int(overrides.get("lora_r", 32)), lora_alpha=int(overrides.get("lora_alpha", 16)),
            lora_dropout=float(overrides.get("lora_dropout", 0.0)), image_means=means, image_stds=stds,
        )
        if settings.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {settings.chunk_size}")
        if fresh_lora:
            cfg = LoraConfig(r=settings.lora_r, lora_alpha=settings.lora_alpha, lora_dropout=settings.lora_dropout,
                             target_modules="all-linear", init_lora_weights="gaussian")
            policy = get_peft_model(model, cfg)
        else:
            policy = model
        self._attach(policy, tokenizer, settings)
        return policy

    def _attach(self, policy: nn.Module, tokenizer: Any, settings: OpenVLASettings) -> None:
        model = unwrap(policy)
        vocab = int(getattr(model, "vocab_size", 0) or len(tokenizer))
        if getattr(tokenizer, "vocab_size", None) and tokenizer.vocab_size != vocab:
            vocab = int(tokenizer.vocab_size)  # OpenVLA: bins map onto the tokenizer's (unpadded) vocabulary
        state = {"tokenizer": tokenizer, "settings": settings, "actions": ActionTokenizer(vocab_size=vocab)}
        object.__setattr__(policy, self.state_attr, state)

    def _state(self, policy: nn.Module) -> dict[str, Any]:
        state = getattr(policy, self.state_attr, None)
        if state is None:
            raise RuntimeError("this policy was not built or loaded by the openvla adapter (no tokenizer/settings known)")
        return state

    @staticmethod
    def _check_dataset(settings: OpenVLASettings, dataset_meta: Any) -> None:
        features = dict(getattr(dataset_meta, "features", {}) or {})
        missing = [c for c in settings.camera_keys if c not in features]
        if missing:
            raise ValueError(f"the checkpoint was trained on cameras {settings.camera_keys}; the dataset lacks {missing}")

    # -- protocol -------------------------------------------------------------------------------
    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in policy.named_parameters() if p.requires_grad]

    def camera_keys(self, policy: nn.Module) -> list[str]:
        return list(self._state(policy)["settings"].camera_keys)

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        chunk = self._state(policy)["settings"].chunk_size
        if chunk == 1:
            return None
        fps = float(getattr(dataset_meta, "fps", 0) or 0)
        if fps <= 0:
            raise ValueError("the dataset metadata has no fps; an action chunk needs it")
        return {"action": [i / fps for i in range(chunk)]}

    def _grid_side(self, model: nn.Module) -> tuple[int, int]:
        feat = getattr(model.vision_backbone, "featurizer", None)
        grid = getattr(getattr(feat, "patch_embed", None), "grid_size", None)
        if grid is not None:
            return int(grid[0]), int(grid[1])
        side = int(model.config.image_sizes[0]) // 14  # DINOv2/SigLIP patch 14: 224 px -> 16 x 16
        return side, side

    def _image_size(self, model: nn.Module) -> int:
        sizes = getattr(model.config, "image_sizes", None) or [getattr(model.config, "image_size", 224)]
        return int(sizes[0])

    def _fit(self, model: nn.Module) -> ImageFit:
        size = self._image_size(model)
        strategy = str(getattr(model.config, "image_resize_strategy", "resize-naive"))
        if strategy == "letterbox":
            return ImageFit(size, size, resize="keep_aspect", pad="centre")
        if strategy in ("resize-naive", "resize-crop"):
            return ImageFit(size, size, resize="stretch")
        raise ValueError(f"unknown OpenVLA image_resize_strategy {strategy!r}")

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any] | None = None) -> TokenGrid:
        model = unwrap(policy)
        rows, cols = self._grid_side(model)
        fit = self._fit(model)
        n = rows * cols
        views = [ViewGrid(cam, 1 + i * n, rows, cols, fit) for i, cam in enumerate(self.camera_keys(policy))]
        return TokenGrid(tuple(views))

    # -- preprocessing --------------------------------------------------------------------------
    def _pixel_values(self, policy: nn.Module, image: torch.Tensor, cam: str) -> torch.Tensor:
        model = unwrap(policy)
        settings: OpenVLASettings = self._state(policy)["settings"]
        if image.dim() == 5:  # [B, T, C, H, W] from delta timestamps: the current frame is the last one
            image = image[:, -1]
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"{cam} must be [B, 3, H, W] floats in [0, 1], got shape {tuple(image.shape)}")
        if not image.is_floating_point():
            image = image.float() / 255.0
        size = self._image_size(model)
        fit = self._fit(model)
        if fit.resize == "keep_aspect":
            h, w = image.shape[-2:]
            side = max(h, w)
            fill = torch.tensor(settings.image_means[0], dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
            canvas = fill.expand(image.shape[0], 3, side, side).clone()
            top, left = (side - h) // 2, (side - w) // 2
            canvas[..., top : top + h, left : left + w] = image
            image = canvas
        image = F.interpolate(image.float(), size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        chans = []
        for mean, std in zip(settings.image_means, settings.image_stds):
            m = torch.tensor(mean, device=image.device).view(1, 3, 1, 1)
            s = torch.tensor(std, device=image.device).view(1, 3, 1, 1)
            chans.append((image - m) / s)
        return torch.cat(chans, dim=1)

    def _normalise_actions(self, settings: OpenVLASettings, action: torch.Tensor) -> torch.Tensor:
        lo = torch.tensor(settings.action_low, dtype=torch.float32, device=action.device)
        hi = torch.tensor(settings.action_high, dtype=torch.float32, device=action.device)
        span = (hi - lo).clamp(min=1e-8)
        return (2 * (action.float() - lo) / span - 1).clamp(-1, 1)

    def prompt_ids(self, policy: nn.Module, instruction: str) -> list[int]:
        """BOS + the OpenVLA prompt, ending where the first action token goes."""
        tok = self._state(policy)["tokenizer"]
        ids = list(tok(PROMPT_TEMPLATE.format(instruction=instruction.strip().lower()), add_special_tokens=True).input_ids)
        if tok.bos_token_id is not None and (not ids or ids[0] != tok.bos_token_id):
            ids = [tok.bos_token_id, *ids]
        # Llama's SentencePiece swallows the trailing space; OpenVLA's predict_action re-appends "▁" (29871).
        space = tok.convert_tokens_to_ids("\u2581") if "\u2581" in tok.get_vocab() else None
        if space is not None and ids[-1] != space:
            ids.append(int(space))
        return ids

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        state = self._state(policy)
        settings: OpenVLASettings = state["settings"]
        tok, act_tok = state["tokenizer"], state["actions"]
        device = next(unwrap(policy).language_model.parameters()).device
        for key in (*settings.camera_keys, "action", "task"):
            if key not in batch:
                raise KeyError(f"batch has no {key!r}; expected keys {settings.camera_keys + ['action', 'task']}")
        tasks = batch["task"]
        if isinstance(tasks, str):
            tasks = [tasks]
        action = torch.as_tensor(batch["action"])
        if action.dim() == 2:
            action = action.unsqueeze(1)
        if action.dim() != 3 or action.shape[-1] != settings.action_dim:
            raise ValueError(f"action must be [B, {settings.action_dim}] or [B, T, {settings.action_dim}], "
                             f"got {tuple(action.shape)}")
        action = action[:, : settings.chunk_size]
        b = action.shape[0]
        if len(tasks) != b:
            raise ValueError(f"{len(tasks)} task strings for a batch of {b}")
        act_ids = act_tok.encode(self._normalise_actions(settings, action)).reshape(b, -1)
        eos = tok.eos_token_id
        pad = tok.pad_token_id if tok.pad_token_id is not None else eos
        seqs, starts = [], []
        for i, task in enumerate(tasks):
            p = self.prompt_ids(policy, str(task))
            starts.append(len(p))
            seqs.append(p + act_ids[i].tolist() + [eos])
        length = max(len(s) for s in seqs)
        input_ids = torch.full((b, length), pad, dtype=torch.long)
        attention_mask = torch.zeros((b, length), dtype=torch.long)
        labels = torch.full((b, length), IGNORE_INDEX, dtype=torch.long)
        n_act = act_ids.shape[1]
        for i, s in enumerate(seqs):
            input_ids[i, : len(s)] = torch.tensor(s)
            attention_mask[i, : len(s)] = 1
            labels[i, starts[i] : starts[i] + n_act + 1] = input_ids[i, starts[i] : starts[i] + n_act + 1]
        action_pos = torch.tensor(starts).unsqueeze(1) + torch.arange(n_act).unsqueeze(0)  # text positions
        pixels = [self._pixel_values(policy, torch.as_tensor(batch[c]).to(device), c) for c in settings.camera_keys]
        return {
            "input_ids": input_ids.to(device),
            "attention_mask": attention_mask.to(device),
            "labels": labels.to(device),
            "pixel_values": [px.to(dtype=next(unwrap(policy).vision_backbone.parameters()).dtype) for px in pixels],
            "action_positions": action_pos.to(device),
            "action_target": action.reshape(b, -1).to(device),
        }

    # -- forward --------------------------------------------------------------------------------
    def _image_embeddings(self, model: nn.Module, pixels: list[torch.Tensor]) -> torch.Tensor:
        """Projected patch embeddings of every camera, concatenated in camera order: [B, n_cams * 256, D]."""
        backbone = model.vision_backbone
        n_in = getattr(backbone, "num_images_in_input", None)
        if n_in is None and callable(getattr(backbone, "get_num_images_in_input", None)):
            n_in = backbone.get_num_images_in_input()
        if n_in is not None and int(n_in) > 1:
            # OpenVLA-OFT's backbone takes all images stacked on channels and returns their patches in order.
            if int(n_in) != len(pixels):
                raise ValueError(f"the vision backbone expects {n_in} images, the adapter has {len(pixels)} cameras")
            return model.projector(backbone(torch.cat(pixels, dim=1)))
        return torch.cat([model.projector(backbone(px)) for px in pixels], dim=1)

    def _multimodal_inputs(self, model: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        patches = self._image_embeddings(model, list(batch["pixel_values"]))
        ids, mask, labels = batch["input_ids"], batch["attention_mask"], batch["labels"]
        b, n = patches.shape[:2]
        emb = model.language_model.get_input_embeddings()(ids)
        mm = torch.cat([emb[:, :1], patches.to(emb.dtype), emb[:, 1:]], dim=1)
        ones = torch.ones(b, n, dtype=mask.dtype, device=mask.device)
        mm_mask = torch.cat([mask[:, :1], ones, mask[:, 1:]], dim=1)
        ign = torch.full((b, n), IGNORE_INDEX, dtype=labels.dtype, device=labels.device)
        mm_labels = torch.cat([labels[:, :1], ign, labels[:, 1:]], dim=1)
        return {"inputs_embeds": mm, "attention_mask": mm_mask, "labels": mm_labels, "n_patches": torch.tensor(n)}

    def query_rows(self, batch: Mapping[str, Any], n_patches: int) -> torch.Tensor:
        """Multimodal positions whose next-token prediction is an action token: ``[B, n_action_tokens]``."""
        return batch["action_positions"] + n_patches - 1

    def probed_layers(self, policy: nn.Module) -> list[int]:
        """Indices of the LM decoder layers that carry LoRA (all trainable layers if there is no LoRA)."""
        layers = decoder_layers(unwrap(policy))
        with_lora = [i for i, layer in enumerate(layers) if any("lora_" in n for n, _ in layer.named_parameters())]
        if with_lora:
            return with_lora
        return [i for i, layer in enumerate(layers) if any(p.requires_grad for p in layer.parameters())]

    @contextmanager
    def capture(self, policy: nn.Module, query_rows: torch.Tensor, key_cols: torch.Tensor,
                key_padding: torch.Tensor) -> Iterator[LayerProbes]:
        """Record a-bar per probed layer while the block runs; every hook is removed on exit."""
        layers = decoder_layers(unwrap(policy))
        record = LayerProbes()
        handles: list[Any] = []
        try:
            for idx in self.probed_layers(policy):
                handles.extend(_hook_llama_attention(layers[idx].self_attn, idx, record, query_rows, key_cols, key_padding))
            yield record
        finally:
            for h in handles:
                h.remove()

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        model = unwrap(policy)
        state = self._state(policy)
        grid = self.token_grid(policy, batch)
        mm = self._multimodal_inputs(model, batch)
        n_patches = int(mm.pop("n_patches"))
        if n_patches != grid.n_tokens:
            raise RuntimeError(f"the vision backbone produced {n_patches} patch tokens; the TokenGrid expects {grid.n_tokens}")
        rows = self.query_rows(batch, n_patches)
        lm = model.language_model
        if capture:
            with self.capture(policy, rows, grid.key_indices().to(rows.device), mm["attention_mask"]) as rec:
                out = lm(**mm, use_cache=False)
            layer_att = rec.stacked()
            attention = layer_att.mean(dim=0)
            check_capture_has_grad(attention, "openvla")
            check_attention(attention, grid, rows.shape[0])
        else:
            out = lm(**mm, use_cache=False)
            layer_att = attention = None
        info = self._action_metrics(out.logits, rows, batch, state)
        info["action_loss"] = float(out.loss.detach())
        return AdapterOutput(out.loss, attention, grid, layer_att, info)

    @staticmethod
    def _action_metrics(logits: torch.Tensor, rows: torch.Tensor, batch: Mapping[str, Any], state: dict[str, Any]) -> dict[str, float]:
        """OpenVLA's logged metrics: action-token accuracy and L1 of the decoded continuous actions."""
        with torch.no_grad():
            idx = rows.unsqueeze(-1).expand(-1, -1, logits.shape[-1])
            pred = logits.gather(1, idx).argmax(-1)
            gt = batch["input_ids"].gather(1, batch["action_positions"])
            act_tok: ActionTokenizer = state["actions"]
            settings: OpenVLASettings = state["settings"]
            acc = (pred == gt).float().mean()
            norm_target = act_tok.decode(gt)
            l1 = (act_tok.decode(pred) - norm_target).abs().mean()
        return {"action_accuracy": float(acc), "action_l1": float(l1), "chunk_size": float(settings.chunk_size)}

    # -- saving ---------------------------------------------------------------------------------
    def save_policy(self, policy: nn.Module, path: str) -> None:
        """PEFT's native LoRA files (``adapter_model.safetensors`` + ``adapter_config.json``) plus
        ``afp_openvla.json`` (cameras, action bounds for un-normalising, base checkpoint). A base that was
        built here rather than loaded (the tiny model) is saved alongside, under ``base/``."""
        state = self._state(policy)
        settings: OpenVLASettings = state["settings"]
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        policy.save_pretrained(str(out))
        record = OpenVLASettings(**asdict(settings))
        if settings.base_path is None:
            model = unwrap(policy)
            save_base = getattr(sys.modules.get(type(model).__module__), "save_tiny_openvla", None)
            if save_base is None:
                from afp_adapters.openvla.tiny import save_tiny_openvla as save_base
            save_base(base_model_copy(policy), state["tokenizer"], out / "base")
            record.base_path = "base"
        meta = {"format": 1, "adapter": self.name, "prompt_template": PROMPT_TEMPLATE,
                "n_action_bins": state["actions"].n_bins, "settings": asdict(record)}
        (out / META_FILE).write_text(json.dumps(meta, indent=2))

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "attention": "probe over q/k from each LoRA-carrying Llama layer's q_proj/k_proj (forward hooks)",
            "query_rows": "positions whose next-token prediction is an action token",
            "trainable": "LoRA (PEFT all-linear, r=32, alpha=16)",
            "tokens_per_camera": 256,
        }
        if policy is not None:
            d["token_grid"] = self.token_grid(policy).to_dict()
            d["probed_layers"] = self.probed_layers(policy)
            d["n_trainable"] = sum(p.numel() for _, p in self.trainable_parameters(policy))
        return d


def base_model_copy(policy: nn.Module) -> nn.Module:
    """A plain copy of the (frozen) base model under a PEFT wrapper, LoRA layers removed.

    PEFT keeps each wrapped layer's original weights under ``base_layer``; mapping those names back and
    dropping ``lora_*`` entries gives exactly the base model's state dict.
    """
    model = unwrap(policy)
    state = {}
    for k, v in model.state_dict().items():
        if "lora_" in k:
            continue
        state[k.replace(".base_layer.", ".")] = v
    fresh = type(model)(model.config)
    fresh.load_state_dict(state, strict=True)
    return fresh


def _apply_rotary(attn: nn.Module, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``x`` [B, H, L, d] as the host Llama does: ``x * cos + rotate_half(x) * sin``.

    The host module's own ``rotate_half`` is used (one tensor at a time; its ``apply_rotary_pos_emb``
    would rotate a q/k pair, and the probe's q rows and keys sit at different positions).
    """
    module = sys.modules.get(type(attn).__module__)
    rotate_half = getattr(module, "rotate_half", None)
    c, s = cos.unsqueeze(1), sin.unsqueeze(1)
    if rotate_half is not None:
        return x * c + rotate_half(x) * s
    fn = getattr(module, "apply_rotary_pos_emb", None)
    if fn is not None:
        return fn(x, x, cos, sin)[0]
    half = x.shape[-1] // 2
    return x * c + torch.cat([-x[..., half:], x[..., :half]], dim=-1) * s


def _hook_llama_attention(attn: nn.Module, layer_idx: int, record: LayerProbes, rows: torch.Tensor,
                          cols: torch.Tensor, key_padding: torch.Tensor) -> list[Any]:
    """Forward hooks on one Llama attention: keep q (selected rows) and k, probe when the module finishes."""
    for name in ("q_proj", "k_proj"):
        if not hasattr(attn, name):
            raise TypeError(f"{type(attn).__name__} has no {name}; cannot read q/k for the attention probe")
    head_dim = int(getattr(attn, "head_dim"))
    cache: dict[str, Any] = {}

    def on_q(_m: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        idx = rows.unsqueeze(-1).expand(-1, -1, out.shape[-1])
        with outside_checkpoint():
            cache["q"] = out.gather(1, idx)  # [B, R, H * d]

    def on_k(_m: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        cache["k"] = out  # [B, L, Hk * d]

    def on_attn_pre(m: nn.Module, args: tuple, kwargs: dict) -> None:
        pe = kwargs.get("position_embeddings")
        if pe is None and len(args) > 1 and isinstance(args[1], tuple):
            pe = args[1]
        if pe is None and hasattr(m, "rotary_emb"):  # transformers 4.x: rotary embedding inside the module
            hidden = kwargs.get("hidden_states", args[0] if args else None)
            pos = kwargs.get("position_ids")
            if pos is None:
                pos = torch.arange(hidden.shape[1], device=hidden.device).unsqueeze(0)
            pe = m.rotary_emb(hidden, pos)
        if pe is None:
            raise RuntimeError(f"cannot find the rotary embedding of {type(m).__name__} (layer {layer_idx})")
        cache["pe"] = pe

    def on_attn(_m: nn.Module, _args: tuple, _kwargs: dict, _out: Any) -> None:
        with outside_checkpoint():
            _probe()

    def _probe() -> None:
        q, k, (cos, sin) = cache.pop("q"), cache.pop("k"), cache.pop("pe")
        b, r = q.shape[:2]
        q = q.view(b, r, -1, head_dim).transpose(1, 2)
        k = k.view(b, k.shape[1], -1, head_dim).transpose(1, 2)
        if cos.shape[0] == 1 and b > 1:
            cos, sin = cos.expand(b, -1, -1), sin.expand(b, -1, -1)
        gidx = rows.unsqueeze(-1).expand(-1, -1, cos.shape[-1])
        q = _apply_rotary(attn, q, cos.gather(1, gidx), sin.gather(1, gidx))
        k = _apply_rotary(attn, k, cos, sin)
        mask = causal_row_mask(rows, k.shape[2], key_padding)
        res = probe_attention(q, k, rows, cols, mask=mask, scale=getattr(attn, "scaling", None),
                              rows_already_selected=True)
        record.add(res.attention, layer_idx)

    return [
        attn.q_proj.register_forward_hook(on_q),
        attn.k_proj.register_forward_hook(on_k),
        attn.register_forward_pre_hook(on_attn_pre, with_kwargs=True),
        attn.register_forward_hook(on_attn, with_kwargs=True),
    ]
