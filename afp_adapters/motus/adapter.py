"""The ``motus`` adapter: Motus (thu-ml/Motus), a Mixture-of-Transformers over Wan2.2 video latents.

Motus trains three experts that meet in one joint attention per layer over
``[video tokens | action tokens | understanding tokens]``: the Wan2.2 video DiT, an action expert over
``[state, action chunk, registers]`` and an understanding expert over a frozen Qwen3-VL's features.
a-bar is read at each layer's video ``self_attn`` by hooks (:mod:`afp_adapters.motus.capture`): the
action rows' softmax over all keys, recomputed with the probe, keeping the first latent frame's columns.
Query rows are the action tokens of the segment (``policy.query_rows="actions"``, default) or the whole
segment with state and registers (``"segment"``).

Image tokens: frame 0 of the latents is a ``H/32 x W/32`` grid (Wan2.2 VAE 16x, then 2 x 2 patches).
Cameras are packed into one image as Motus's datasets do (:mod:`afp_adapters.motus.processor`): at
384 x 320 a 12 x 10 grid with the head camera in rows 0-7 and two wrist cameras in rows 8-11 (cols 0-4 and
5-9), each a sub-rectangle (``ViewGrid.row_stride`` = 10) with its own :class:`~afp.kit.ImageFit`.

Three ways to get a policy, never silently a toy:

- ``--set policy.motus_root=CLONE [--set policy.motus_config=FILE]``: real Motus built from its config
  (its Wan2.2 / Qwen3-VL backbones at the config's paths); ``--pretrained DIR`` with the same options loads a
  Motus checkpoint folder (:mod:`afp_adapters.motus.checkpoint`). Language embeddings (T5) and VLM inputs
  (Qwen3-VL processor) are computed from the dataset's task strings with the encoders the config names.
- ``--set policy.tiny=true``: afp's offline tiny Motus (:mod:`afp_adapters.motus.tiny`), for tests and demos.
- neither: a one-line error saying what to pass.

Trainable: the video, action and understanding experts (the VLM and VAE frozen), as Motus fine-tunes;
its recipe is AdamW 5e-5, weight decay 0.01, gradient clip 0.5 (the trainer owns the optimiser).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ContextManager, Mapping

import torch
from torch import nn

from afp.kit import (
    AdapterBase,
    AdapterInfo,
    AttentionRecord,
    ImageFit,
    PolicyStates,
    TokenGrid,
    UserError,
    ViewGrid,
    recording,
    require_package,
    unwrap_policy,
)
from afp_adapters.motus import checkpoint as ckpt
from afp_adapters.motus.capture import joint_attention
from afp_adapters.motus.processor import (
    CELL_PX,
    CameraSlot,
    MotusSettings,
    grid_shape,
    normalize,
    pack_frames,
    pack_layout,
    settings_for,
    task_strings,
)

FROZEN_PREFIXES = ("vlm_model.", "video_model.vae.")
STEP_INPUTS = ("first_frame", "video_frames", "state", "actions", "language_embeddings", "vlm_inputs")


class MotusSetupError(UserError, ValueError):
    """How to get a Motus policy was not said (no clone, no checkpoint, no ``policy.tiny``)."""


NO_POLICY = ("Motus needs a policy: pass --set policy.motus_root=/path/to/Motus (a clone of thu-ml/Motus; with "
             "--set policy.motus_config=FILE for its config, or --pretrained DIR for a Motus checkpoint folder), "
             "or --set policy.tiny=true for afp's offline tiny Motus")


@dataclass
class MotusState:
    """What the adapter keeps per policy (in :class:`afp.kit.PolicyStates`, never on the policy)."""

    settings: MotusSettings
    tiny: bool
    tokenizer: Any = None  # tiny: the instruction tokenizer
    text: ckpt.MotusText | None = None  # real: T5 + VLM processor
    fields: dict[str, Any] = field(default_factory=dict)  # real: the MotusConfig fields it was built with
    options: dict[str, Any] = field(default_factory=dict)  # real: adapter options to save (motus_root, text)


class MotusAdapter(AdapterBase):
    """PolicyAdapter for Motus. Options: ``tiny``, ``motus_root``, ``motus_config``, ``cameras``, ``head_rows``,
    ``query_rows``, ``normalization``, T5 paths (``t5_checkpoint``, ``t5_tokenizer``, ``text_len``), and
    MotusConfig fields (real) or TinyMotusConfig fields (tiny)."""

    name = "motus"

    def __init__(self) -> None:
        self.states: PolicyStates[MotusState] = PolicyStates("Motus settings")

    # -- construction ---------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        opts = dict(overrides or {})
        tiny = bool(opts.pop("tiny", False))
        real = opts.get("motus_root") is not None or opts.get("motus_config") is not None
        if tiny and real:
            raise MotusSetupError("policy.tiny=true and policy.motus_root/motus_config exclude each other: choose one")
        if not tiny and not real:
            raise MotusSetupError(NO_POLICY)
        settings, dims = settings_for(dataset_meta, opts)
        if tiny:
            return self._build_tiny(settings, dims, opts)
        policy, fields, _ = ckpt.build_real(opts, dims)
        self._attach_real(policy, settings, fields, opts)
        return policy

    def _build_tiny(self, settings: MotusSettings, dims: tuple[int, int], opts: Mapping[str, Any]) -> nn.Module:
        require_package("transformers", "motus")
        from afp_adapters.motus.tiny import TinyMotus, TinyMotusConfig

        fields = {k: v for k, v in opts.items() if k in TinyMotusConfig.__dataclass_fields__}
        unknown = set(opts) - set(fields) - {"cameras", "head_rows", "query_rows", "normalization"}
        if unknown:
            raise ValueError(f"unknown tiny Motus policy options {sorted(unknown)} "
                             f"(TinyMotusConfig fields: {sorted(TinyMotusConfig.__dataclass_fields__)})")
        policy = TinyMotus(TinyMotusConfig(action_state_dim=dims[0], action_dim=dims[1], **fields))
        self._attach_tiny(policy, settings)
        return policy

    def _attach_tiny(self, policy: nn.Module, settings: MotusSettings) -> None:
        from afp.kit.tiny_text import make_tiny_tokenizer

        self.states.set(policy, MotusState(settings, tiny=True, tokenizer=make_tiny_tokenizer()))
        self._layout(policy)  # validate the packing now

    def _attach_real(self, policy: nn.Module, settings: MotusSettings, fields: Mapping[str, Any],
                     opts: Mapping[str, Any]) -> None:
        if getattr(policy.config, "extended_chunkwise_enabled", False):
            raise ValueError("Motus's extended_chunkwise training is not supported by the afp adapter "
                             "(set extended_chunkwise_enabled=false)")
        keep = {k: opts[k] for k in ("motus_root", "t5_checkpoint", "t5_tokenizer", "text_len", "text_dtype")
                if opts.get(k) is not None}
        if keep.get("motus_root"):
            keep["motus_root"] = str(Path(keep["motus_root"]).expanduser().resolve())
        self.states.set(policy, MotusState(settings, tiny=False, text=ckpt.MotusText(fields, keep),
                                           fields=dict(fields), options=keep))
        self._layout(policy)

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """A folder written by :meth:`save_policy` (tiny or real), or a Motus checkpoint with a Motus clone."""
        p = Path(path)
        if (p / ckpt.TINY_MARKER).is_file():
            return self._load_tiny(p)
        if not (p / ckpt.WEIGHTS_FILE).is_file():
            raise MotusSetupError(f"{p} is neither a Motus checkpoint ({ckpt.WEIGHTS_FILE}) nor a folder saved by "
                                  "afp's motus adapter")
        saved = json.loads((p / ckpt.AFP_FILE).read_text()) if (p / ckpt.AFP_FILE).is_file() else {}
        opts = {**saved.get("options", {}), **{k: v for k, v in kwargs.items() if k != "tiny"}}
        if saved.get("settings"):
            settings = MotusSettings(**saved["settings"])
            dims = (len(settings.state_mean), len(settings.action_mean))
        elif dataset_meta is not None:
            settings, dims = settings_for(dataset_meta, opts)
        else:
            raise ValueError(f"{p} is a Motus checkpoint without afp settings: pass the dataset's metadata")
        policy, fields = ckpt.load_real(p, opts, dims)
        self._attach_real(policy, settings, fields, opts)
        return policy

    def _load_tiny(self, p: Path) -> nn.Module:
        from safetensors.torch import load_file

        from afp_adapters.motus.tiny import TinyMotus, TinyMotusConfig

        meta = json.loads((p / ckpt.TINY_MARKER).read_text())
        policy = TinyMotus(TinyMotusConfig(**meta["config"]))
        state = load_file(str(p / "model.safetensors"))
        if (p / "frozen.safetensors").is_file():
            state.update(load_file(str(p / "frozen.safetensors")))
        missing, unexpected = policy.load_state_dict(state, strict=False)
        if unexpected or missing:
            raise ValueError(f"{p} does not match the tiny Motus: missing {missing}, unexpected {unexpected}")
        self._attach_tiny(policy, MotusSettings(**meta["settings"]))
        return policy

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """Tiny: ``model.safetensors`` + ``frozen.safetensors`` + ``afp_motus_tiny.json``. Real: Motus's own
        ``mp_rank_00_model_states.pt`` plus ``motus_config.json`` and ``afp_motus.json``, which its load reads."""
        policy = unwrap_policy(policy)
        state = self.states.get(policy)
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        if not state.tiny:
            ckpt.save_real(policy, out, state.fields, {"settings": asdict(state.settings), "options": state.options})
            return
        from safetensors.torch import save_file

        sd = policy.state_dict()
        save_file({k: v.detach().cpu().contiguous() for k, v in sd.items() if not k.startswith(FROZEN_PREFIXES)},
                  str(out / "model.safetensors"))
        save_file({k: v.detach().cpu().contiguous() for k, v in sd.items() if k.startswith(FROZEN_PREFIXES)},
                  str(out / "frozen.safetensors"))
        (out / ckpt.TINY_MARKER).write_text(json.dumps(
            {"config": policy.config.to_dict(), "settings": asdict(state.settings)}, indent=2))

    # -- structure ------------------------------------------------------------------------------
    def camera_keys(self, policy: nn.Module) -> list[str]:
        return list(self.states.get(policy).settings.camera_keys)

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        """Motus's sampling: actions at frames t+g..t+chunk*g, video at t and every ``ratio``-th action's frame."""
        cfg = policy.config
        fps = float(getattr(dataset_meta, "fps", 0) or 0)
        if fps <= 0:
            raise ValueError("the dataset metadata has no fps; Motus needs future frames and an action chunk")
        g = int(getattr(cfg, "global_downsample_rate", 1) or 1)
        ratio = int(cfg.video_action_freq_ratio)
        frames = [0.0] + [(i + 1) * ratio * g / fps for i in range(int(cfg.num_video_frames))]
        delta = {cam: frames for cam in self.camera_keys(policy)}
        delta["action"] = [(i + 1) * g / fps for i in range(int(cfg.action_chunk_size))]
        return delta

    def _layout(self, policy: nn.Module) -> tuple[int, int, list[CameraSlot]]:
        rows, cols = grid_shape(int(policy.config.video_height), int(policy.config.video_width))
        settings = self.states.get(policy).settings
        return rows, cols, pack_layout(settings.camera_keys, rows, cols, settings.head_rows)

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any] | None = None) -> TokenGrid:
        rows, cols, slots = self._layout(policy)
        views = [ViewGrid(s.camera, s.top * cols + s.left, s.rows, s.cols,
                          ImageFit(s.rows * CELL_PX, s.cols * CELL_PX, resize="keep_aspect", pad="centre"),
                          row_stride=cols) for s in slots]
        return TokenGrid(tuple(views))

    def segment_rows(self, policy: nn.Module) -> torch.Tensor:
        """Rows of the query tokens *within* the action segment ``[state?, actions, registers]``."""
        cfg = policy.config
        chunk = int(cfg.action_chunk_size)
        expert_cfg = getattr(policy.action_expert, "config", None)
        registers = int(getattr(expert_cfg, "num_registers", getattr(cfg, "num_registers", 0)) or 0)
        state = 0 if getattr(cfg, "training_mode", "finetune") == "pretrain" else 1
        if self.states.get(policy).settings.query_rows == "segment":
            return torch.arange(state + chunk + registers)
        return torch.arange(state, state + chunk)

    def _blocks(self, policy: nn.Module) -> list[nn.Module]:
        try:
            return list(policy.video_model.wan_model.blocks)
        except AttributeError as e:
            raise TypeError(f"{type(policy).__name__} is not a Motus model (expected video_model.wan_model.blocks)") from e

    def trained_layers(self, policy: nn.Module) -> list[int]:
        """Layers whose video, action or understanding block trains (all of them when Motus fine-tunes)."""
        out = []
        for i, wb in enumerate(self._blocks(policy)):
            blocks = [wb, policy.action_expert.blocks[i], policy.und_expert.blocks[i]]
            if any(p.requires_grad for b in blocks for p in b.parameters()):
                out.append(i)
        return out

    # -- preprocessing --------------------------------------------------------------------------
    def pack_frames(self, policy: nn.Module, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Cameras ``[B, T, 3, h, w]`` -> packed frames ``[B, T, 3, H, W]`` (black where no camera is)."""
        rows, cols, slots = self._layout(policy)
        return pack_frames(slots, cols, rows, images)

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        state = self.states.get(policy)
        settings = state.settings
        cfg = policy.config
        device = next(policy.parameters()).device
        need = [*settings.camera_keys, "observation.state", "action", "task"]
        for key in need:
            if key not in batch:
                raise KeyError(f"batch has no {key!r}; Motus needs {need}")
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
        out: dict[str, Any] = {
            "first_frame": packed[:, 0], "video_frames": packed[:, 1:],
            "state": normalize(st, settings, "state"), "actions": normalize(act, settings, "action"),
        }
        if "language_embeddings" in batch and "vlm_inputs" in batch:  # pre-encoded, as Motus's own datasets
            out["language_embeddings"], out["vlm_inputs"] = batch["language_embeddings"], batch["vlm_inputs"]
            return out
        tasks = task_strings(batch)
        if state.text is not None:  # real Motus: its own T5 and Qwen3-VL processor
            out["language_embeddings"] = state.text.language_embeddings(tasks, device)
            out["vlm_inputs"] = state.text.vlm_inputs(tasks, packed[:, 0])
            return out
        enc = state.tokenizer([t.lower() for t in tasks], padding="longest", truncation=True,
                              max_length=settings.max_text_len, return_tensors="pt")
        ids, mask = enc.input_ids.to(device), enc.attention_mask.to(device)
        out["language_embeddings"] = policy.encode_language(ids)
        out["vlm_inputs"] = {"input_ids": ids, "attention_mask": mask}
        return out

    # -- capture and loss -----------------------------------------------------------------------
    def attention_capture(self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
                          ) -> ContextManager[AttentionRecord]:
        """Hooks on every trained layer's video ``self_attn`` (see :mod:`afp_adapters.motus.capture`)."""
        policy = unwrap_policy(policy)
        blocks = self._blocks(policy)
        attns = [(i, blocks[i].self_attn) for i in self.trained_layers(policy)]
        return recording(self.token_grid(policy), reference, joint_attention(attns, self.segment_rows(policy)))

    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """Motus's own ``training_step`` (video + action flow matching); it names the sum ``total_loss``."""
        out = unwrap_policy(policy).training_step(**{k: batch[k] for k in STEP_INPUTS})
        if not isinstance(out, Mapping):
            return out, {}
        loss = out["loss"] if "loss" in out else out["total_loss"]
        return loss, {k: v for k, v in out.items() if k not in ("loss", "total_loss")}

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        if policy is not None:
            policy = unwrap_policy(policy)
            grid = self.token_grid(policy)
            state = self.states.get(policy)
            info = {
                "tiny": state.tiny,
                "trained_layers": self.trained_layers(policy),
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": {v.camera: f"{v.rows}x{v.cols}" for v in grid.views},
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
                "extra": {"token_grid": grid.to_dict(), "query_rows": state.settings.query_rows,
                          "normalization": state.settings.normalization},
            }
        return AdapterInfo(
            name=self.name,
            policy_class="models.motus.Motus (thu-ml/Motus)",
            attention="video_model.wan_model.blocks[i].self_attn, the joint [video | action | und] attention "
                      "(flash attention in Motus): probe from the q/k kept by hooks, full-key softmax",
            query_rows="the action-chunk tokens of the action segment [state, actions, registers] "
                       "(policy.query_rows=segment: the whole segment)",
            layers="every layer whose video, action or understanding block trains (mean over layers, heads, rows)",
            image_fit="cameras packed into one video_height x video_width frame (head on top 2/3, wrists below), "
                      "each resized keeping aspect with centred padding into its slot; tokens of the first latent "
                      "frame, 32 px per token",
            checkpoint_format="motus",
            loader="afp_adapters.motus.adapter:load_saved",
            loader_needs_afp=True,
            **info,
        )


def load_saved(path: str) -> nn.Module:
    """Load a folder written by :meth:`MotusAdapter.save_policy` (the ``AdapterInfo.loader``)."""
    return MotusAdapter().load_policy(path)
