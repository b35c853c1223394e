"""Running a staged, resumable pipeline from the CLI (``afp demo``, ``afp study``): one way to log and to stop."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import typer


def run_staged(name: str, run: Callable[..., dict[str, Any]], cfg: Any, out: Path, *, fresh: bool, console: Any,
               err: Any) -> dict[str, Any]:
    """``run(cfg, out, fresh=..., log=...)`` with ``name``-tagged progress lines; Ctrl-C exits 130 saying how to resume."""
    try:
        return run(cfg, out, fresh=fresh, log=lambda m: console.print(f"[bold cyan]{name}[/] {m}", highlight=False))
    except KeyboardInterrupt:
        err.print(f"interrupted; finished stages are kept in {out}. Run the same command again to resume.")
        raise typer.Exit(130)
