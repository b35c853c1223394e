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

import re
from typing import Any, Callable, ContextManager, Iterable, Mapping

from torch import nn

from afp.kit import AdapterInfo, AttentionRecord, ImageFit, TokenGrid, ViewGrid, unwrap_policy
from afp.kit.lerobot import LeRobotAdapter, config_flags
from afp.kit.paligemma import centred_resolution_fit, siglip_tokens_per_side, trained_joint_layers
from afp_adapter_pi0.capture import capture_action_attention
from afp_adapter_pi0.tiny import TinyPI0Spec, config_overrides, read_sizes, save_sizes, tiny_pi0


class PI0Adapter(LeRobotAdapter):
    """AFP adapter for ``PI0Policy``: wraps the policy, never subclasses it.

    The kit's :class:`afp.kit.lerobot.LeRobotAdapter` brings LeRobot's build / load (as ``lerobot-train``
    does, with every checkpoint tensor checked against the model) / save / processors; this class adds what
    is pi0's own: the tiny build, the token grid, the counted layers, the capture and ``describe``.
    ``build_policy(meta, {"tiny": True})`` is an offline tiny pi0 (``{"tiny": {"depth": 3}}`` changes its
    sizes, see :class:`afp_adapter_pi0.tiny.TinyPI0Spec`); other keys are ``PI0Config`` fields.
    ``load_policy("lerobot/pi0_base", meta)`` is the real path. ``PI0Adapter(layers=[...])`` restricts
    a-bar to those layer indices.
    """

    name = "pi0"
    policy_type = "pi0"
    flow_model = "model"  # PI0Pytorch's sample_noise / sample_time, drawn per sample under the trainer's seeds

    # -- construction (hooks of LeRobotAdapter) ---------------------------------------------------------
    def build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any], Any]:
        return self.tiny_build_context(overrides, TinyPI0Spec.from_option, config_overrides, tiny_pi0)

    def load_context(self, path: str) -> tuple[ContextManager[Any], Any]:
        return self.tiny_load_context(path, read_sizes, tiny_pi0)

    def checkpoint_key_map(self, policy: nn.Module) -> Callable[[list[str]], Iterable[tuple[str, str]]]:
        """The renames ``PI0Policy.from_pretrained`` applies (openpi's ``time_mlp_*``, the ``model.`` prefix, the
        language embedding filled from ``lm_head``), so the kit compares each checkpoint tensor with its target."""

        def pairs(names: list[str]) -> list[tuple[str, str]]:
            out = []
            for name in names:
                target = re.sub(r"^time_mlp_(in|out)\.", r"action_time_mlp_\1.", name)
                target = target if target.startswith("model.") else f"model.{target}"
                out.append((name, target))
                if target == "model.paligemma_with_expert.paligemma.lm_head.weight":
                    out.append((name, "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"))
            return out

        return pairs

    def save_tiny_state(self, path: str, tiny: Any) -> None:
        """A tiny build's sizes, beside LeRobot's native layout (config, weights, processors)."""
        save_sizes(path, tiny)

    # -- token grid -----------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        return centred_resolution_fit(policy)

    def tokens_per_side(self, policy: nn.Module) -> int:
        return siglip_tokens_per_side(policy, "pi0 image_resolution")

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        side, fit = self.tokens_per_side(policy), self.image_fit(policy)
        return TokenGrid(tuple(ViewGrid(camera=k, offset=i * side * side, rows=side, cols=side, fit=fit)
                               for i, k in enumerate(self.present_cameras(policy, batch))))

    # -- attention ------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        """Layers whose action-row attention is trained: the expert's q/k or the VLM's k projection learn."""
        return self.select_layers(trained_joint_layers(policy), "action-row attention")

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        policy = unwrap_policy(policy)
        layers = self.capture_layers(policy, "action-row attention")
        return capture_action_attention(policy, self.token_grid(policy, batch), layers, reference=reference)

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        found: dict[str, Any] = {}
        loader, needs_afp = "lerobot.policies.pi0.modeling_pi0:PI0Policy.from_pretrained", False
        if policy is not None:
            policy = unwrap_policy(policy)
            if self.is_tiny(policy):  # a tiny checkpoint reloads at its saved sizes, through this plugin's code
                loader, needs_afp = "afp_adapter_pi0.tiny:load_tiny", True
            found = {
                **self.policy_facts(policy),
                "extra": {"chunk_size": int(policy.config.chunk_size),
                          **config_flags(policy, "train_expert_only", "freeze_vision_encoder",
                                         "gradient_checkpointing")},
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
