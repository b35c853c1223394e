"""``afp demo``: the README's main job — the whole AFP loop on a simulated task, direct vs AFP, in one report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.options import out_option, set_option
from afp.cli.staged import run_staged
from afp.errors import UserError


def demo_cmd(
    quick: Annotated[bool, typer.Option("--quick", help="Tiny everything (~3 min): checks the pipeline, not the science. Same as --preset quick.")] = False,
    preset: Annotated[Optional[str], typer.Option("--preset", help="quick, full (the default), long (3 training seeds, 30 rollouts per cell, 700 steps as full; about 3 h of single-thread stage time, estimated, not yet timed) or gpu (10k-step fine-tunes handed to a CUDA device with scripts/gpu_demo.py; the rest runs here).")] = None,
    out: Annotated[Optional[Path], out_option("Output folder (default runs/demo, runs/demo_quick or runs/demo_long).")] = None,
    masks: Annotated[str, typer.Option("--masks", help="predicted (masker, the full AFP loop) or gt (ground truth, to compare).")] = "predicted",
    set_: Annotated[Optional[list[str]], set_option("Override a demo field: policy.lam=3, eval.episodes=20.")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="Delete --out first instead of resuming the stages finished there.")] = False,
) -> None:
    """Scripted demos -> masker -> ACT fine-tuned direct and with AFP -> diagnosis + rollouts -> report.html.

    Re-running the same command resumes: finished stages are reused, an interrupted fine-tune continues
    from its last checkpoint.
    """
    from rich.console import Console
    from rich.table import Table

    from afp.config import parse_set
    from afp.demo.config import demo_config

    console = Console(soft_wrap=True)
    err = Console(stderr=True, soft_wrap=True)
    if masks not in ("predicted", "gt"):
        raise UserError(f"--masks must be 'predicted' or 'gt', got {masks!r}")
    overrides = parse_set(set_ or [])
    overrides["masks"] = masks
    cfg = demo_config(quick, overrides, preset=preset)
    out = out or Path("runs") / ("demo" if cfg.preset == "full" else f"demo_{cfg.preset}")

    from afp.demo.pipeline import run_demo

    result = run_staged("demo", run_demo, cfg, out, fresh=fresh, console=console, err=err)
    if "seeds" in result:
        from afp.demo.seeds import seed_rows

        sec = result["seeds"]
        table = Table(title=f"afp demo ({cfg.preset}): direct vs AFP on {cfg.data.task} across training seeds "
                            f"{sec['training_seeds']}, mean [95% t-interval over seeds]")
        rows = seed_rows(sec)
        for col in rows[0]:
            table.add_column(col)
        for r in rows:
            table.add_row(*r.values())
        console.print(table)
        console.print("per-seed headlines (95% intervals over held-out episodes): see the report", highlight=False)
    else:
        rows = result["headline"]
        table = Table(title=f"afp demo ({cfg.preset}): direct vs AFP on {cfg.data.task}, 95% intervals")
        table.add_column("metric")
        for r in rows:
            table.add_column(r["policy"])
        for metric in list(rows[0])[1:]:
            table.add_row(metric, *(r[metric] for r in rows))
        console.print(table)
    for v in result["verdicts"]:
        console.print(f"- {v}", highlight=False)
    console.print(f"stages took {result['stages_total_seconds'] / 60:.1f} min in all; report: {out / 'report.html'} (JSON: {out / 'report.json'})")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo_cmd)
