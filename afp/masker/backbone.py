"""MobileNetV3-Large feature pyramid (torchvision, dilated last stage).

The mask head needs a fine stride-2 map; the deformable encoder works on strides 4, 8 and 16. With
``dilated=True`` the last stage keeps stride 16 (instead of 32) so small objects keep a few cells.
At width 1.0 the taps are ``features.1`` (16 ch, s2), ``features.3`` (24 ch, s4), ``features.6``
(40 ch, s8) and ``features.16`` (960 ch, s16).

ImageNet weights are used only when torchvision's file is already in the local torch hub cache:
nothing is downloaded, and :attr:`MobileNetV3Pyramid.weights_source` says which weights were used.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch import nn

log = logging.getLogger(__name__)

TAPS = {"s2": 1, "s4": 3, "s8": 6, "s16": 16}
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def cached_imagenet_weights() -> Path | None:
    """The path of torchvision's MobileNetV3-Large ImageNet file if it is in the local cache."""
    from torchvision.models import MobileNet_V3_Large_Weights

    hub = Path(torch.hub.get_dir()) / "checkpoints"
    for w in (MobileNet_V3_Large_Weights.IMAGENET1K_V2, MobileNet_V3_Large_Weights.IMAGENET1K_V1):
        p = hub / Path(w.url).name
        if p.is_file():
            return p
    return None


class MobileNetV3Pyramid(nn.Module):
    """Images in [0, 1] -> ``{"s2", "s4", "s8", "s16"}`` feature maps (ImageNet normalisation inside)."""

    def __init__(self, width_mult: float = 1.0, pretrained: bool = True) -> None:
        super().__init__()
        from torchvision.models import mobilenet_v3_large

        net = mobilenet_v3_large(weights=None, dilated=True, width_mult=width_mult)
        self.weights_source = "random init"
        if pretrained:
            path = cached_imagenet_weights() if width_mult == 1.0 else None
            if path is not None:
                state = torch.load(path, map_location="cpu", weights_only=True)
                net.load_state_dict(state)
                self.weights_source = f"ImageNet ({path.name})"
            elif width_mult != 1.0:
                self.weights_source = f"random init (no ImageNet weights for width {width_mult})"
            else:
                self.weights_source = "random init (ImageNet weights not in the local torch hub cache)"
        log.info("masker backbone: MobileNetV3-Large x%s, %s", width_mult, self.weights_source)
        self.features = net.features[: TAPS["s16"] + 1]
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        self.channels = self._probe_channels()

    def _probe_channels(self) -> dict[str, int]:
        out = {}
        for name, idx in TAPS.items():
            block = self.features[idx]
            out[name] = getattr(block, "out_channels", None) or [m for m in block.modules() if isinstance(m, nn.Conv2d)][-1].out_channels
        return out

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        x = (images - self.mean) / self.std
        feats: dict[str, torch.Tensor] = {}
        want = {v: k for k, v in TAPS.items()}
        for i, block in enumerate(self.features):
            x = block(x)
            if i in want:
                feats[want[i]] = x
        return feats
