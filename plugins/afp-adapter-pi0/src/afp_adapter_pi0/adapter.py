"""``PI0Adapter``: afp's protocol for LeRobot's pi0 (``lerobot.policies.pi0.PI0Policy``), on the public kit only.

Token layout of a pi0 training pass (lerobot 0.6.1)::

    prefix = [camera_0 patches | camera_1 patches | ... | empty cameras | language tokens]   (VLM stream)
    suffix = [state token | action_0 ... action_{chunk-1}]                                      (expert stream)

Each camera present in the batch contributes ``(image_resolution / patch_size)^2`` SigLIP tokens in raster
order, in the config's camera order; cameras missing from the batch are appended after them as masked
"empty" images, so present cameras always start at offset 0. Images are fitted with
``resize_with_pad_torch`` (kept aspect, centred padding) to ``image_resolution``. a-bar is the mean over
the counted layers, the 8 heads and the ``chunk_size`` action rows of the attention on those image keys
(see :mod:`afp_adapter_pi0.capture`). Unlike pi0.5, the robot state is not in the prompt: it is the
suffix's first token, whose row is not read.
"""

from __future__ import annotations

import contextlib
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
    ViewGrid,
    require_package,
    requires_grad_any,
    unwrap_policy,
)
from afp.kit.lerobot import LeRobotPolicyIO
from afp_adapter_pi0.capture import capture_action_attention, expert_layers, paligemma_with_expert, vlm_layers
from afp_adapter_pi0.tiny import TinyPI0Spec, config_overrides, read_sizes, save_sizes, tiny_pi0

EMPTY_CAMERA_MARK = ".empty_camera_"


