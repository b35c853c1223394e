"""pi0.5 (lerobot 0.6.1) adapter: AFP on the action (suffix) tokens' attention over every camera's image tokens.

Where the attention is read. In training, every layer of ``PaliGemmaWithExpertModel`` runs
``compute_layer_complete``: the VLM's and the expert's queries/keys are concatenated and one call to
``transformers.models.gemma.modeling_gemma.eager_attention_forward`` (looked up on the module at call
time) returns the output *and* the probabilities, which lerobot drops. The capture swaps that
module-level reference for a wrapper inside a context manager (restored in ``finally``, also on error);
the wrapper calls the original and reduces the returned probabilities of the action rows (the last
``chunk_size`` query rows; pi0.5's suffix tokens see the whole prefix and each other) to ``[B, N_img]``
immediately. Calls from other modules, or with another query length (prefix-only inference), pass
through unrecorded. The swap is process-wide while open: do not run another Gemma model in a second
thread during a captured forward.

Gradient checkpointing (``gradient_checkpointing=True``): only forward-pass records count (a recompute
inside backward is ignored), and the reduction saves no tensors, so a recompute without the capture
matches the forward that had it.

Which layers count. Every layer whose action-row attention is trained: the expert's query projection or
the key projection of that layer requires grad. pi0.5 fine-tunes fully by default (all layers); with
``train_expert_only`` the expert queries are still trained, so all layers still count.
``PI05Adapter(layers=[...])`` restricts the set.

Token grid. Prefix = each camera's ``(image_resolution / patch_size)^2`` SigLIP tokens (16x16 at 224/14)
in raster order, then the prompt tokens (state is discretised into the prompt; there is no state token).
Images are fitted with ``resize_with_pad_torch`` to ``image_resolution``, padding centred.
"""

from __future__ import annotations

import contextlib
from typing import Any, ContextManager, Iterator, Mapping

import torch
from torch import nn

from afp.kit.probe import LayerProbes
from afp.protocol import ImageFit, TokenGrid, ViewGrid
from afp.kit.reduce import check_key_length, reduce_action_rows, requires_grad_any, view_column_slices
from afp.kit.lerobot_vla import LeRobotVLAAdapter


def _pwe(policy: nn.Module) -> nn.Module:
    try:
        return policy.model.paligemma_with_expert
    except AttributeError as e:
        raise TypeError(f"expected a lerobot PI05Policy, got {type(policy).__name__}") from e


def vlm_layers(policy: nn.Module) -> list[nn.Module]:
    return list(_pwe(policy).paligemma.model.language_model.layers)


def expert_layers_of(policy: nn.Module) -> list[nn.Module]:
    return list(_pwe(policy).gemma_expert.model.layers)


@contextlib.contextmanager
def capture_pi05_attention(
    policy: nn.Module, grid: TokenGrid, layers: list[int], *, query_len: int | None = None
) -> Iterator[LayerProbes]:
    """Record a-bar of the action rows while open. ``query_len``: record only calls with that many queries."""
    from transformers.models.gemma import modeling_gemma

    orig = modeling_gemma.eager_attention_forward
    if getattr(orig, "_afp_capture", False):
        raise RuntimeError("pi0.5 attention capture is already active (nested capture)")
    chunk = int(policy.config.chunk_size)
    layer_of = {id(layer.self_attn): i for i, layer in enumerate(vlm_layers(policy))}
    wanted = set(layers)
    columns = view_column_slices(grid)
    probes = LayerProbes()

    def recording(module: nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                  attention_mask: torch.Tensor | None, scaling: float, dropout: float = 0.0, **kwargs: Any) -> Any:
        out, weights = orig(module, query, key, value, attention_mask, scaling, dropout=dropout, **kwargs)
        li = layer_of.get(id(module))
        q_len = query.shape[2]
        joint = q_len > chunk and key.shape[2] == q_len and (query_len is None or q_len == query_len)
        if li is not None and li in wanted and joint and weights is not None:
            check_key_length(weights.shape[-1], grid, f"pi0.5 layer {li}")
            probes.add(reduce_action_rows(weights, slice(q_len - chunk, q_len), columns), li)
        return out, weights

    recording._afp_capture = True  # type: ignore[attr-defined]
    modeling_gemma.eager_attention_forward = recording
    try:
        yield probes
    finally:
        modeling_gemma.eager_attention_forward = orig


