"""``afp finetune``: fine-tune any registered adapter's policy with the AFP loss and PCGrad."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def finetune_cmd(
    adapter: Annotated[Optional[str], typer.Option("--adapter", "-a", help="Adapter name (see `afp adapters list`).")] = None,
    dataset: Annotated[Optional[str], typer.Option("--dataset", "-d", help="LeRobot v3 dataset folder or hub id.")] = None,
    masks: Annotated[Optional[str], typer.Option("--masks", help="Mask store path, 'feature', 'none' or 'auto'.")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="run.yaml with any FinetuneConfig fields.")] = None,
    output_dir: Annotated[Optional[Path], typer.Option("--output-dir", "-o", help="Run folder (checkpoints, logs, policy).")] = None,
    pretrained: Annotated[Optional[str], typer.Option("--pretrained", help="Pretrained policy folder or hub id.")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", help="Total optimisation steps.")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="Batch size.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Random seed (data order, init, dropout).")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda or mps.")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override any field: afp.lam=0.5, policy.dim_model=64.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the output dir's latest checkpoint.")] = False,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar (logs only).")] = False,
) -> None:
    """Fine-tune a policy: action loss + lambda * AFP grounding loss, combined by one-sided PCGrad.

    Example: afp finetune --adapter act --dataset data/toy --steps 500 --set afp.lam=0.5
    """
    from pydantic import ValidationError
    from rich.console import Console
    from rich.syntax import Syntax

    from afp.checkpoint import CheckpointError
    from afp.config import format_validation_error, load_config
    from afp.data import DatasetError
    from afp.extras import MissingExtraError
    from afp.plugins import AdapterUnavailableError, UnknownAdapterError
    from afp.trainer import TrainingError, finetune

    console = Console(stderr=True, soft_wrap=True)
    options = {"adapter": adapter, "dataset": dataset, "masks": masks, "output_dir": str(output_dir) if output_dir else None,
               "pretrained": pretrained, "steps": steps, "batch_size": batch_size, "seed": seed, "device": device}
    saved = (output_dir / "config.yaml") if (resume and output_dir and config is None) else None
    try:
        cfg = load_config(config or (saved if saved and saved.exists() else None), options=options, sets=set_ or [])
    except ValidationError as e:
        console.print(f"[red]{format_validation_error(e)}[/red]")
        raise typer.Exit(1) from e
    except (ValueError, FileNotFoundError) as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(1) from e
    console.print("[bold]configuration[/bold]")
    console.print(Syntax(cfg.to_yaml(), "yaml"))
    try:
        result = finetune(cfg, resume=resume, progress=not no_progress, log=lambda m: console.print(m))
    except UnknownAdapterError as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(2) from e
    except (AdapterUnavailableError, MissingExtraError, DatasetError, CheckpointError, TrainingError) as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(1) from e
    if result.interrupted:
        raise typer.Exit(130)


def register(app: typer.Typer) -> None:
    app.command("finetune")(finetune_cmd)
