"""The ``motus`` adapter: Motus (thu-ml/Motus), a Mixture-of-Transformers over Wan2.2 video latents.

Motus trains three experts that meet in one joint attention per layer over
``[video tokens | action tokens | understanding tokens]``: the Wan2.2 video DiT, an action expert over
``[state, action chunk, registers]`` and an understanding expert over a frozen VLM's features. Each layer
calls its video block's ``self_attn(x, seq_lens, grid_sizes, freqs, action_q=..., action_k=..., und_q=...,
und_k=..., attn_mask=...)``, which RMS-norms and rotates (3-D RoPE) the video q/k, concatenates the three
modalities and runs flash attention, which returns no weights.

How a-bar is read: during :meth:`MotusAdapter.capture` each layer's ``self_attn`` carries three forward
hooks — a pre-hook keeping the action/understanding q/k and the RoPE inputs, a hook on ``self_attn.norm_k``
keeping the video keys, and a post-hook that rotates those keys with the host module's own ``rope_apply``
and calls :func:`afp.kit.probe.probe_attention` for the action rows over all keys (the full
softmax normaliser), keeping the first latent frame's columns. Hooks are removed on exit; nothing is
patched. Query rows are the action tokens of the segment (``query_rows="actions"``, default) or the whole
segment with state and registers (``"segment"``).

Image tokens: the Wan2.2 VAE compresses 16x in space (4x in time, frame 0 alone), then 2 x 2 patches:
frame 0 is a ``H/32 x W/32`` grid. Motus packs several cameras into one image: at 384 x 320 a 12 x 10
grid with the head camera in rows 0-7 and two wrist cameras in rows 8-11 (cols 0-4 and 5-9). Each camera
is resized with centred padding into its slot, so each is a sub-rectangle of the grid
(``ViewGrid.row_stride`` = 10) with its own :class:`~afp.protocol.ImageFit`.

Trainable: the video, action and understanding experts (the VLM and VAE frozen), as Motus fine-tunes;
its recipe is AdamW 5e-5, weight decay 0.01, gradient clip 0.5 (the trainer owns the optimiser).

Motus is not a package: with a clone of thu-ml/Motus on ``sys.path`` (or ``policy.motus_root``) the
adapter hooks its modules by the same attribute names; Motus itself needs CUDA and flash-attn. Tests and
demos use :mod:`afp_adapters.motus.tiny` (``build_policy``).
"""

from __future__ import annotations

import importlib
import json
import math
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from afp.kit.probe import LayerProbes, check_capture_has_grad, outside_checkpoint, probe_attention
from afp.extras import require_package
from afp.protocol import AdapterOutput, ImageFit, TokenGrid, ViewGrid, check_attention

CELL_PX = 32  # Wan2.2 VAE 16x, then 2 x 2 patches
TINY_MARKER = "afp_motus_tiny.json"
IMAGE_PREFIX = "observation.images."


# --------------------------------------------------------------------------------------------------
# Camera packing
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraSlot:
    """One camera's rectangle in token cells of the packed first-frame grid."""

    camera: str
    top: int
    left: int
    rows: int
    cols: int


def pack_layout(cameras: Sequence[str], grid_rows: int, grid_cols: int, head_rows: int | None = None) -> list[CameraSlot]:
    """Motus's packing: camera 0 (head) over the top ``head_rows`` rows, up to two more (wrists) side by
    side in the rows below (left half, right half). A missing wrist leaves its half black."""
    if not 1 <= len(cameras) <= 3:
        raise ValueError(f"Motus packs one head camera and up to two wrist cameras; got {len(cameras)}: {list(cameras)}")
    head_rows = grid_rows * 2 // 3 if head_rows is None else head_rows
    if len(cameras) == 1:
        return [CameraSlot(cameras[0], 0, 0, grid_rows, grid_cols)]
    if not 0 < head_rows < grid_rows:
        raise ValueError(f"head_rows must be between 1 and {grid_rows - 1}, got {head_rows}")
    half = grid_cols // 2
    slots = [CameraSlot(cameras[0], 0, 0, head_rows, grid_cols),
             CameraSlot(cameras[1], head_rows, 0, grid_rows - head_rows, half)]
    if len(cameras) == 3:
        slots.append(CameraSlot(cameras[2], head_rows, half, grid_rows - head_rows, grid_cols - half))
    return slots


