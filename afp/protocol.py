"""The contract between afp and a policy: where image tokens are, and what one training pass returns.

Adapters *wrap* a policy (they never subclass it), so this module only defines plain data types and a
`typing.Protocol`. Nothing here imports a policy library.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ContextManager, Literal, Mapping, Protocol, Sequence, runtime_checkable

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

if TYPE_CHECKING:
    from afp.kit.record import AttentionRecord

#: The adapter protocol's version. Version 2 (afp 0.2) added :meth:`PolicyAdapter.attention_capture`, the typed
#: :class:`AdapterInfo` from ``describe()`` and ``protocol_version`` on adapters. A change is announced by
#: bumping this number, a "Protocol changes" entry in CONTRIBUTING.md, and defaults in :mod:`afp.kit.base`
#: that keep adapters written against the previous version working.
PROTOCOL_VERSION = 2

ResizeMode = Literal["keep_aspect", "stretch", "none"]
PadPlacement = Literal["left_top", "centre", "none"]


@dataclass(frozen=True)
class ImageFit:
    """How a camera image was fitted to the policy's input size before patching.

    The mask must go through the same fit, otherwise relevance lands on the wrong tokens (and pad tokens,
    which hold no scene content, would receive relevance).

    - ``resize="keep_aspect"``: scale by ``min(target_h / h, target_w / w)``, then pad to the target.
    - ``resize="stretch"``: scale each axis to the target independently (no padding).
    - ``resize="none"``: the image enters at its own size (``target_*`` are then ignored).
    - ``pad="left_top"``: padding is added on the left and top (the image sits bottom-right; SmolVLA).
    - ``pad="centre"``: padding is split evenly, the extra pixel going right/bottom (pi0.5/openpi).
    """

    target_height: int | None = None
    target_width: int | None = None
    resize: ResizeMode = "none"
    pad: PadPlacement = "none"

    def __post_init__(self) -> None:
        if self.resize != "none" and (not self.target_height or not self.target_width):
            raise ValueError(f"ImageFit(resize={self.resize!r}) needs target_height and target_width")
        if self.resize == "keep_aspect" and self.pad == "none":
            # Resizing with kept aspect into a fixed target always needs a pad placement unless the
            # caller guarantees matching aspect; say so rather than guess.
            object.__setattr__(self, "pad", "centre")

    def fitted_box(self, height: int, width: int) -> tuple[int, int, int, int, int, int]:
        """Return ``(out_h, out_w, top, left, content_h, content_w)`` for a ``height x width`` image."""
        if self.resize == "none":
            return height, width, 0, 0, height, width
        th, tw = int(self.target_height), int(self.target_width)  # type: ignore[arg-type]
        if self.resize == "stretch":
            return th, tw, 0, 0, th, tw
        ratio = max(width / tw, height / th)
        content_h, content_w = int(height / ratio), int(width / ratio)
        pad_h, pad_w = th - content_h, tw - content_w
        if self.pad == "left_top":
            top, left = pad_h, pad_w
        else:  # centre
            top, left = pad_h // 2, pad_w // 2
        return th, tw, top, left, content_h, content_w


@dataclass(frozen=True)
class ViewGrid:
    """One camera's image tokens inside the attention key sequence.

    Token ``(r, c)`` of this view (raster order, ``r < rows``, ``c < cols``) sits at key position
    ``offset + r * row_stride + c``. ``row_stride`` defaults to ``cols``; it is larger when several cameras
    are packed side by side into one image (Motus), so each camera is a sub-rectangle of a bigger grid.
    """

    camera: str
    offset: int
    rows: int
    cols: int
    fit: ImageFit = field(default_factory=ImageFit)
    row_stride: int | None = None

    def __post_init__(self) -> None:
        if self.rows <= 0 or self.cols <= 0:
            raise ValueError(f"view {self.camera!r}: rows and cols must be positive, got {self.rows}x{self.cols}")
        if self.offset < 0:
            raise ValueError(f"view {self.camera!r}: offset must be >= 0, got {self.offset}")
        if self.row_stride is not None and self.row_stride < self.cols:
            raise ValueError(f"view {self.camera!r}: row_stride {self.row_stride} < cols {self.cols}")

    @property
    def n_tokens(self) -> int:
        return self.rows * self.cols

    def key_indices(self) -> torch.Tensor:
        """Key positions of this view's tokens in raster order, shape ``[rows * cols]``."""
        stride = self.row_stride or self.cols
        r = torch.arange(self.rows).unsqueeze(1) * stride
        c = torch.arange(self.cols).unsqueeze(0)
        return (self.offset + r + c).reshape(-1)


