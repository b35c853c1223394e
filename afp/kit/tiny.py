"""Helpers shared by offline tiny builds: size specs from a ``policy.tiny`` option, and the sizes file.

A tiny build's sizes are a frozen dataclass. ``build_policy(meta, {"tiny": True})`` takes the defaults and
``{"tiny": {"depth": 3}}`` changes some; the sizes are written as JSON beside a saved checkpoint so that it
can be rebuilt at the same size (LeRobot validates variant names in its configs, so the sizes cannot live
there).
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["read_spec", "spec_from_option", "write_spec"]

S = TypeVar("S")


def spec_from_option(cls: type[S], option: Any, what: str) -> S:
    """``True`` -> ``cls()``; a mapping -> those fields overridden; anything else (or an unknown field) raises.

    ``what`` names the build in the error (``"pi0.5"`` -> "unknown tiny pi0.5 sizes [...]").
    """
    if option is True:
        return cls()
    if isinstance(option, dict):
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        bad = sorted(set(option) - known)
        if bad:
            raise ValueError(f"unknown tiny {what} sizes {bad}; known: {sorted(known)}")
        return cls(**option)
    raise ValueError(f"policy.tiny must be true or a mapping of sizes, got {option!r}")


def write_spec(file: str | Path, spec: Any) -> None:
    """Write a size dataclass as JSON (beside a saved checkpoint, or inside a tiny model folder)."""
    Path(file).write_text(json.dumps(asdict(spec), indent=2))


def read_spec(file: str | Path, cls: type[S]) -> S | None:
    """The sizes written by :func:`write_spec`, or None where the file is absent (a real-size checkpoint)."""
    p = Path(file)
    return cls(**json.loads(p.read_text())) if p.is_file() else None
