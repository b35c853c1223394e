"""Where a fine-tuning run's log rows go besides ``log.jsonl``: TensorBoard and Weights & Biases (rank 0 only).

Long runs are watched with the tools users already have open. TensorBoard event files are written by
torch's own ``torch.utils.tensorboard.SummaryWriter`` into ``<output_dir>/tensorboard`` (on by default
when the ``tensorboard`` package is installed: ``pip install 'afp[log]'``); W&B only when asked for
(``--set log.wandb=true``), since it needs an account or ``WANDB_MODE=offline``. A resumed run drops the
TensorBoard events after its checkpoint's step (``purge_step``) and continues the same W&B run (its id
is kept in ``<output_dir>/wandb_run_id``), so both show one unbroken curve.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from afp.atomic import atomic_write_text
from afp.config import ConfigError, LogConfig

TB_DIR = "tensorboard"
WANDB_ID_FILE = "wandb_run_id"


class LogSetupError(ConfigError):
    """A logger that the config asks for cannot be used (its package is not installed)."""


def _installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def tensorboard_enabled(cfg: LogConfig) -> bool:
    """``log.tensorboard``: ``auto`` = when the package is installed; ``true`` without it is an error."""
    if cfg.tensorboard == "auto":
        return _installed("tensorboard")
    if cfg.tensorboard and not _installed("tensorboard"):
        raise LogSetupError("log.tensorboard=true but the tensorboard package is not installed: "
                            "pip install 'afp[log]' (or pip install tensorboard), or --set log.tensorboard=false")
    return bool(cfg.tensorboard)


def check_loggers(cfg: LogConfig) -> None:
    """Refuse, before anything is written, a logger the config asks for whose package is missing."""
    tensorboard_enabled(cfg)
    if cfg.wandb and not _installed("wandb"):
        raise LogSetupError("log.wandb=true but wandb is not installed: pip install wandb "
                            "(set WANDB_MODE=offline to log without an account), or drop log.wandb")


class RunLoggers:
    """The run's scalar sinks besides the JSONL log; every method is a no-op for what is switched off."""

    def __init__(self, cfg: LogConfig, out: Path, *, start: int, run_config: dict[str, Any], name: str) -> None:
        self.tb: Any = None
        self.wandb: Any = None
        check_loggers(cfg)
        if tensorboard_enabled(cfg):
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: events at or after the first step this run makes are from an abandoned attempt
            # (a resume redoes the steps after its checkpoint; a fresh run, all of them).
            self.tb = SummaryWriter(log_dir=str(out / TB_DIR), purge_step=start + 1)
        if cfg.wandb:
            import wandb

            id_file = out / WANDB_ID_FILE
            run_id = id_file.read_text().strip() if start and id_file.exists() else wandb.util.generate_id()
            self.wandb = wandb.init(project=cfg.project, name=cfg.run_name or name, id=run_id, resume="allow",
                                    dir=str(out), config=run_config)
            atomic_write_text(id_file, run_id)

    @property
    def active(self) -> list[str]:
        return [n for n, w in (("tensorboard", self.tb), ("wandb", self.wandb)) if w is not None]

    def scalars(self, row: dict[str, Any]) -> None:
        """One log row (``step`` plus numbers) as scalars ``train/<key>`` at that step."""
        step = int(row["step"])
        values = {f"train/{k}": float(v) for k, v in row.items()
                  if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool)}
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None
        if self.wandb is not None:
            self.wandb.finish()
            self.wandb = None
