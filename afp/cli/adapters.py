"""``afp adapters list|info``: what is installed, whether it loads, and how it reads attention."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from afp.cli.errors import AfpTyper
from afp.cli.options import JsonOpt

app = AfpTyper(help="List and describe policy adapters (built-in and third-party plugins).", no_args_is_help=True)

_STATUS_STYLE = {"ok": "green", "unavailable": "yellow", "failed": "red"}


@app.command("list")
def list_cmd(json_out: JsonOpt = False) -> None:
    """Every registered adapter with its status, source, version and the extra it needs."""
    from afp.plugins import adapter_specs

    specs = adapter_specs()
    if json_out:
        typer.echo(json.dumps([s.to_dict() for s in specs], indent=2))
        return
    table = Table(title="afp adapters")
    for col in ("name", "status", "source", "version", "extra", "description / error"):
        table.add_column(col, overflow="fold")
    for s in specs:
        style = _STATUS_STYLE.get(s.status, "")
        detail = s.error if s.status != "ok" else (s.description or "")
        table.add_row(s.name, f"[{style}]{s.status}[/{style}]", s.source, s.version, s.extra or "-", detail or "")
    Console().print(table)


@app.command("info")
def info_cmd(
    name: Annotated[str, typer.Argument(help="Adapter name, e.g. act, smolvla, pi05, openvla.")],
    json_out: JsonOpt = False,
) -> None:
    """Token grid, trainable layers and where attention is read, for one adapter."""
    from afp.plugins import get_adapter, get_spec

    spec = get_spec(name)
    adapter = get_adapter(name)
    desc = {"name": spec.name, "source": spec.source, "version": spec.version, "extra": spec.extra, **adapter.describe()}
    if json_out:
        typer.echo(json.dumps(desc, indent=2, default=str))
        return
    console = Console()
    for key, value in desc.items():
        if isinstance(value, (dict, list)):
            value = json.dumps(value, indent=2, default=str)
        console.print(f"[bold]{key}[/bold]: {value}")