@dataclass(frozen=True)
class TokenGrid:
    """Every camera view's image tokens, in the order a-bar and pooled masks concatenate them."""

    views: tuple[ViewGrid, ...]

    def __post_init__(self) -> None:
        if not self.views:
            raise ValueError("TokenGrid needs at least one view")
        names = [v.camera for v in self.views]
        if len(set(names)) != len(names):
            raise ValueError(f"TokenGrid has duplicate camera names: {names}")
        idx = self.key_indices()
        if idx.unique().numel() != idx.numel():
            raise ValueError("TokenGrid views overlap in the key sequence")

    @property
    def n_tokens(self) -> int:
        return sum(v.n_tokens for v in self.views)

    @property
    def cameras(self) -> list[str]:
        return [v.camera for v in self.views]

    def key_indices(self) -> torch.Tensor:
        """Key positions of all image tokens, views concatenated, shape ``[n_tokens]``."""
        return torch.cat([v.key_indices() for v in self.views])

    def slices(self) -> list[slice]:
        """Where each view's tokens sit inside a concatenated ``[..., n_tokens]`` tensor."""
        out, start = [], 0
        for v in self.views:
            out.append(slice(start, start + v.n_tokens))
            start += v.n_tokens
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_tokens": self.n_tokens,
            "views": [
                {
                    "camera": v.camera,
                    "offset": v.offset,
                    "rows": v.rows,
                    "cols": v.cols,
                    "row_stride": v.row_stride or v.cols,
                    "fit": {
                        "target_height": v.fit.target_height,
                        "target_width": v.fit.target_width,
                        "resize": v.fit.resize,
                        "pad": v.fit.pad,
                    },
                }
                for v in self.views
            ],
        }


@dataclass
class AdapterOutput:
    """What one training forward pass gives the trainer.

    - ``action_loss``: the policy's own scalar training loss (graph kept).
    - ``attention``: a-bar, ``[B, n_tokens]``, the mean over trainable layers, heads and action-query rows of
      the attention probabilities on image-token keys (graph kept). ``None`` when capture was off.
    - ``layer_attention``: optional ``[n_layers, B, n_tokens]`` before the layer mean, for the
      per-layer-then-average loss variant.
    - ``info``: plain Python numbers for logging.
    """

    action_loss: torch.Tensor
    attention: torch.Tensor | None
    grid: TokenGrid
    layer_attention: torch.Tensor | None = None
    info: dict[str, float] = field(default_factory=dict)


class AdapterInfo(BaseModel):
    """What ``describe()`` returns: the typed card ``afp adapters info`` prints and callers branch on.

    Callers never special-case an adapter by name; they read capabilities here (``checkpoint_format``,
    ``loader``). Fields that need a built policy (``trained_layers``, ``cameras``...) are ``None`` without one.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    protocol_version: int = PROTOCOL_VERSION
    policy_class: str = Field(description="the wrapped policy class, e.g. lerobot.policies.act.ACTPolicy")
    attention: str = Field(description="where attention is read (module, attention kind)")
    query_rows: str = Field(description="which query rows a-bar averages (action tokens, prefix...)")
    layers: str = Field(description="which layers are counted, as a rule")
    image_fit: str = Field("", description="how camera images are resized/padded before patching")
    checkpoint_format: str = Field(description="format save_policy writes: lerobot | openvla | motus | ...")
    loader: str | None = Field(None, description="'module:callable' that loads a saved folder")
    loader_needs_afp: bool = Field(False, description="True when the loader is afp's own code, not the host's")
    tiny: bool | None = Field(None, description="True when the policy is an offline tiny build")
    trained_layers: list[int] | None = None
    cameras: list[str] | None = None
    tokens_per_camera: dict[str, str] | None = None
    trainable_parameters: int | None = None
    extra: dict[str, Any] = Field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


@runtime_checkable
class PolicyAdapter(Protocol):
    """What afp needs from a policy family. Implementations live in plugins (entry-point group ``afp``).

    ``batch`` is whatever :meth:`collate`/the policy's preprocessing produced; afp never looks inside it
    except through the adapter. Masks travel separately (see :func:`afp.pool_mask_to_grid`).
    """

    name: str

    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        """Make a freshly initialised policy for a dataset's features (config overrides applied)."""
        ...

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """Load a pretrained policy from a local folder or hub id, the way the policy's users do."""
        ...

    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        """Named parameters that fine-tuning updates (following the policy's own freezing flags)."""
        ...

    def camera_keys(self, policy: nn.Module) -> list[str]:
        """Dataset keys of the cameras the policy sees, in TokenGrid order."""
        ...

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        """The TokenGrid for this (preprocessed) batch."""
        ...

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        """Neighbouring frames a training sample needs (e.g. the action chunk), as LeRobot delta timestamps."""
        ...

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        """Apply the policy's own preprocessing (normalisation, tokenisation, device moves)."""
        ...

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        """One training forward pass; with ``capture`` the image attention is recorded (context-managed)."""
        ...

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager["AttentionRecord"]:
        """Record a-bar of the policy's forward passes run inside the block (protocol v2).

        ``with adapter.attention_capture(policy, batch) as rec: loss, info = policy.forward(batch)``; then
        ``rec.attention`` is ``[B, N_img]``. Every hook or patch is gone when the block exits, also on error.
        ``reference=True`` also keeps a float64 reference from the full probabilities (contract tests).
        """
        ...

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """Save in the policy's native format, so inference needs no afp."""
        ...

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        """The typed :class:`AdapterInfo` (a plain dict is accepted from protocol-v1 adapters)."""
        ...


