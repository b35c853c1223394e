"""Entry point of the ``afp`` command: mounts each sub-app module that is present."""

from __future__ import annotations

import importlib
import importlib.util

import typer

app = typer.Typer(
    name="afp",
    help="Artificial Foveated Perception: ground a robot policy's attention on what matters for the task.",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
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
]


def _mount() -> None:
    for module_name, command in SUBCOMMANDS:
        full = f"afp.cli.{module_name}"
        if importlib.util.find_spec(full) is None:
            continue
        module = importlib.import_module(full)
        if hasattr(module, "register"):
            module.register(app)
        elif hasattr(module, "app"):
            app.add_typer(module.app, name=command)


_mount()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
