"""``afp diagnose``: Soft-IoU/EMD of policies' attention against relevance masks, ID vs OOD, with overlays."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.options import AdapterOpt, dataset_option, out_option, seed_option


def _pairs(items: list[str], what: str) -> dict[str, str]:
    from afp.diagnose import DiagnoseError

    out: dict[str, str] = {}
    for i, item in enumerate(items):
        label, sep, value = item.partition("=")
        if not sep:
            label, value = (Path(item).name or f"{what}{i}"), item
        if label in out:
            raise DiagnoseError(f"duplicate {what} label {label!r}: give each {what} its own LABEL=...")
        out[label] = value
    return out


def diagnose_cmd(
    adapter: AdapterOpt,
    policy: Annotated[list[str], typer.Option("--policy", "-p", help="LABEL=DIR of a saved policy; repeat to compare.")],
    data: Annotated[list[str], dataset_option(
        "SETTING=DATASET or SETTING=sim:TASK[:EPISODES[:SIZE[:SEED]]] (e.g. ood=sim:lift_cue); repeatable.", "--data")],
    out: Annotated[Path, out_option("Folder for report.json and overlays.png.")],
    masks: Annotated[Optional[str], typer.Option(help="Mask store, 'feature' or 'auto' (the dataset's own store).")] = "auto",
    frames: Annotated[int, typer.Option(help="Frames scored per setting (seeded sample).")] = 64,
    seed: Annotated[int, seed_option("Seed of the frame sample.")] = 0,
    batch_size: Annotated[int, typer.Option(help="Batch size.")] = 8,
) -> None:
    """Where does each policy look, and how well does it act open-loop? Soft-IoU, EMD, attention on the cue
    and distractors, open-loop action error (mean, 95% interval over episodes) per setting, plus overlays."""
    from rich.console import Console
    from rich.table import Table

    from afp.diagnose.run import TABLE_COLUMNS, diagnose, format_table
    from afp.diagnose.sim_source import is_sim_spec, materialise, parse_sim_spec

    console = Console(soft_wrap=True)
    datasets = _pairs(data, "data")
    policies = _pairs(policy, "policy")
    for label, value in list(datasets.items()):
        if is_sim_spec(value):
            console.print(f"collecting {label} frames from the simulator ({value}) ...")
            datasets[label] = materialise(parse_sim_spec(label, value), out / "sim_data")
    report = diagnose(adapter, policies, datasets, out, masks=masks, frames=frames, seed=seed,
                      batch_size=batch_size, log=lambda m: console.print(m))
    for which, title in (("grounding", "grounding"), ("behaviour", "behaviour (open-loop)")):
        table = Table(title=f"{title} diagnosis ({adapter}), mean [95% interval over episodes]")
        for col in TABLE_COLUMNS[which]:
            table.add_column(col)
        for row in format_table(report, which):
            table.add_row(*row)
        console.print(table)
    console.print(f"report: {out / 'report.json'}   overlays: {out / 'overlays.png'}")


def register(app: typer.Typer) -> None:
    app.command("diagnose")(diagnose_cmd)
