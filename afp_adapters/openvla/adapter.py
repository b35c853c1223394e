"""The ``openvla`` adapter: OpenVLA (Prismatic: DINOv2 + SigLIP, projector, Llama-2), fine-tuned with LoRA.

Checkpoints in the ``openvla/openvla-7b`` layout load with afp's own model code
(:mod:`~afp_adapters.openvla.modeling`, :mod:`~afp_adapters.openvla.checkpoint`): timm 1.x towers,
transformers' ``LlamaForCausalLM``, no remote code. ``policy.remote_code=true`` runs the checkpoint's own
classes instead, for checkpoints afp does not know (that needs the checkpoint's pinned environment).

- Building: ``--pretrained DIR`` (or ``policy.path``) is how fine-tuning starts; with neither, the adapter
  stops unless ``policy.tiny=true`` asks for the offline tiny build (no silent toys).
- Training recipe (OpenVLA's ``vla-scripts/finetune.py``): PEFT LoRA ``target_modules="all-linear"``, r=32,
  alpha=min(r, 16), dropout 0.0, gaussian init; bfloat16 weights on a GPU (``policy.dtype``, default ``auto``).
- Inputs (:mod:`~afp_adapters.openvla.processor`): prompt, action tokens (the checkpoint's 256 bins) and pixels.
  Image tokens: 256 per camera (16 x 16) right after BOS, cameras one after the other in ``camera_keys`` order.
- a-bar (:mod:`~afp_adapters.openvla.capture`): the rows whose next-token prediction is an action token,
  over the image keys, averaged over heads, those rows and the Llama layers that carry LoRA.
- Saving: ``config.json`` with the dataset's ``norm_stats[unnorm_key]`` (q01/q99/mask), tokenizer and
  image-processor files, and either PEFT's LoRA files over the base (default) or, with
  ``policy.merge_lora=true``, merged full weights in the original layout. Both load with
  ``OpenVLAForActionPrediction.from_pretrained`` and answer ``predict_action(..., unnorm_key=...)``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any, ContextManager

import torch
from torch import nn

from afp.kit import (
    AdapterBase,
    AdapterInfo,
    AttentionRecord,
    PolicyStates,
    TinyCase,
    TokenGrid,
    UserError,
    ViewGrid,
    plain_info,
    recording,
    require_package,
    toy_case,
    unwrap_policy,
)
from afp_adapters.openvla.processor import (
    IMAGE_PREFIX,
    OpenVLAProcessor,
    OpenVLASettings,
    action_bounds,
    action_dim_of,
    image_stats,
    norm_stats_entry,
)

META_FILE = "afp_openvla.json"
#: Options read from ``policy.*`` (everything else is refused, so a typo is not silently ignored).
OPTIONS = {"path", "tiny", "cameras", "chunk_size", "lora_r", "lora_alpha", "lora_dropout", "dtype", "seed",
           "merge_lora", "unnorm_key", "remote_code"}


class NoCheckpointError(UserError, ValueError):
    """OpenVLA fine-tuning was asked for without a checkpoint (and without asking for the tiny build)."""


def model_of(policy: nn.Module) -> nn.Module:
    """The OpenVLA model inside DDP/compile and PEFT wrappers."""
    policy = unwrap_policy(policy)
    get_base = getattr(policy, "get_base_model", None)
    model = get_base() if callable(get_base) else policy
    for attr in ("vision_backbone", "projector", "language_model", "config"):
        if not hasattr(model, attr):
            raise TypeError(f"{type(model).__name__} is not an OpenVLA model: it has no {attr!r} attribute")
    return model


def fields_of(model: nn.Module) -> dict[str, Any]:
    """The ``config.json`` fields the model was read from (its config's, for a remote-code model)."""
    return dict(getattr(model, "checkpoint_fields", None) or model.config.to_dict())


def decoder_layers(model: nn.Module) -> list[nn.Module]:
    """The Llama decoder layers (``language_model.model.layers``)."""
    lm = model.language_model
    layers = getattr(getattr(lm, "model", lm), "layers", None)
    if layers is None:
        raise TypeError(f"cannot find decoder layers in {type(lm).__name__} (expected language_model.model.layers)")
    return list(layers)


class OpenVLAAdapter(AdapterBase):
    """PolicyAdapter for OpenVLA checkpoints (and OpenVLA-OFT-style multi-camera inputs), trained with LoRA.

    Options (``--set policy.<name>=...``): ``path``, ``tiny``, ``cameras`` (dataset keys, default all),
    ``chunk_size`` (actions per sample, default 1 as OpenVLA), ``lora_r``/``lora_alpha``/``lora_dropout``,
    ``dtype`` (auto | bfloat16 | float32...), ``merge_lora`` (save merged full weights), ``unnorm_key`` (the
    ``norm_stats`` entry written on save, default the dataset's repo id), ``remote_code``.
    """

    name = "openvla"

    def __init__(self) -> None:
        self.states: PolicyStates[OpenVLAProcessor] = PolicyStates("OpenVLA processor")

    # -- construction -----------------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        opts = self._options(overrides)
        if opts.get("path"):
            return self.load_policy(str(opts.pop("path")), dataset_meta, **opts)
        if not opts.get("tiny"):
            raise NoCheckpointError(
                "OpenVLA fine-tunes a pretrained checkpoint: pass --pretrained DIR (a folder in the "
                "openvla/openvla-7b layout, or the hub id openvla/openvla-7b), or --set policy.tiny=true for the "
                "offline tiny test build")
        require_package("timm", "openvla")
        from afp_adapters.openvla.tiny import build_tiny_openvla

        model, tokenizer = build_tiny_openvla(seed=int(opts.get("seed", 0)))
        model = model.to(self._dtype(opts))
        return self.wrap_model(model, tokenizer, dataset_meta, options=opts, tiny=True)

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """A base checkpoint (fresh LoRA), or a folder written by :meth:`save_policy` (its LoRA, to continue)."""
        require_package("peft", "openvla")
        from afp_adapters.openvla import checkpoint

        opts = self._options(kwargs)
        folder = checkpoint.resolve_checkpoint(path)
        meta_file = folder / META_FILE
        if meta_file.is_file():
            return self._load_saved(folder, dataset_meta, opts)
        if dataset_meta is None:
            raise UserError("loading a base OpenVLA checkpoint for fine-tuning needs the dataset's metadata")
        tokenizer = checkpoint.load_tokenizer(folder)
        if opts.get("remote_code"):
            model = checkpoint.load_remote_code_model(str(folder), dtype=self._dtype(opts))
        else:
            model = checkpoint.load_native(folder, dtype=self._dtype(opts))
        return self.wrap_model(model, tokenizer, dataset_meta, base=folder, options=opts)

    def _load_saved(self, folder: Path, dataset_meta: Any | None, opts: dict[str, Any]) -> nn.Module:
        from peft import PeftModel

        from afp_adapters.openvla import checkpoint

        saved = json.loads((folder / META_FILE).read_text())
        settings = OpenVLASettings(**saved["settings"])
        for k in ("merge_lora", "dtype", "unnorm_key"):
            if k in opts:
                setattr(settings, k, opts[k] if k != "merge_lora" else bool(opts[k]))
        if dataset_meta is not None:
            features = dict(getattr(dataset_meta, "features", {}) or {})
            missing = [c for c in settings.camera_keys if c not in features]
            if missing:
                raise UserError(f"the checkpoint was trained on cameras {settings.camera_keys}; the dataset lacks {missing}")
        tokenizer = checkpoint.load_tokenizer(folder)
        dtype = self._dtype({"dtype": settings.dtype})
        if (folder / "adapter_config.json").is_file():  # LoRA over a base: keep training the same LoRA
            base = checkpoint.base_folder(folder)
            model = checkpoint.load_native(base, dtype=dtype)
            policy = PeftModel.from_pretrained(model, str(folder), is_trainable=True)
            settings.base_path = str(base.resolve())
        else:  # merged weights: they are the new base, with a fresh LoRA
            model = checkpoint.load_native(folder, dtype=dtype)
            policy = self._fresh_lora(model, settings)
            settings.base_path = str(folder.resolve())
        checkpoint.set_norm_stats(model_of(policy), checkpoint.read_fields(folder).get("norm_stats"))
        self.states.set(policy, OpenVLAProcessor(tokenizer, settings, fields_of(model_of(policy)),
                                                 model_of(policy).vocab_size))
        return policy

    def _options(self, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
        opts = dict(overrides or {})
        unknown = sorted(set(opts) - OPTIONS)
        if unknown:
            raise UserError(f"unknown openvla option(s) {unknown}; known: {sorted(OPTIONS)}")
        return opts

    @staticmethod
    def _dtype(opts: Mapping[str, Any]) -> torch.dtype:
        from afp_adapters.openvla.checkpoint import resolve_dtype

        return resolve_dtype(opts.get("dtype", "auto"))

    @staticmethod
    def _fresh_lora(model: nn.Module, settings: OpenVLASettings) -> nn.Module:
        from peft import LoraConfig, get_peft_model

        cfg = LoraConfig(r=settings.lora_r, lora_alpha=settings.lora_alpha, lora_dropout=settings.lora_dropout,
                         target_modules="all-linear", init_lora_weights="gaussian")
        return get_peft_model(model, cfg)

    def wrap_model(self, model: nn.Module, tokenizer: Any, dataset_meta: Any, *, base: Path | None = None,
                   options: Mapping[str, Any] | None = None, tiny: bool = False) -> nn.Module:
        """Fresh LoRA on an OpenVLA model built or loaded elsewhere, set up for ``dataset_meta``.

        ``base`` is the checkpoint folder the model came from (its tokenizer/processor files and, unless
        ``merge_lora``, the base the saved LoRA refers to); None for a model built in memory.
        """
        opts = self._options(options)
        features = dict(getattr(dataset_meta, "features", {}) or {})
        available = [k for k in features if k.startswith(IMAGE_PREFIX)]
        cams = list(opts.get("cameras") or available)
        if not cams:
            raise UserError("the dataset has no camera features (observation.images.*); OpenVLA needs at least one")
        missing = [c for c in cams if c not in features]
        if missing:
            raise UserError(f"cameras {missing} are not dataset features; available: {available}")
        action_dim = action_dim_of(features)
        lo, hi = action_bounds(getattr(dataset_meta, "stats", None), action_dim)
        fields = fields_of(model)
        means, stds = image_stats(fields, base)
        r = int(opts.get("lora_r", 32))
        settings = OpenVLASettings(
            camera_keys=cams, base_path=str(base.resolve()) if base is not None else None,
            chunk_size=int(opts.get("chunk_size", 1)), action_dim=action_dim, action_low=lo, action_high=hi,
            lora_r=r, lora_alpha=int(opts.get("lora_alpha", min(r, 16))),
            lora_dropout=float(opts.get("lora_dropout", 0.0)), image_means=means, image_stds=stds,
            unnorm_key=str(opts.get("unnorm_key") or getattr(dataset_meta, "repo_id", None) or "afp_dataset"),
            merge_lora=bool(opts.get("merge_lora", False)), tiny=tiny, dtype=str(opts.get("dtype", "auto")),
        )
        if settings.chunk_size < 1:
            raise UserError(f"policy.chunk_size must be >= 1, got {settings.chunk_size}")
        policy = self._fresh_lora(model, settings)
        vocab = int(getattr(model, "vocab_size", 0) or len(tokenizer))
        self.states.set(policy, OpenVLAProcessor(tokenizer, settings, fields, vocab))
        return policy

    def tiny_case(self, workdir: Any) -> TinyCase:
        return toy_case(self, workdir, {"tiny": True})

    # -- structure --------------------------------------------------------------------------------------
    def processor(self, policy: nn.Module) -> OpenVLAProcessor:
        return self.states.get(policy)

    def camera_keys(self, policy: nn.Module) -> list[str]:
        return list(self.processor(policy).settings.camera_keys)

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        chunk = self.processor(policy).settings.chunk_size
        if chunk == 1:
            return None
        fps = float(getattr(dataset_meta, "fps", 0) or 0)
        if fps <= 0:
            raise UserError("the dataset metadata has no fps; an action chunk (policy.chunk_size > 1) needs it")
        return {"action": [i / fps for i in range(chunk)]}

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any] | None = None) -> TokenGrid:
        model = model_of(policy)
        rows, cols = self._grid_side(model)
        fit = self.processor(policy).fit
        n = rows * cols
        return TokenGrid(tuple(ViewGrid(cam, 1 + i * n, rows, cols, fit) for i, cam in enumerate(self.camera_keys(policy))))

    @staticmethod
    def _grid_side(model: nn.Module) -> tuple[int, int]:
        grid = getattr(getattr(model.vision_backbone.featurizer, "patch_embed", None), "grid_size", None)
        if grid is None:
            side = int(model.config.image_sizes[0]) // 14
            return side, side
        return int(grid[0]), int(grid[1])

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        model = model_of(policy)
        p = next(model.vision_backbone.parameters())
        return self.processor(policy)(batch, device=p.device, dtype=p.dtype)

    def query_rows(self, batch: Mapping[str, Any], n_patches: int) -> torch.Tensor:
        """Multimodal positions whose next-token prediction is an action token: ``[B, n_action_tokens]``."""
        return batch["action_positions"] + n_patches - 1

    def trained_layers(self, policy: nn.Module) -> list[int]:
        """The Llama decoder layers that carry LoRA (all trainable layers when there is no LoRA)."""
        layers = decoder_layers(model_of(policy))
        lora = [i for i, layer in enumerate(layers) if any("lora_" in n for n, _ in layer.named_parameters())]
        return lora or [i for i, layer in enumerate(layers) if any(p.requires_grad for p in layer.parameters())]

    # -- loss and attention -----------------------------------------------------------------------------
    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, Any]]:
        """The causal-LM loss on the action tokens and ``</s>``; OpenVLA's accuracy and L1 as info."""
        out = policy(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                     pixel_values=list(batch["pixel_values"]), labels=batch["labels"], use_cache=False)
        n = self.token_grid(policy).n_tokens
        info = self._action_metrics(out.logits, self.query_rows(batch, n), batch, self.processor(policy))
        info["action_loss"] = float(out.loss.detach())
        return out.loss, info

    def attention_capture(self, policy: nn.Module, batch: Mapping[str, Any], *,
                          reference: bool = False) -> ContextManager[AttentionRecord]:
        from afp_adapters.openvla.capture import llama_capture

        grid = self.token_grid(policy, batch)
        rows = self.query_rows(batch, grid.n_tokens)
        mask = batch["attention_mask"]
        ones = torch.ones(mask.shape[0], grid.n_tokens, dtype=mask.dtype, device=mask.device)
        key_padding = torch.cat([mask[:, :1], ones, mask[:, 1:]], dim=1)
        layers = decoder_layers(model_of(policy))
        attns = [(i, layers[i].self_attn) for i in self.trained_layers(policy)]
        return recording(grid, reference, llama_capture(attns, rows, key_padding))

    @staticmethod
    def _action_metrics(logits: torch.Tensor, rows: torch.Tensor, batch: Mapping[str, Any],
                        proc: OpenVLAProcessor) -> dict[str, Any]:
        with torch.no_grad():
            pred = logits.gather(1, rows.unsqueeze(-1).expand(-1, -1, logits.shape[-1])).argmax(-1)
            gt = batch["input_ids"].gather(1, batch["action_positions"])
            acc = (pred == gt).float().mean()
            l1 = (proc.actions.decode(pred) - proc.actions.decode(gt)).abs().mean()
        return plain_info({"action_accuracy": acc, "action_l1": l1, "chunk_size": proc.settings.chunk_size})

    # -- saving -----------------------------------------------------------------------------------------
    def save_policy(self, policy: nn.Module, path: str) -> None:
        """A folder ``OpenVLAForActionPrediction.from_pretrained`` loads and that answers ``predict_action``.

        Always: ``config.json`` (the base's fields, ``norm_stats[unnorm_key]`` from this dataset), tokenizer
        and image-processor files, ``afp_openvla.json`` (cameras, chunk, action bounds: to continue training).
        Default: PEFT's ``adapter_model.safetensors``/``adapter_config.json`` over the base checkpoint (a base
        built here, the tiny model, is written under ``base/``). ``policy.merge_lora=true``: LoRA merged into full
        weights under the checkpoint's own tensor names and shards, the base's other files copied along.
        """
        from afp_adapters.openvla import checkpoint

        proc = self.processor(policy)
        s = proc.settings
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        model = model_of(policy)
        stats = dict(model.config.norm_stats or {})
        stats[s.unnorm_key] = norm_stats_entry(s)
        source = Path(s.base_path) if s.base_path else None
        record = OpenVLASettings(**asdict(s))
        if s.merge_lora:
            merged = self._copy_without_lora(policy, "merge_and_unload")
            checkpoint.save_native(merged, out, source=source, norm_stats=stats)
            record.base_path = None
            for stale in ("adapter_model.safetensors", "adapter_config.json"):
                (out / stale).unlink(missing_ok=True)
        else:
            if source is None:  # built here: the base goes along, so the folder is complete
                base_dir = out / "base"
                checkpoint.save_native(self._copy_without_lora(policy, "unload"), base_dir)
                proc.tokenizer.save_pretrained(base_dir)
                self._write_preprocessor(proc, base_dir)
                record.base_path = "base"
            unwrap_policy(policy).save_pretrained(str(out))
            cfg_file = out / "adapter_config.json"
            cfg = json.loads(cfg_file.read_text())
            cfg["base_model_name_or_path"] = record.base_path
            cfg_file.write_text(json.dumps(cfg, indent=2))
            if source is not None:
                checkpoint.copy_side_files(source, out)
            fields = fields_of(model)
            fields["norm_stats"] = stats
            (out / "config.json").write_text(json.dumps(fields, indent=2))
        if not (out / "tokenizer_config.json").is_file():
            proc.tokenizer.save_pretrained(out)
        if not (out / "preprocessor_config.json").is_file():
            self._write_preprocessor(proc, out)
        meta = {"format": 2, "adapter": self.name, "settings": asdict(record)}
        (out / META_FILE).write_text(json.dumps(meta, indent=2))

    @staticmethod
    def _write_preprocessor(proc: OpenVLAProcessor, out: Path) -> None:
        f = proc.fields
        size = int(proc.fit.target_height)
        n = len(proc.settings.image_means)
        (out / "preprocessor_config.json").write_text(json.dumps({
            "image_processor_type": "PrismaticImageProcessor", "processor_class": "PrismaticProcessor",
            "use_fused_vision_backbone": bool(f.get("use_fused_vision_backbone", n > 1)),
            "image_resize_strategy": f.get("image_resize_strategy", "resize-naive"),
            "input_sizes": [[3, size, size]] * n, "means": proc.settings.image_means, "stds": proc.settings.image_stds,
        }, indent=2))

    def saved_state(self, policy: nn.Module) -> Mapping[str, torch.Tensor]:
        """The native loader merges a saved LoRA folder into full weights: that is what a reload holds."""
        return self._copy_without_lora(policy, "merge_and_unload").state_dict()

    @staticmethod
    def _copy_without_lora(policy: nn.Module, peft_call: str) -> nn.Module:
        """The base model as a separate module (the training policy is left as it is): ``"merge_and_unload"``
        with LoRA merged in, ``"unload"`` without it (PEFT keeps each wrapped layer's original under
        ``base_layer``). A policy without LoRA is copied as it is."""
        import copy

        peft_model = unwrap_policy(policy)
        if not hasattr(peft_model, peft_call):
            return copy.deepcopy(model_of(policy))
        copied = getattr(copy.deepcopy(peft_model), peft_call)()
        copied.checkpoint_fields = fields_of(model_of(policy))
        return copied

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        if policy is not None:
            proc = self.processor(policy)
            n = self.token_grid(policy).views[0].n_tokens
            info = {
                "tiny": proc.settings.tiny,
                "trained_layers": self.trained_layers(policy),
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": {c: str(n) for c in self.camera_keys(policy)},
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
            }
        return AdapterInfo(
            name=self.name,
            policy_class="afp_adapters.openvla.modeling.OpenVLAForActionPrediction (PEFT LoRA)",
            attention="probe over q/k of each LoRA-carrying Llama layer's q_proj/k_proj (forward hooks; SDPA untouched)",
            query_rows="positions whose next-token prediction is an action token",
            layers="the Llama decoder layers carrying LoRA (all of them with all-linear LoRA)",
            image_fit="image_resize_strategy: resize-naive stretches to image_sizes; letterbox pads to square first; "
                      "16 x 16 patches per camera after BOS",
            checkpoint_format="openvla",
            loader="afp_adapters.openvla.modeling:OpenVLAForActionPrediction.from_pretrained",
            loader_needs_afp=True,
            extra={"lora": "PEFT all-linear, r=32, alpha=min(r, 16), dropout 0, gaussian init (OpenVLA's recipe)",
                   "dtype": "bfloat16 on a GPU, float32 on CPU (policy.dtype)",
                   "save": "config.json with norm_stats; LoRA files over the base, or merged weights "
                           "(policy.merge_lora=true) in the openvla-7b layout"},
            **info,
        )
