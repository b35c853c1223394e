"""``afp diagnose``: Soft-IoU/EMD of policies' attention against relevance masks, ID vs OOD, with overlays."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for i, item in enumerate(items):
        label, sep, value = item.partition("=")
        if not sep:
            label, value = (Path(item).name or f"{what}{i}"), item
        if label in out:
            raise ValueError(f"duplicate {what} label {label!r}")
        out[label] = value
    return out


def diagnose_cmd(
    adapter: Annotated[str, typer.Option("--adapter", "-a", help="Adapter of the policies.")],
    policy: Annotated[list[str], typer.Option("--policy", "-p", help="LABEL=DIR of a saved policy; repeat to compare.")],
    data: Annotated[list[str], typer.Option("--data", help="SETTING=DATASET or SETTING=sim:TASK[:EPISODES[:SIZE[:SEED]]] (e.g. ood=sim:lift_cue); repeatable.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for report.json and overlays.png.")],
    masks: Annotated[Optional[str], typer.Option(help="Mask store, 'feature' or 'auto' (the dataset's own store).")] = "auto",
    frames: Annotated[int, typer.Option(help="Frames scored per setting (seeded sample).")] = 64,
    seed: Annotated[int, typer.Option(help="Seed of the frame sample.")] = 0,
    batch_size: Annotated[int, typer.Option(help="Batch size.")] = 8,
) -> None:
    """Where does each policy look? Soft-IoU and EMD (mean, 95% CI) per setting, plus overlay PNGs."""
    from rich.console import Console
    from rich.table import Table

    from afp.data import DatasetError
    from afp.diagnose.run import diagnose, format_table
    from afp.plugins import AdapterUnavailableError, UnknownAdapterError

    from afp.diagnose.sim_source import is_sim_spec, materialise, parse_sim_spec
    from afp.extras import MissingExtraError
    from afp.sim.collect import CollectError

    console = Console(soft_wrap=True)
    try:
        datasets = _pairs(data, "data")
        for label, value in list(datasets.items()):
            if is_sim_spec(value):
                console.print(f"collecting {label} frames from the simulator ({value}) ...")
                datasets[label] = materialise(parse_sim_spec(label, value), out / "sim_data")
    except (ValueError, KeyError, CollectError, MissingExtraError) as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(2 if isinstance(e, KeyError) else 1) from e
    try:
        report = diagnose(adapter, _pairs(policy, "policy"), datasets, out, masks=masks, frames=frames,
                          seed=seed, batch_size=batch_size, log=lambda m: console.print(m))
    except UnknownAdapterError as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(2) from e
    except (AdapterUnavailableError, DatasetError, ValueError, FileNotFoundError) as e:
        console.print(f"[red]error: {e}[/red]")
        raise typer.Exit(1) from e
    table = Table(title=f"grounding diagnosis ({adapter})")
    for col in ("policy", "setting", "Soft-IoU [95% CI]", "EMD [95% CI]", "frames"):
        table.add_column(col)
    for row in format_table(report):
        table.add_row(*row)
    console.print(table)
    console.print(f"report: {out / 'report.json'}   overlays: {out / 'overlays.png'}")


def register(app: typer.Typer) -> None:
    app.command("diagnose")(diagnose_cmd)