class PI0Adapter(AdapterBase):
    """AFP adapter for ``PI0Policy``: wraps the policy, never subclasses it.

    ``build_policy(meta, {"tiny": True})`` is an offline tiny pi0 (``{"tiny": {"depth": 3}}`` changes its
    sizes, see :class:`afp_adapter_pi0.tiny.TinyPI0Spec`); other keys are ``PI0Config`` fields.
    ``load_policy("lerobot/pi0_base", meta)`` is the real path. ``PI0Adapter(layers=[...])`` restricts
    a-bar to those layer indices.
    """

    name = "pi0"

    def __init__(self, layers: list[int] | None = None) -> None:
        require_package("lerobot", "lerobot")
        self.io = LeRobotPolicyIO("pi0")
        self.layers = None if layers is None else [int(i) for i in layers]
        self._tiny: PolicyStates[TinyPI0Spec | None] = PolicyStates("tiny pi0 sizes")

    # -- construction ---------------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        overrides = dict(overrides or {})
        option = overrides.pop("tiny", None)
        spec = TinyPI0Spec.from_option(option) if option else None
        with tiny_pi0(spec) if spec else contextlib.nullcontext():
            policy = self.io.build(dataset_meta, {**(config_overrides(spec) if spec else {}), **overrides})
        self._tiny.set(policy, spec)
        return policy

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """LeRobot's ``PI0Policy.from_pretrained`` and processors, then a check that the weights really loaded.

        lerobot 0.6.1's pi0 ``from_pretrained`` prints a warning and returns a randomly initialised model
        when loading fails; fine-tuning that by mistake would waste a run, so a local checkpoint is compared
        with the loaded model and a mismatch raises.
        """
        spec = read_sizes(path) if Path(path).is_dir() else None
        with tiny_pi0(spec) if spec else contextlib.nullcontext():
            policy = self.io.load(path, dataset_meta, **kwargs)
        check_weights_loaded(policy, path)
        self._tiny.set(policy, spec)
        return policy

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """LeRobot's native layout (config, weights, processors); a tiny build also writes its sizes."""
        self.io.save(policy, path)
        spec = self._tiny.get(policy, lambda: None)
        if spec is not None:
            save_sizes(path, spec)

    # -- data -----------------------------------------------------------------------------------------
    def camera_keys(self, policy: nn.Module) -> list[str]:
        return [k for k in unwrap_policy(policy).config.image_features if EMPTY_CAMERA_MARK not in k]

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        return self.io.delta_timestamps(policy, dataset_meta)

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        return self.io.preprocess(policy, batch)

    # -- token grid -----------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        h, w = policy.config.image_resolution
        return ImageFit(target_height=int(h), target_width=int(w), resize="keep_aspect", pad="centre")

    def tokens_per_side(self, policy: nn.Module) -> int:
        patch = int(paligemma_with_expert(policy).paligemma.config.vision_config.patch_size)
        size = int(policy.config.image_resolution[0])
        if size % patch:
            raise ValueError(f"pi0 image_resolution {size} is not a multiple of the SigLIP patch size {patch}")
        return size // patch

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        policy = unwrap_policy(policy)
        present = [k for k in self.camera_keys(policy) if k in batch]
        if not present:
            raise ValueError(f"the batch has none of pi0's cameras {self.camera_keys(policy)}; batch keys: {sorted(batch)}")
        side, fit = self.tokens_per_side(policy), self.image_fit(policy)
        return TokenGrid(tuple(ViewGrid(camera=k, offset=i * side * side, rows=side, cols=side, fit=fit)
                               for i, k in enumerate(present)))

    # -- attention ------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        """Layers whose action-row attention is trained: the expert's q/k or the VLM's k projection learn."""
        out = [i for i, (v, e) in enumerate(zip(vlm_layers(policy), expert_layers(policy), strict=True))
               if requires_grad_any([*e.self_attn.q_proj.parameters(), *e.self_attn.k_proj.parameters(),
                                     *v.self_attn.k_proj.parameters()])]
        if self.layers is not None:
            bad = sorted(set(self.layers) - set(out))
            if bad:
                raise ValueError(f"pi0 layers {bad} have no trained action-row attention; trained layers are {out}")
            out = [i for i in out if i in set(self.layers)]
        return out

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        policy = unwrap_policy(policy)
        layers = self.counted_layers(policy)
        if not layers:
            raise ValueError("no pi0 layer has trained action-row attention (everything is frozen): nothing for AFP to ground")
        return capture_action_attention(policy, self.token_grid(policy, batch), layers, reference=reference)

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        found: dict[str, Any] = {}
        loader, needs_afp = "lerobot.policies.pi0.modeling_pi0:PI0Policy.from_pretrained", False
        if policy is not None:
            policy = unwrap_policy(policy)
            side = self.tokens_per_side(policy)
            tiny = self._tiny.get(policy, lambda: None) is not None
            if tiny:  # a tiny checkpoint reloads at its saved sizes, through this plugin's code
                loader, needs_afp = "afp_adapter_pi0.tiny:load_tiny", True
            found = {
                "tiny": tiny,
                "trained_layers": self.counted_layers(policy),
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": {k: f"{side}x{side}" for k in self.camera_keys(policy)},
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
                "extra": {"chunk_size": int(policy.config.chunk_size),
                          "train_expert_only": bool(policy.config.train_expert_only),
                          "freeze_vision_encoder": bool(policy.config.freeze_vision_encoder),
                          "gradient_checkpointing": bool(policy.config.gradient_checkpointing)},
            }
        return AdapterInfo(
            name=self.name,
            policy_class="lerobot.policies.pi0.modeling_pi0.PI0Policy",
            attention="joint VLM+expert self-attention of every PaliGemmaWithExpertModel layer; action-row "
                      "softmax recomputed from the layer's k_proj/q_proj outputs with RoPE and pi0's 4-D mask",
            query_rows="the chunk_size action tokens at the end of the suffix (not the state token)",
            layers="layers whose action-row attention is trained (all layers by default)",
            image_fit="resize_with_pad_torch to image_resolution (kept aspect, centred padding); per camera "
                      "(image_resolution / patch_size)^2 SigLIP tokens in raster order, cameras first",
            checkpoint_format="lerobot",
            loader=loader,
            loader_needs_afp=needs_afp,
            **found,
        )


def check_weights_loaded(policy: nn.Module, path: str, n_check: int = 4) -> None:
    """Raise where a local ``model.safetensors`` disagrees with the loaded policy (LeRobot's silent random init)."""
    file = Path(path) / "model.safetensors"
    if not file.is_file():
        return  # a hub id: LeRobot resolves it from its cache, nothing local to compare
    from safetensors import safe_open

    state = policy.state_dict()
    with safe_open(str(file), framework="pt") as f:
        names = {k: (k if k.startswith("model.") else f"model.{k}") for k in f.keys()}
        names = {k: n for k, n in names.items() if n in state}
        if not names:
            raise RuntimeError(f"{file} holds no tensor of this pi0 policy: LeRobot loaded nothing from it")
        shapes = {k: torch.Size(f.get_slice(k).get_shape()) for k in names}  # header only, no tensor reads
        bad = [k for k in names if shapes[k] != state[names[k]].shape]  # a strict load copies what fits, skips the rest
        biggest = sorted(names, key=lambda k: -shapes[k].numel())[:n_check]  # norms start constant: compare big ones
        bad += [k for k in biggest if k not in bad
                and not torch.equal(f.get_tensor(k).to(state[names[k]].dtype), state[names[k]].cpu())]
    if bad:
        raise RuntimeError(f"pi0 weights from {path} were not loaded ({bad[0]} differs); LeRobot's from_pretrained "
                           "printed why above (it returns a randomly initialised model on errors)")