def fit_into(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Resize ``[N, 3, h, w]`` keeping aspect, pad black, centred (Motus's ``resize_with_padding``)."""
    h, w = image.shape[-2:]
    fit = ImageFit(height, width, resize="keep_aspect", pad="centre")
    out_h, out_w, top, left, ch, cw = fit.fitted_box(h, w)
    resized = F.interpolate(image, size=(ch, cw), mode="bilinear", align_corners=False, antialias=True)
    canvas = image.new_zeros(image.shape[0], image.shape[1], out_h, out_w)
    canvas[..., top : top + ch, left : left + cw] = resized
    return canvas


# --------------------------------------------------------------------------------------------------
# Settings kept with a policy
# --------------------------------------------------------------------------------------------------
@dataclass
class MotusSettings:
    camera_keys: list[str]
    head_rows: int | None = None
    query_rows: str = "actions"
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    action_mean: list[float] = field(default_factory=list)
    action_std: list[float] = field(default_factory=list)
    max_text_len: int = 64


def _stat(stats: Mapping[str, Any] | None, key: str, name: str, dim: int, default: float) -> list[float]:
    st = (stats or {}).get(key) or {}
    if name not in st:
        return [default] * dim
    vals = [float(x) for x in torch.as_tensor(st[name]).reshape(-1).tolist()]
    if len(vals) != dim:
        raise ValueError(f"statistics of {key!r} have {len(vals)} dims, the feature has {dim}")
    return vals


def _import_motus(root: str | None) -> Any:
    """Import Motus's ``models.motus`` from a clone (``root``) or the path; a clear error otherwise."""
    if root is not None:
        root = str(Path(root).resolve())
        if root not in sys.path:
            sys.path.insert(0, root)
    try:
        return importlib.import_module("models.motus")
    except ImportError as e:
        raise ImportError(
            "Motus is not installed: clone https://github.com/thu-ml/Motus, install its requirements and pass "
            "its folder as policy.motus_root (or put it on PYTHONPATH)"
        ) from e


class MotusAdapter:
    """PolicyAdapter for Motus. Overrides: ``cameras``, ``head_rows``, ``query_rows`` ("actions" or
    "segment"), ``motus_root``/``motus_config`` for a real Motus, and TinyMotusConfig fields for the tiny build."""

    name = "motus"
    state_attr = "_afp_motus"

    # -- construction ---------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        require_package("transformers", "motus")
        from afp_adapters.motus.tiny import TinyMotus, TinyMotusConfig

        overrides = dict(overrides or {})
        overrides.pop("tiny", None)
        settings, dims = self._settings(dataset_meta, overrides)
        fields = {k: v for k, v in overrides.items() if k in TinyMotusConfig.__dataclass_fields__}
        unknown = set(overrides) - set(fields) - {"cameras", "head_rows", "query_rows"}
        if unknown:
            raise ValueError(f"unknown Motus policy options {sorted(unknown)}")
        cfg = TinyMotusConfig(action_state_dim=dims[0], action_dim=dims[1], **fields)
        policy = TinyMotus(cfg)
        self._attach(policy, settings, tiny=True)
        self._layout(policy)  # validate the packing now
        return policy

    def _settings(self, dataset_meta: Any, overrides: Mapping[str, Any]) -> tuple[MotusSettings, tuple[int, int]]:
        feats = dict(getattr(dataset_meta, "features", {}) or {})
        cams = list(overrides.get("cameras") or [k for k in feats if k.startswith(IMAGE_PREFIX)])
        missing = [c for c in cams if c not in feats]
        if missing:
            raise ValueError(f"cameras {missing} are not dataset features")
        for key in ("observation.state", "action"):
            if key not in feats:
                raise ValueError(f"the dataset has no {key!r} feature; Motus needs state and action")
        sd = int(math.prod(feats["observation.state"]["shape"]))
        ad = int(math.prod(feats["action"]["shape"]))
        stats = getattr(dataset_meta, "stats", None)
        settings = MotusSettings(
            camera_keys=cams, head_rows=overrides.get("head_rows"), query_rows=str(overrides.get("query_rows", "actions")),
            state_mean=_stat(stats, "observation.state", "mean", sd, 0.0),
            state_std=_stat(stats, "observation.state", "std", sd, 1.0),
            action_mean=_stat(stats, "action", "mean", ad, 0.0), action_std=_stat(stats, "action", "std", ad, 1.0),
        )
        if settings.query_rows not in ("actions", "segment"):
            raise ValueError(f"query_rows must be 'actions' or 'segment', got {settings.query_rows!r}")
        return settings, (sd, ad)

    def _attach(self, policy: nn.Module, settings: MotusSettings, *, tiny: bool) -> None:
        tokenizer = None
        if tiny:
            from afp_adapters.openvla.tiny import make_tiny_tokenizer

            tokenizer = make_tiny_tokenizer()
        object.__setattr__(policy, self.state_attr, {"settings": settings, "tokenizer": tokenizer, "tiny": tiny})

    def _state(self, policy: nn.Module) -> dict[str, Any]:
        state = getattr(policy, self.state_attr, None)
        if state is None:
            raise RuntimeError("this policy was not built or loaded by the motus adapter")
        return state

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """A folder written by :meth:`save_policy` (tiny), or a Motus checkpoint with a Motus clone."""
        p = Path(path)
        if (p / TINY_MARKER).is_file():
            from safetensors.torch import load_file

            from afp_adapters.motus.tiny import TinyMotus, TinyMotusConfig

            meta = json.loads((p / TINY_MARKER).read_text())
            policy = TinyMotus(TinyMotusConfig(**meta["config"]))
            missing, unexpected = policy.load_state_dict(load_file(str(p / "model.safetensors")), strict=False)
            frozen = ("vlm_model.", "video_model.vae.")
            if unexpected or any(not k.startswith(frozen) for k in missing):
                raise ValueError(f"{p} does not match the tiny Motus: missing {missing}, unexpected {unexpected}")
            self._attach(policy, MotusSettings(**meta["settings"]), tiny=True)
            return policy
        module = _import_motus(kwargs.get("motus_root"))
        cfg_file = Path(kwargs.get("motus_config") or p / "motus_config.json")
        if not cfg_file.is_file():
            raise FileNotFoundError(f"no Motus config at {cfg_file}: pass policy.motus_config (JSON of MotusConfig fields)")
        policy = module.Motus(module.MotusConfig(**json.loads(cfg_file.read_text())))
        policy.load_checkpoint(str(p))
        if dataset_meta is None:
            raise ValueError("fine-tuning a Motus checkpoint needs the dataset's metadata")
        settings, _ = self._settings(dataset_meta, kwargs)
        self._attach(policy, settings, tiny=False)
        return policy

    # -- protocol -------------------------------------------------------------------------------
    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in policy.named_parameters() if p.requires_grad]

    def camera_keys(self, policy: nn.Module) -> list[str]:
        return list(self._state(policy)["settings"].camera_keys)

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        cfg = policy.config
        fps = float(getattr(dataset_meta, "fps", 0) or 0)
        if fps <= 0:
            raise ValueError("the dataset metadata has no fps; Motus needs future frames and an action chunk")
        ratio = int(cfg.video_action_freq_ratio)
        frames = [i * ratio / fps for i in range(int(cfg.num_video_frames) + 1)]
        delta = {cam: frames for cam in self.camera_keys(policy)}
        delta["action"] = [i / fps for i in range(int(cfg.action_chunk_size))]
        return delta

    def _layout(self, policy: nn.Module) -> tuple[int, int, list[CameraSlot]]:
        cfg = policy.config
        h, w = int(cfg.video_height), int(cfg.video_width)
        if h % CELL_PX or w % CELL_PX:
            raise ValueError(f"Motus video size {h}x{w} must be a multiple of {CELL_PX} pixels (VAE 16x, 2x2 patches)")
        rows, cols = h // CELL_PX, w // CELL_PX
        settings: MotusSettings = self._state(policy)["settings"]
        return rows, cols, pack_layout(self.camera_keys(policy), rows, cols, settings.head_rows)

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any] | None = None) -> TokenGrid:
        rows, cols, slots = self._layout(policy)
        views = [ViewGrid(s.camera, s.top * cols + s.left, s.rows, s.cols,
                          ImageFit(s.rows * CELL_PX, s.cols * CELL_PX, resize="keep_aspect", pad="centre"),
                          row_stride=cols) for s in slots]
        return TokenGrid(tuple(views))

    def _segment_rows(self, policy: nn.Module) -> torch.Tensor:
        """Rows of the query tokens *within* the action segment [state, actions, registers]."""
        chunk = int(policy.config.action_chunk_size)
        if self._state(policy)["settings"].query_rows == "segment":
            return torch.arange(1 + chunk + int(getattr(policy.config, "num_registers", 0)))
        return torch.arange(1, 1 + chunk)

    # -- preprocessing --------------------------------------------------------------------------
    def pack_frames(self, policy: nn.Module, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Cameras ``[B, T, 3, h, w]`` -> packed frames ``[B, T, 3, H, W]`` (black where no camera is)."""
        rows, cols, slots = self._layout(policy)
        first = images[slots[0].camera]
        b, t = first.shape[:2]
        canvas = first.new_zeros(b, t, 3, rows * CELL_PX, cols * CELL_PX)
        for s in slots:
            img = images[s.camera]
            if img.dim() != 5 or img.shape[2] != 3 or img.shape[:2] != (b, t):
                raise ValueError(f"{s.camera} must be [B={b}, T={t}, 3, H, W], got {tuple(img.shape)}")
            fitted = fit_into(img.reshape(b * t, *img.shape[2:]).float(), s.rows * CELL_PX, s.cols * CELL_PX)
            y, x = s.top * CELL_PX, s.left * CELL_PX
            canvas[:, :, :, y : y + fitted.shape[-2], x : x + fitted.shape[-1]] = fitted.view(b, t, *fitted.shape[1:])
        return canvas

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        state = self._state(policy)
        settings: MotusSettings = state["settings"]
        cfg = policy.config
        device = next(policy.parameters()).device
        for key in (*settings.camera_keys, "observation.state", "action", "task"):
            if key not in batch:
                raise KeyError(f"batch has no {key!r}; Motus needs {settings.camera_keys + ['observation.state', 'action', 'task']}")
        frames = int(cfg.num_video_frames) + 1
        images = {}
        for cam in settings.camera_keys:
            img = torch.as_tensor(batch[cam]).to(device)
            if img.dim() == 4:
                img = img.unsqueeze(1)
            if img.shape[1] != frames:
                raise ValueError(f"{cam} has {img.shape[1]} frames; Motus needs {frames} (current + "
                                 f"{cfg.num_video_frames} future): use the adapter's delta_timestamps")
            images[cam] = img
        packed = self.pack_frames(policy, images)
        st = torch.as_tensor(batch["observation.state"]).to(device).float()
        if st.dim() == 3:
            st = st[:, 0]
        act = torch.as_tensor(batch["action"]).to(device).float()
        if act.dim() == 2:
            act = act.unsqueeze(1)
        if act.shape[1] != cfg.action_chunk_size:
            raise ValueError(f"action chunk has {act.shape[1]} steps; Motus needs {cfg.action_chunk_size}")
        norm = lambda x, m, s: (x - torch.tensor(m, device=device)) / torch.tensor(s, device=device).clamp(min=1e-6)  # noqa: E731
        out: dict[str, Any] = {
            "first_frame": packed[:, 0], "video_frames": packed[:, 1:],
            "state": norm(st, settings.state_mean, settings.state_std),
            "actions": norm(act, settings.action_mean, settings.action_std),
        }
        if "language_embeddings" in batch and "vlm_inputs" in batch:  # real Motus: pre-encoded, as its datasets
            out["language_embeddings"], out["vlm_inputs"] = batch["language_embeddings"], batch["vlm_inputs"]
            return out
        tok = state["tokenizer"]
        if tok is None:
            raise KeyError("a real Motus needs pre-encoded 'language_embeddings' (T5) and 'vlm_inputs' in the batch")
        tasks = [batch["task"]] if isinstance(batch["task"], str) else list(batch["task"])
        enc = tok([t.lower() for t in tasks], padding="longest", truncation=True, max_length=settings.max_text_len,
                  return_tensors="pt")
        ids, mask = enc.input_ids.to(device), enc.attention_mask.to(device)
        out["language_embeddings"] = policy.encode_language(ids)
        out["vlm_inputs"] = {"input_ids": ids, "attention_mask": mask}
        return out

    # -- capture and forward --------------------------------------------------------------------
    def _blocks(self, policy: nn.Module) -> list[nn.Module]:
        try:
            return list(policy.video_model.wan_model.blocks)
        except AttributeError as e:
            raise TypeError(f"{type(policy).__name__} is not a Motus model (expected video_model.wan_model.blocks)") from e

    def probed_layers(self, policy: nn.Module) -> list[int]:
        """Layers whose video, action or understanding block trains (all of them when Motus fine-tunes)."""
        out = []
        for i, wb in enumerate(self._blocks(policy)):
            blocks = [wb, policy.action_expert.blocks[i], policy.und_expert.blocks[i]]
            if any(p.requires_grad for b in blocks for p in b.parameters()):
                out.append(i)
        return out

    @contextmanager
    def capture(self, policy: nn.Module) -> Iterator[LayerProbes]:
        grid = self.token_grid(policy)
        cols = grid.key_indices()
        seg_rows = self._segment_rows(policy)
        record = LayerProbes()
        handles: list[Any] = []
        blocks = self._blocks(policy)
        try:
            for idx in self.probed_layers(policy):
                handles.extend(_hook_joint_attention(blocks[idx].self_attn, idx, record, seg_rows, cols))
            yield record
        finally:
            for h in handles:
                h.remove()

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        grid = self.token_grid(policy)
        inputs = {k: batch[k] for k in ("first_frame", "video_frames", "state", "actions", "language_embeddings", "vlm_inputs")}
        if capture:
            with self.capture(policy) as rec:
                out = policy.training_step(**inputs)
            layer_att = rec.stacked()
            attention = layer_att.mean(dim=0)
            check_capture_has_grad(attention, "motus")
            check_attention(attention, grid)
        else:
            out = policy.training_step(**inputs)
            layer_att = attention = None
        loss = out["loss"] if isinstance(out, Mapping) else out
        info = {k: float(v) for k, v in out.items() if k != "loss" and torch.is_tensor(v) and v.numel() == 1} \
            if isinstance(out, Mapping) else {}
        return AdapterOutput(loss, attention, grid, layer_att, info)

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """Tiny: ``model.safetensors`` + ``afp_motus_tiny.json`` (config, cameras, normalisation). A real
        Motus is saved the way Motus saves (``mp_rank_00_model_states.pt`` with a ``module`` state dict)."""
        from dataclasses import asdict

        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        state = self._state(policy)
        if state["tiny"]:
            from safetensors.torch import save_file

            tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()
                       if not k.startswith(("vlm_model.", "video_model.vae."))}
            save_file(tensors, str(out / "model.safetensors"))
            frozen = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()
                      if k.startswith(("vlm_model.", "video_model.vae."))}
            save_file(frozen, str(out / "frozen.safetensors"))
            (out / TINY_MARKER).write_text(json.dumps(
                {"config": policy.config.to_dict(), "settings": asdict(state["settings"])}, indent=2))
            return
        out_file = out / "mp_rank_00_model_states.pt"
        torch.save({"module": policy.state_dict()}, out_file)
        (out / "afp_motus.json").write_text(json.dumps({"settings": asdict(state["settings"])}, indent=2))

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "attention": "probe from q/k read by hooks on video_model.wan_model.blocks[i].self_attn (flash attention untouched)",
            "query_rows": "action tokens of [state, actions, registers]",
            "image_tokens": "first latent frame; cameras packed as sub-rectangles (row_stride = grid width)",
        }
        if policy is not None:
            d["token_grid"] = self.token_grid(policy).to_dict()
            d["probed_layers"] = self.probed_layers(policy)
        return d


def _hook_joint_attention(attn: nn.Module, idx: int, record: LayerProbes, seg_rows: torch.Tensor,
                          cols: torch.Tensor) -> list[Any]:
    """Hooks on one Motus video ``self_attn``: probe the action rows of the joint attention."""
    rope = getattr(sys.modules.get(type(attn).__module__), "rope_apply", None)
    if rope is None:
        raise TypeError(f"cannot find rope_apply next to {type(attn).__name__}; the probe needs the video RoPE")
    names = ("x", "seq_lens", "grid_sizes", "freqs")
    cache: dict[str, Any] = {}

    def pre(_m: nn.Module, args: tuple, kwargs: dict) -> None:
        call = dict(zip(names, args))
        call.update(kwargs)
        cache.clear()
        cache.update(call)

    def on_norm_k(_m: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        cache["k_video"] = out

    def post(m: nn.Module, _args: tuple, _kwargs: dict, _out: Any) -> None:
        with outside_checkpoint():  # Motus checkpoints whole MoT layers (activation_checkpointing)
            _probe(m)

    def _probe(m: nn.Module) -> None:
        aq, ak = cache.get("action_q"), cache.get("action_k")
        if aq is None or "k_video" not in cache:  # a call without action tokens
            return  # a call without action tokens (e.g. video/understanding-only inference)
        b, s = cache["x"].shape[:2]
        n = int(m.num_heads)
        k_video = rope(cache["k_video"].view(b, s, n, -1), cache["grid_sizes"], cache["freqs"])
        keys = [k_video, ak]
        if cache.get("und_k") is not None:
            keys.append(cache["und_k"])
        k = torch.cat([t.to(k_video.dtype) for t in keys], dim=1).transpose(1, 2)  # [B, n, L, d]
        rows = seg_rows.to(aq.device)
        q = aq.transpose(1, 2)[:, :, rows]  # the action tokens' queries
        mask = cache.get("attn_mask")
        res = probe_attention(q, k, rows + s if mask is not None else None, cols.to(aq.device), mask=mask,
                              rows_already_selected=True)
        record.add(res.attention, idx)
        cache.clear()

    return [attn.register_forward_pre_hook(pre, with_kwargs=True),
            attn.norm_k.register_forward_hook(on_norm_k),
            attn.register_forward_hook(post, with_kwargs=True)]
