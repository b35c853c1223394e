"""AFP's task-conditioned mask predictor: model, training, batch prediction.

Heavy modules (torchvision, transformers, lerobot) are imported only inside functions; the names below
are loaded lazily so ``import afp.masker`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "MaskerConfig": "afp.masker.config",
    "TrainConfig": "afp.masker.config",
    "preset": "afp.masker.config",
    "load_train_config": "afp.masker.config",
    "AFPMasker": "afp.masker.model",
    "train": "afp.masker.train",
    "load_masker": "afp.masker.checkpoint",
    "save_checkpoint": "afp.masker.checkpoint",
    "MaskerCheckpointError": "afp.masker.checkpoint",
    "MaskPredictor": "afp.masker.predict",
    "predict_dataset": "afp.masker.predict",
    "write_masks_into_dataset": "afp.masker.predict",
    "show_episode": "afp.masker.overlay",
    "build_text_encoder": "afp.masker.text",
    "read_source": "afp.masker.sources",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'afp.masker' has no attribute {name!r}")