def adapter_info(adapter: Any, policy: nn.Module | None = None) -> AdapterInfo:
    """``adapter.describe(policy)`` as an :class:`AdapterInfo`, also for protocol-v1 adapters that return a dict."""
    d = adapter.describe(policy)
    if isinstance(d, AdapterInfo):
        return d
    if not isinstance(d, Mapping):
        raise TypeError(f"{type(adapter).__name__}.describe() must return AdapterInfo, got {type(d).__name__}")
    known = set(AdapterInfo.model_fields)
    fields = {k: v for k, v in d.items() if k in known}
    fields.setdefault("name", getattr(adapter, "name", type(adapter).__name__))
    fields.setdefault("protocol_version", int(getattr(adapter, "protocol_version", 1)))
    fields.setdefault("policy_class", str(d.get("policy", "unknown")))
    for key in ("attention", "query_rows", "layers"):
        fields.setdefault(key, "not described (protocol v1 adapter)")
    fields.setdefault("checkpoint_format", "unknown")
    fields["extra"] = {**{k: v for k, v in d.items() if k not in known}, **dict(fields.get("extra") or {})}
    from pydantic import ValidationError

    for _ in range(len(known)):
        try:
            return AdapterInfo(**fields)
        except ValidationError as e:
            # A v1 dict may use a known name with another meaning (``tiny`` as a hint string): keep it in extra.
            bad = {str(err["loc"][0]) for err in e.errors() if err["loc"]} - {"name", "extra"}
            if not bad:
                raise
            for key in bad:
                fields["extra"][key] = fields.pop(key)
            for key in ("attention", "query_rows", "layers", "policy_class", "checkpoint_format"):
                fields.setdefault(key, "not described (protocol v1 adapter)")
    return AdapterInfo(**fields)


def check_attention(attention: torch.Tensor, grid: TokenGrid, batch_size: int | None = None) -> None:
    """Validate an adapter's a-bar against its grid, with an error that says what was expected."""
    if attention.dim() != 2:
        raise ValueError(f"attention must be [B, n_tokens], got shape {tuple(attention.shape)}")
    if attention.shape[1] != grid.n_tokens:
        raise ValueError(
            f"attention has {attention.shape[1]} image tokens but the TokenGrid describes {grid.n_tokens} "
            f"({', '.join(f'{v.camera}: {v.rows}x{v.cols}' for v in grid.views)})"
        )
    if batch_size is not None and attention.shape[0] != batch_size:
        raise ValueError(f"attention batch {attention.shape[0]} != expected {batch_size}")


def named_trainable(module: nn.Module, names: Sequence[str] | None = None) -> list[tuple[str, nn.Parameter]]:
    """Helper for adapters: the ``requires_grad`` parameters of a module (optionally restricted by prefix)."""
    out = []
    for n, p in module.named_parameters():
        if not p.requires_grad:
            continue
        if names is None or any(n.startswith(prefix) for prefix in names):
            out.append((n, p))
    return out
