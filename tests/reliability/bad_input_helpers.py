"""Shared checks of the bad-input campaign: one ``error:`` line, exit code 2, no traceback, output tree unchanged."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from typer.testing import CliRunner

from afp.cli.main import app
from afp.errors import USER_ERROR_EXIT_CODE

runner = CliRunner()

TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]


def sets(items: list[str]) -> list[str]:
    return sum([["--set", s] for s in items], [])


def tree(root: Path) -> dict[str, str] | None:
    """Every file under ``root`` with its sha256 and every folder (``None``: ``root`` does not exist)."""
    if not root.exists():
        return None
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


def one_error(args: list[str], *expect: str) -> str:
    """Run ``afp ARGS``: exit code 2, exactly one ``error: ...`` line on stderr holding ``expect``, no traceback."""
    r = runner.invoke(app, [str(a) for a in args])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip().startswith("error:")]
    assert r.exit_code == USER_ERROR_EXIT_CODE, (args, r.exit_code, r.output, repr(r.exception))
    assert len(lines) == 1, (args, r.stderr)
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit), (args, r.output)
    for text in expect:
        assert text in lines[0], (args, lines[0])
    return lines[0]


def one_error_unchanged(args: list[str], watched: list[Path], *expect: str) -> str:
    """:func:`one_error`, and every path in ``watched`` is byte for byte as before (or still absent)."""
    before = [tree(p) for p in watched]
    line = one_error(args, *expect)
    assert [tree(p) for p in watched] == before, f"{args} changed the output tree"
    return line


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def truncated_parquet_copy(src: Path, dst: Path) -> Path:
    """A copy of the dataset ``src`` at ``dst`` with every parquet file truncated (the damaged-table cases)."""
    ds = copy_dataset(src, dst)
    for f in (ds / "data").rglob("*.parquet"):
        truncate(f)
    return ds