class PI05Adapter(LeRobotVLAAdapter):
    """AFP adapter for ``lerobot.policies.pi05.PI05Policy``.

    ``build_policy(meta, {"tiny": True, ...})`` builds an offline tiny pi0.5 (see :mod:`afp_adapters.pi05.tiny`);
    ``{"tiny": {"depth": 3}}`` changes its sizes; other keys are ``PI05Config`` fields.
    ``load_policy(<pi0.5 checkpoint>, meta)`` is the real path (``lerobot/pi05_base`` and friends).
    """

    name = "pi05"
    policy_type = "pi05"

    def _build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any]]:
        tiny = overrides.pop("tiny", None)
        if not tiny:
            return overrides, contextlib.nullcontext()
        from afp_adapters.pi05.tiny import tiny_pi05, tiny_pi05_overrides, tiny_spec_from

        spec = tiny_spec_from(tiny)
        self._pending_spec = spec
        return {**tiny_pi05_overrides(spec), **overrides}, tiny_pi05(spec)

    def _after_build(self, policy: nn.Module, overrides: Mapping[str, Any]) -> None:
        spec = getattr(self, "_pending_spec", None)
        if spec is not None:
            policy._afp_tiny_spec = spec  # type: ignore[attr-defined]  # saved beside the checkpoint
            self._pending_spec = None

    def _load_context(self, path: str) -> ContextManager[Any]:
        from afp_adapters.pi05.tiny import load_tiny_sizes, tiny_pi05

        spec = load_tiny_sizes(path) if _is_dir(path) else None
        self._pending_spec = spec
        return tiny_pi05(spec) if spec is not None else contextlib.nullcontext()

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """LeRobot's ``PI05Policy.from_pretrained`` (+ processors), then a check that weights really loaded.

        lerobot 0.6.1's pi0.5 ``from_pretrained`` catches load errors, prints a warning and returns a randomly
        initialised model; fine-tuning that by mistake would waste a run, so a local checkpoint is compared
        with the loaded model on a few tensors and a mismatch raises.
        """
        policy = super().load_policy(path, dataset_meta, **kwargs)
        verify_loaded_weights(policy, path)
        return policy

    def save_policy(self, policy: nn.Module, path: str) -> None:
        super().save_policy(policy, path)
        spec = getattr(policy, "_afp_tiny_spec", None)
        if spec is not None:
            from afp_adapters.pi05.tiny import save_tiny_sizes

            save_tiny_sizes(path, spec)

    # -- grid -------------------------------------------------------------------------------------------
    def image_fit(self, policy: nn.Module) -> ImageFit:
        h, w = policy.config.image_resolution
        return ImageFit(target_height=int(h), target_width=int(w), resize="keep_aspect", pad="centre")

    def tokens_per_side(self, policy: nn.Module) -> int:
        vc = _pwe(policy).paligemma.config.vision_config
        size = int(policy.config.image_resolution[0])
        if size % vc.patch_size:
            raise ValueError(f"image_resolution {size} is not a multiple of the SigLIP patch size {vc.patch_size}")
        return size // vc.patch_size

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        side = self.tokens_per_side(policy)
        n = side * side
        fit = self.image_fit(policy)
        views = [ViewGrid(camera=k, offset=i * n, rows=side, cols=side, fit=fit)
                 for i, k in enumerate(self.present_cameras(policy, batch))]
        return TokenGrid(tuple(views))

    # -- capture ----------------------------------------------------------------------------------------
    def counted_layers(self, policy: nn.Module) -> list[int]:
        out = []
        for i, (vl, el) in enumerate(zip(vlm_layers(policy), expert_layers_of(policy), strict=True)):
            params = list(el.self_attn.q_proj.parameters()) + list(el.self_attn.k_proj.parameters()) + list(vl.self_attn.k_proj.parameters())
            if requires_grad_any(params):
                out.append(i)
        if self.layers is not None:
            bad = sorted(set(self.layers) - set(out))
            if bad:
                raise ValueError(f"layers {bad} have no trained action-row attention; trained layers are {out}")
            out = [i for i in out if i in set(self.layers)]
        return out

    def _capture(self, policy: nn.Module, grid: TokenGrid, batch: Mapping[str, Any]) -> ContextManager[LayerProbes]:
        layers = self.counted_layers(policy)
        if not layers:
            raise ValueError("no pi0.5 layer has trained action-row attention; nothing for AFP to ground")
        n_cams = len([k for k in policy.config.image_features])  # present + empty cameras all enter the prefix
        side = self.tokens_per_side(policy)
        tokens = batch.get("observation.language.tokens")
        q_len = None
        if isinstance(tokens, torch.Tensor):
            q_len = n_cams * side * side + tokens.shape[1] + int(policy.config.chunk_size)
        return capture_pi05_attention(policy, grid, layers, query_len=q_len)

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "policy": "lerobot.policies.pi05.PI05Policy",
            "attention": "action (suffix) query rows over each camera's image-token keys, from gemma's "
            "eager_attention_forward as called by compute_layer_complete",
            "layers": "layers whose action-row attention is trained (all layers by default)",
            "image_fit": "resize_with_pad_torch to image_resolution, centred padding",
            "tiny": "build_policy(meta, {'tiny': True}) or --set policy.tiny=true",
        }
        if policy is not None:
            side = self.tokens_per_side(policy)
            d.update({
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": f"{side}x{side}",
                "layers_counted": self.counted_layers(policy),
                "train_expert_only": bool(policy.config.train_expert_only),
                "freeze_vision_encoder": bool(policy.config.freeze_vision_encoder),
                "gradient_checkpointing": bool(policy.config.gradient_checkpointing),
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
            })
        return d


