"""``afp finetune``: fine-tune any registered adapter's policy with the AFP loss and PCGrad."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.options import (
    ConfigOpt,
    OptionalAdapterOpt,
    OptionalDatasetOpt,
    OptionalDeviceOpt,
    out_option,
    seed_option,
    set_option,
)


def finetune_cmd(
    adapter: OptionalAdapterOpt = None,
    dataset: OptionalDatasetOpt = None,
    masks: Annotated[Optional[str], typer.Option("--masks", help="Mask store path, 'feature', 'none' or 'auto'.")] = None,
    config: ConfigOpt = None,
    output_dir: Annotated[Optional[Path], out_option("Run folder (checkpoints, logs, policy).", "--output-dir")] = None,
    pretrained: Annotated[Optional[str], typer.Option("--pretrained", help="Pretrained policy folder or hub id.")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", help="Total optimisation steps.")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Batch size of one forward pass, over all processes together.")] = None,
    seed: Annotated[Optional[int], seed_option("Random seed (data order, init, dropout).")] = None,
    device: OptionalDeviceOpt = None,
    set_: Annotated[Optional[list[str]], set_option("Override any field: afp.lam=0.5, policy.dim_model=64.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the output dir's latest checkpoint.")] = False,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar (logs only).")] = False,
) -> None:
    """Fine-tune a policy: action loss + lambda * AFP grounding loss, combined by one-sided PCGrad.

    Example: afp finetune --adapter act --dataset data/toy --steps 500 --set afp.lam=0.5
    """
    from rich.console import Console
    from rich.syntax import Syntax

    from afp.config import load_config
    from afp.trainer import finetune

    console = Console(stderr=True, soft_wrap=True)
    options = {"adapter": adapter, "dataset": dataset, "masks": masks, "output_dir": str(output_dir) if output_dir else None,
               "pretrained": pretrained, "steps": steps, "batch_size": batch_size, "seed": seed, "device": device}
    saved = (output_dir / "config.yaml") if (resume and output_dir and config is None) else None
    cfg = load_config(config or (saved if saved and saved.exists() else None), options=options, sets=set_ or [])
    if os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 alone prints (and logs)
        console.print("[bold]configuration[/bold]")
        console.print(Syntax(cfg.to_yaml(), "yaml"))
    result = finetune(cfg, resume=resume, progress=not no_progress, log=lambda m: console.print(m))
    if result.interrupted:
        raise typer.Exit(130)


def register(app: typer.Typer) -> None:
    app.command("finetune")(finetune_cmd)
