"""Contract strings shared by afp, its adapters and the LeRobot datasets it reads and writes.

These names are part of afp's public contract: datasets written by ``afp toydata``, ``afp sim collect`` and
``afp masks predict --write-dataset`` carry them, and third-party adapters and plugins match on them. They
are spelt out once here so a change is one edit (and a visible one in review), not a search through the tree.
"""

from __future__ import annotations

__all__ = [
    "IMAGE_PREFIX",
    "MASK_PREFIX",
    "MASK_STORE_DIRNAME",
    "camera_short_name",
    "image_feature_key",
    "is_image_key",
    "is_mask_key",
    "mask_feature_key",
]

#: LeRobot's prefix of camera features: ``observation.images.<camera>``.
IMAGE_PREFIX = "observation.images."
#: afp's prefix of relevance-mask features in a dataset: ``observation.afp_mask.<camera>`` (float32, ``[1, H, W]``).
MASK_PREFIX = "observation.afp_mask."
#: Folder name of a dataset's own mask store: ``<dataset root>/afp_masks``.
MASK_STORE_DIRNAME = "afp_masks"


def camera_short_name(key: str) -> str:
    """``observation.images.top`` -> ``top``; a bare camera name is returned unchanged."""
    return key.rsplit(".", 1)[-1]


def image_feature_key(camera: str) -> str:
    """The dataset feature of a camera's frames: ``top`` -> ``observation.images.top``; a full key is kept as is."""
    return camera if camera.startswith("observation.") else IMAGE_PREFIX + camera


def mask_feature_key(camera: str) -> str:
    """The dataset feature of a camera's mask: ``observation.images.top`` or ``top`` -> ``observation.afp_mask.top``."""
    return MASK_PREFIX + camera_short_name(camera)


def is_image_key(key: str) -> bool:
    """True for a camera feature (``observation.images.*``)."""
    return key.startswith(IMAGE_PREFIX)


def is_mask_key(key: str) -> bool:
    """True for an afp mask feature (``observation.afp_mask.*``), which is never a policy input."""
    return key.startswith(MASK_PREFIX)
