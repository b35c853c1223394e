"""``afp adapters list|info|check``: what is installed, how it reads attention, and whether it meets the contract."""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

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


def _load(name: str) -> tuple[Any, Any]:
    """The spec and the built adapter, or a one-line error and exit code 2 (unknown or unavailable)."""
    from afp.plugins import get_adapter, get_spec

    try:
        spec = get_spec(name)
        return spec, get_adapter(name)
    except Exception as e:  # noqa: BLE001 - unknown, unavailable or failing to build: the user must act
        message = " ".join(str(e).split()) if str(e) else type(e).__name__
        typer.echo(f"error: {message}", err=True)
        raise typer.Exit(2) from e


@app.command("info")
def info_cmd(
    name: Annotated[str, typer.Argument(help="Adapter name, e.g. act, smolvla, pi05, openvla.")],
    json_out: JsonOpt = False,
) -> None:
    """The adapter's typed AdapterInfo: where attention is read, query rows, layers, checkpoint format, loader."""
    from afp.protocol import adapter_info

    spec, adapter = _load(name)
    try:
        info = adapter_info(adapter)
    except Exception as e:  # noqa: BLE001 - the adapter's describe() is broken: say so in one line
        typer.echo(f"error: adapter {spec.name!r}: describe() does not give a valid AdapterInfo: "
                   f"{' '.join(str(e).split())}", err=True)
        raise typer.Exit(1) from e
    if json_out:
        typer.echo(json.dumps(info.to_dict(), indent=2))
        return
    console = Console()
    console.print(f"[bold]{info.name}[/bold] ({spec.source} {spec.version}, extra: {spec.extra or '-'})")
    for key, value in info.to_dict().items():
        if key == "name" or value is None or value == {}:
            continue
        if isinstance(value, (dict, list)):
            value = json.dumps(value, default=str)
        console.print(Text.assemble((f"{key}: ", "bold"), str(value)))


@app.command("check")
def check_cmd(
    name: Annotated[str, typer.Argument(help="Adapter name (built-in or from an installed plugin).")],
    json_out: JsonOpt = False,
    only: Annotated[list[str] | None, typer.Option("--check", help="Run only this check (repeatable).")] = None,
    workdir: Annotated[Path | None, typer.Option(
        "--workdir", help="Keep the tiny case here (default: a temporary folder).")] = None,
) -> None:
    """Run afp's adapter contract suite on the adapter's tiny build: exit 0 when every check passes, 1 otherwise."""
    from afp.testing.contract import CHECKS, describe_check, run_contract

    unknown = [c for c in only or () if c not in CHECKS]
    if unknown:
        typer.echo(f"error: unknown check {unknown[0]!r}; checks: {', '.join(CHECKS)}", err=True)
        raise typer.Exit(2)
    spec, adapter = _load(name)
    with contextlib.ExitStack() as stack:
        root = workdir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="afp-check-")))
        if json_out:
            with contextlib.redirect_stdout(sys.stderr):  # progress and warnings stay off the JSON
                results = run_contract(adapter, root, only)
        else:
            with Console(stderr=True).status(f"checking {spec.name} on its tiny build..."):
                results = run_contract(adapter, root, only)
    passed = all(r.passed for r in results)
    if json_out:
        typer.echo(json.dumps({"adapter": spec.name, "passed": passed, "checks": [r.to_dict() for r in results]},
                              indent=2))
    else:
        table = Table(title=f"afp contract: {spec.name}")
        for col in ("check", "result", "seconds", "what / why"):
            table.add_column(col, overflow="fold")
        for r in results:
            mark = "[green]pass[/green]" if r.passed else "[red]FAIL[/red]"
            detail = Text(r.detail, style="red") if not r.passed else Text.assemble(
                describe_check(r.check), "\n", (r.detail, "dim"))
            table.add_row(r.check, mark, f"{r.seconds:.1f}", detail)
        Console().print(table)
        n_fail = sum(not r.passed for r in results)
        typer.echo(f"{spec.name}: {len(results) - n_fail}/{len(results)} checks passed")
    if not passed:
        raise typer.Exit(1)
