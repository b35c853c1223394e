"""``afp masker ...``: train the task-conditioned mask predictor."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.errors import AfpTyper
from afp.cli.options import ConfigOpt, OptionalDeviceOpt, dataset_option, out_option, seed_option, set_option
from afp.errors import UserError

app = AfpTyper(
    help="Train AFP's task-conditioned mask predictor (MobileNetV3 + deformable transformer + FiLM).",
    no_args_is_help=True,
)


@app.callback()
def _group() -> None:
    """Train AFP's task-conditioned mask predictor (a group, so more commands can join ``train``)."""


@app.command("train")
def train_cmd(
    data: Annotated[Optional[str], dataset_option("Paper-layout folder or LeRobot v3 dataset with masks.", "--data")] = None,
    out: Annotated[Optional[Path], out_option("Run folder (checkpoints, log.jsonl, curves.png).")] = None,
    config: ConfigOpt = None,
    preset: Annotated[Optional[str], typer.Option("--preset", help="Model sizes: reference (paper) or small (CPU).")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Training epochs.")] = None,
    max_steps: Annotated[Optional[int], typer.Option("--max-steps", help="Stop after this many optimiser steps.")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Clips per batch.")] = None,
    text_encoder: Annotated[Optional[str], typer.Option("--text-encoder", help="minilm (offline default), clip, or hashing (tests only).")] = None,
    device: OptionalDeviceOpt = None,
    seed: Annotated[Optional[int], seed_option("Seed for init, clip sampling and order.")] = None,
    set_: Annotated[Optional[list[str]], set_option("Override a field: model.d_model=128, data.short_side=160.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its latest checkpoint.")] = False,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar.")] = False,
) -> None:
    """Train the masker on (frames, instruction, continuous mask) data.

    Example: afp masker train --dataset data/afp_dataset --out runs/masker --preset small --set data.short_side=160
    """
    from rich.console import Console

    from afp.masker.config import load_train_config

    console = Console(stderr=True, soft_wrap=True)
    if resume and out is None:
        raise UserError("--resume needs --out (the run folder to continue)")
    saved = out / "config.yaml" if (resume and out is not None and config is None) else None
    fields = {"preset": preset, "epochs": epochs, "max_steps": max_steps, "batch_size": batch_size, "device": device,
              "seed": seed, "out_dir": str(out) if out else None}
    if data is not None:
        fields["data"] = {"root": data}
    if text_encoder is not None:
        fields["model"] = {"text_encoder": text_encoder}
    if no_progress:
        fields["progress"] = False
    cfg = load_train_config(config or (saved if saved and saved.exists() else None), set_ or [], **fields)
    if cfg.data.root is None:
        raise UserError("no training data: pass --dataset DIR or set data.root in the config")
    from afp.masker.train import train

    result = train(cfg, resume=resume, console=console)
    if result.val and "soft_iou" in result.val:
        console.print(f"final validation: Soft-IoU {result.val['soft_iou']:.3f}, MAE {result.val['mae']:.4f}")
