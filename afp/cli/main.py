"""Entry point of the ``afp`` command: mounts the built-in sub-apps listed in ``SUBCOMMANDS``."""

from __future__ import annotations

import importlib

import typer

from afp.cli.errors import AfpTyper

app = AfpTyper(
    name="afp",
    help="Artificial Foveated Perception: ground a robot policy's attention on what matters for the task.",
    no_args_is_help=True,
    epilog="Examples: afp demo | afp adapters list | afp sim tasks | afp finetune --adapter act --dataset data/toy",
)

# Sub-apps: (module under afp.cli, command name). Modules expose a typer `app`; a module that defines a
# single command instead exposes `register(app)`.
SUBCOMMANDS: list[tuple[str, str]] = [
    ("adapters", "adapters"),
    ("finetune", "finetune"),
    ("toydata", "toydata"),
    ("masker", "masker"),
    ("masks", "masks"),
    ("sim", "sim"),
    ("annotate", "annotate"),
    ("diagnose", "diagnose"),
    ("demo", "demo"),
    ("study", "study"),
]


def _mount(root: typer.Typer, subcommands: list[tuple[str, str]]) -> None:
    """Mount every built-in sub-app; each must import (a missing one is a broken install, not an option)."""
    for module_name, command in subcommands:
        module = importlib.import_module(f"afp.cli.{module_name}")
        if hasattr(module, "register"):
            module.register(root)
        elif hasattr(module, "app"):
            root.add_typer(module.app, name=command)
        else:
            raise ImportError(f"afp.cli.{module_name} defines neither `app` nor `register(app)`")


_mount(app, SUBCOMMANDS)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
