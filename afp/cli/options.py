"""One option vocabulary for every ``afp`` command: the same flag always has the same name and short form.

``--adapter/-a``, ``--dataset/-d``, ``--out/-o``, ``--device``, ``--seed``, ``--config/-c``, ``--set`` and
``--json`` are spelt here once. Commands use the ``Annotated`` aliases below; a command whose option needs its
own help text (say, what ``--out`` defaults to there) builds it with the matching ``*_option`` function, so the
flag names still come from this module. Older spellings stay accepted as secondary names (``--output-dir`` for
``--out`` in ``afp finetune``, ``--data`` for ``--dataset`` in ``afp masker train`` and ``afp diagnose``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

__all__ = [
    "ADAPTER_FLAGS", "CONFIG_FLAGS", "DATASET_FLAGS", "DEVICE_FLAGS", "OUT_FLAGS", "SEED_FLAGS", "SET_FLAGS",
    "AdapterOpt", "ConfigOpt", "DatasetOpt", "DeviceOpt", "JsonOpt", "OptionalAdapterOpt", "OptionalDatasetOpt",
    "OptionalDeviceOpt", "OptionalOutOpt", "OptionalSeedOpt", "OutOpt", "SeedOpt", "SetOpt",
    "adapter_option", "config_option", "dataset_option", "device_option", "json_option", "out_option",
    "seed_option", "set_option",
]

ADAPTER_FLAGS = ("--adapter", "-a")
DATASET_FLAGS = ("--dataset", "-d")
OUT_FLAGS = ("--out", "-o")
DEVICE_FLAGS = ("--device",)
SEED_FLAGS = ("--seed",)
CONFIG_FLAGS = ("--config", "-c")
SET_FLAGS = ("--set",)


def adapter_option(help: str = "Adapter name (see `afp adapters list`).", **kw: Any) -> Any:
    return typer.Option(*ADAPTER_FLAGS, help=help, **kw)


def dataset_option(help: str = "LeRobot v3 dataset folder.", *also: str, **kw: Any) -> Any:
    """``--dataset/-d``; ``also`` adds older spellings a command kept accepting."""
    return typer.Option(*DATASET_FLAGS, *also, help=help, **kw)


def out_option(help: str = "Output folder.", *also: str, **kw: Any) -> Any:
    """``--out/-o``; ``also`` adds older spellings a command kept accepting."""
    return typer.Option(*OUT_FLAGS, *also, help=help, **kw)


def device_option(help: str = "torch device: cpu, cuda[:N] or mps.", **kw: Any) -> Any:
    return typer.Option(*DEVICE_FLAGS, help=help, **kw)


def seed_option(help: str = "Random seed.", **kw: Any) -> Any:
    return typer.Option(*SEED_FLAGS, help=help, **kw)


def config_option(help: str = "YAML file with any of the command's config fields.", **kw: Any) -> Any:
    return typer.Option(*CONFIG_FLAGS, help=help, **kw)


def set_option(help: str = "Override a config field: section.key=value (repeatable).", **kw: Any) -> Any:
    return typer.Option(*SET_FLAGS, help=help, **kw)


def json_option(help: str = "Print JSON for scripts instead of a table.", **kw: Any) -> Any:
    return typer.Option("--json", help=help, **kw)


AdapterOpt = Annotated[str, adapter_option()]
OptionalAdapterOpt = Annotated[Optional[str], adapter_option()]
DatasetOpt = Annotated[Path, dataset_option()]
OptionalDatasetOpt = Annotated[Optional[str], dataset_option("LeRobot v3 dataset folder or hub id.")]
OutOpt = Annotated[Path, out_option()]
OptionalOutOpt = Annotated[Optional[Path], out_option()]
DeviceOpt = Annotated[str, device_option()]
OptionalDeviceOpt = Annotated[Optional[str], device_option()]
SeedOpt = Annotated[int, seed_option()]
OptionalSeedOpt = Annotated[Optional[int], seed_option()]
ConfigOpt = Annotated[Optional[Path], config_option()]
SetOpt = Annotated[Optional[list[str]], set_option()]
JsonOpt = Annotated[bool, json_option()]