def verify_loaded_weights(policy: nn.Module, path: str, n_check: int = 4) -> None:
    """Raise if a local ``model.safetensors`` does not match the loaded policy (silent random init)."""
    from pathlib import Path

    file = Path(path) / "model.safetensors"
    if not file.exists():
        return  # hub ids are resolved by LeRobot's cache; nothing local to compare
    from safetensors import safe_open

    state = policy.state_dict()

    def name(k: str) -> str:
        return k if k.startswith("model.") else f"model.{k}"

    with safe_open(str(file), framework="pt") as f:
        keys = [k for k in f.keys() if name(k) in state]
        if not keys:
            raise RuntimeError(f"{file} holds no tensors of this pi0.5 policy; LeRobot loaded nothing from it")
        shapes = {k: tuple(f.get_slice(k).get_shape()) for k in keys}  # header only, no tensor reads
        bad = [k for k in keys if shapes[k] != tuple(state[name(k)].shape)]
        # Norms start as constants, so compare values on the largest (randomly initialised) tensors.
        largest = sorted(keys, key=lambda k: -torch.Size(shapes[k]).numel())[:n_check]
        bad += [k for k in largest if k not in bad and not torch.equal(f.get_tensor(k).to(state[name(k)].dtype),
                                                                          state[name(k)].cpu())]
    if bad:
        raise RuntimeError(
            f"pi0.5 weights from {path} were not loaded ({len(bad)} tensors differ, e.g. {bad[0]}); LeRobot's "
            "from_pretrained printed the reason above (it returns a randomly initialised model on errors)"
        )


def _is_dir(path: str) -> bool:
    from pathlib import Path

    return Path(path).is_dir()
