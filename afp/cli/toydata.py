"""``afp toydata``: write the built-in two-camera toy dataset (LeRobot v3 + relevance masks)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from afp.cli.options import SeedOpt, out_option


def toydata_cmd(
    out: Annotated[Path, out_option("New folder for the dataset.")],
    episodes: Annotated[int, typer.Option(help="Episodes.")] = 8,
    frames: Annotated[int, typer.Option(help="Frames per episode.")] = 20,
    size: Annotated[int, typer.Option(help="Image size in pixels (square).")] = 64,
    distractor_prob: Annotated[float, typer.Option(help="Probability of a distractor per episode.")] = 0.5,
    masks: Annotated[str, typer.Option(help="Where masks go: feature, store or both.")] = "both",
    seed: SeedOpt = 0,
) -> None:
    """A 2-D reaching task seen by a top and a wrist camera, with target+robot relevance masks."""
    from afp.toydata import ToySpec, build_toy_dataset, toy_summary

    spec = ToySpec(episodes=episodes, frames=frames, size=size, distractor_prob=distractor_prob, seed=seed, masks=masks)
    root = build_toy_dataset(out, spec)
    typer.echo(f"wrote {root}: {toy_summary(spec)}")


def register(app: typer.Typer) -> None:
    app.command("toydata")(toydata_cmd)
