"""``afp masks ...``: predict relevance masks for a dataset with a trained masker, and look at them."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.errors import AfpTyper
from afp.cli.options import DatasetOpt, DeviceOpt, dataset_option, out_option
from afp.errors import UserError

app = AfpTyper(
    help="Write masks for a LeRobot dataset with a trained masker (a mask store), and show them.",
    no_args_is_help=True,
)


@app.command("predict")
def predict_cmd(
    model: Annotated[Path, typer.Option("--model", "-m", help="Masker checkpoint folder (or a run folder: its latest).")],
    dataset: DatasetOpt,
    out: Annotated[Optional[Path], out_option("Mask store to write (default <dataset>/afp_masks).")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="T-frame windows per forward pass.")] = 8,
    short_side: Annotated[Optional[int], typer.Option("--short-side", help="Model input short side (default: as trained).")] = None,
    camera: Annotated[Optional[list[str]], typer.Option("--camera", help="Only these cameras (repeatable).")] = None,
    episode: Annotated[Optional[list[int]], typer.Option("--episode", help="Only these episodes (repeatable).")] = None,
    device: DeviceOpt = "cpu",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Redo episodes already in the store.")] = False,
    write_dataset: Annotated[Optional[Path], typer.Option("--write-dataset", help="Also write a dataset copy with the masks as features.")] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar.")] = False,
    shard: Annotated[Optional[str], typer.Option("--shard", help="I/N: only episodes with index % N == I; N runs may share one --out at once.")] = None,
) -> None:
    """Predict masks for every episode and camera; resumable (finished episodes are skipped).

    Example: afp masks predict --model runs/masker --dataset data/lift --out data/lift/afp_masks

    Sharded over 4 processes or machines (one shared --out), then checked:
    afp masks predict ... --shard 0/4   (and 1/4, 2/4, 3/4);   afp masks verify --store S --dataset D
    """
    from rich.console import Console

    from afp.masker.predict import parse_shard, predict_dataset, write_masks_into_dataset

    parts = parse_shard(shard) if shard is not None else None  # a bad value fails before anything loads
    if parts is not None and write_dataset is not None:
        raise UserError("--write-dataset needs every episode: run it once all shards are done, without --shard")
    if write_dataset is not None and write_dataset.exists():  # refuse now, not after hours of prediction
        from afp.errors import OutputExistsError

        raise OutputExistsError(f"{write_dataset} already exists; choose a new folder for --write-dataset")
    console = Console(stderr=True, soft_wrap=True)
    result = predict_dataset(model, dataset, out, cameras=camera, episodes=episode, batch_size=batch_size,
                             short_side=short_side, device=device, overwrite=overwrite,
                             progress=not no_progress, console=console, shard=parts)
    if write_dataset is not None:
        path = write_masks_into_dataset(dataset, result.store, write_dataset, progress=not no_progress)
        console.print(f"dataset copy with mask features: {path}")


@app.command("verify")
def verify_cmd(
    store: Annotated[Path, typer.Option("--store", "-s", help="Mask store.")],
    dataset: Annotated[Path, dataset_option("LeRobot v3 dataset the masks belong to.")],
    camera: Annotated[Optional[list[str]], typer.Option("--camera", help="Only these cameras (repeatable).")] = None,
) -> None:
    """Check that the store has an intact file, with every camera's frames, for every episode of the dataset.

    Exit code 0 when complete; 2 with the missing and damaged episodes named otherwise.
    """
    from afp.masker.predict import verify_store

    res = verify_store(store, dataset, cameras=camera)
    typer.echo(f"{res.store}: complete, {res.episodes} episodes, {res.frames} frames, cameras {res.cameras}")


@app.command("show")
def show_cmd(
    store: Annotated[Path, typer.Option("--store", "-s", help="Mask store.")],
    dataset: Annotated[Path, dataset_option("LeRobot v3 dataset the masks belong to.")],
    episode: Annotated[int, typer.Option("--episode", "-e", help="Episode index.")] = 0,
    out: Annotated[Optional[Path], out_option("PNG to write (default masks_episode_<N>.png).")] = None,
    frames: Annotated[int, typer.Option("--frames", help="Frames in the strip.")] = 8,
    gif: Annotated[bool, typer.Option("--gif/--no-gif", help="Also write an animated GIF beside the PNG.")] = True,
) -> None:
    """Overlay an episode's masks on its frames: a PNG strip (one row per camera) and a GIF.

    Example: afp masks show --store data/lift/afp_masks --dataset data/lift --episode 3
    """
    from rich.console import Console

    from afp.masker.overlay import show_episode

    console = Console(stderr=True, soft_wrap=True)
    target = out or Path(f"masks_episode_{episode:06d}.png")
    paths = show_episode(store, dataset, episode, target, n=frames, gif=gif)
    for p in paths:
        console.print(f"wrote {p}")
